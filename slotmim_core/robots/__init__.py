"""Simulated robot suites: environments, scripted experts and the evaluation protocol of each task.

Two suites are known by name, in the :data:`SUITES` registry (``slotmim_core.registry.Registry``); each lives
in its own sub-package, registered as a lazy entry: imported on first use (``get_suite``), since a suite module
costs ~0.2 s to import and every importer of this package would pay it. The suite modules import their
simulators (MuJoCo, Meta-World, gymnasium-robotics: heavier still, and the ``robot`` extra may be missing) inside
their functions:

* ``metaworld`` -> :mod:`slotmim_core.robots.metaworld` (Meta-World 3.x, 8 tasks of hu2023pre)
* ``kitchen``   -> :mod:`slotmim_core.robots.kitchen` (gymnasium-robotics ``FrankaKitchen-v1``, 5 tasks)

**The suite interface.** A suite module exposes

``NAME: str``
    the suite's name (its name in :data:`SUITES`);
``TASKS: dict[str, TaskSpec]``
    its tasks, in protocol order, each with camera, horizon, action repeat and success rule (:class:`TaskSpec`);
``ACTION_DIM: int``
    length of an action vector;
``make_env(task, camera=None, render=None) -> env``
    one environment of ``task``; ``camera=None`` means physics only (no renderer). ``render`` is a
    :class:`slotmim_core.robots.rendering.RenderSettings`;
``make_expert(env) -> act``
    the scripted expert of ``env``'s task: ``act(obs) -> action`` (float32, already inside the action space).
    It may read ``env``'s simulator state (an IK expert does); call it once per policy step.

An ``env`` has ``task``, ``camera``, ``render_settings``, ``dt`` (seconds of simulated time per environment
step) and:

* ``reset(seed) -> obs``: a new episode whose initial state is a function of ``seed`` only;
* ``step(action) -> (obs, success)``: ONE environment step, and the task's success flag after it;
* ``render() -> H x W x 3 uint8``: the current state through ``camera``, upright, at the render settings' size;
* ``role_mask() -> H x W uint8``: 1 where the manipulated object is visible, 2 the target, 0 elsewhere (the
  same pixels as ``render()``);
* ``close()``; environments are context managers;
* ``policy_state() -> float32 vector``: the low-dimensional state (proprioception + object state) a
  state-based policy sees, before the next action (``slotmim-eval manipulation --input state``);
* optionally ``variant_flags() -> {name: bool}``: the flags of named other success rules after the last step
  (Kitchen: "gymnasium", gymnasium-robotics' rule beside Hu's); rollouts store their rates beside the default.

Action repeat and the policy's clock are handled here, once, for every suite: :func:`policy_step` applies one
policy action for ``action_repeat`` environment steps (fewer when the horizon ends first) and returns the
success flag after the last of them, as hu2023pre's ``ActionRepeatWrapper`` does; the success rule of a task
counts those flags over policy steps.

:func:`episode_seed` draws an episode's seed from (seed, stream, task, index): demonstrations use the stream
"demo", evaluations "eval", so no evaluation episode is a demonstration.

**Demo catalogs** (what ``evals.manipulation.demos.read_demos`` reads, for every suite): one catalog row per
policy step, ``source`` = the suite's name (or ``meta["suite"]``), and ``meta`` holding at least ``task``,
``episode``, ``step`` (policy step), ``action`` (list of floats, as executed), ``success`` (flag after the
step's last environment step), ``camera``, ``horizon`` (environment steps), ``action_repeat``,
``episode_seed`` and ``render`` (``RenderSettings.to_dict()``). The evaluation replays and renders episodes
with ``make_env(task, camera, RenderSettings.from_dict(render))`` and ``make_expert``, so those must
reproduce the stored frames.

A suite may also expose ``replay_from_actions(task) -> bool``: True where a demo is replayed from its recorded
actions instead of by its expert (Kitchen's planned tasks).

What the suites share (:class:`TaskSpec`, :class:`RobotError`, :func:`episode_seed`, :func:`policy_step`,
:func:`run_policy_episode`) lives in :mod:`slotmim_core.robots.protocol` and is re-exported here.

**Registering a suite**: add a sub-package exposing the attributes above (importing what it shares from
``protocol``, never from this package) and its lazy entry in :data:`SUITES` below.
"""

from __future__ import annotations

from types import ModuleType

from slotmim_core.registry import Registry

from .protocol import (
    RobotError,
    TaskProtocol,
    TaskSpec,
    as_spec,
    episode_seed,
    policy_step,
    run_policy_episode,
    variant_flags,
)

INTERFACE = ("NAME", "TASKS", "ACTION_DIM", "make_env", "make_expert")

SUITES: Registry[ModuleType] = Registry("robot suite", error=RobotError)


def _metaworld() -> ModuleType:
    from slotmim_core.robots import metaworld  # start-up: each suite module costs ~0.2 s, loaded on first use

    return metaworld


def _kitchen() -> ModuleType:
    from slotmim_core.robots import kitchen  # start-up: as _metaworld

    return kitchen


SUITES.add("metaworld", _metaworld, "Meta-World 3.x, the 8 tasks of hu2023pre", lazy=True)
SUITES.add("kitchen", _kitchen, "gymnasium-robotics FrankaKitchen-v1, 5 tasks", lazy=True)


def why_unavailable(name: str) -> str:
    """"" when suite ``name`` implements the interface, else why not (one line)."""
    module = SUITES.get(name)
    missing = [attr for attr in INTERFACE if not hasattr(module, attr)]
    return f"{module.__name__} lacks {', '.join(missing)} of the suite interface" if missing else ""


def available_suites() -> list[str]:
    """Suites that implement the interface, in :data:`SUITES` order."""
    return [name for name in SUITES if not why_unavailable(name)]


def get_suite(name: str) -> ModuleType:
    """The suite module of ``name`` (see the module docstring for what it exposes)."""
    module = SUITES.get(name)  # RobotError for an unknown name
    why = why_unavailable(name)
    if why:
        raise RobotError(f"robot suite {name!r} is not available here ({why})")
    return module


def find_task(task: str, suites: list[str] | None = None) -> TaskSpec:
    """The TaskSpec of ``task`` in the first suite that defines it."""
    for name in suites or available_suites():
        spec = get_suite(name).TASKS.get(task)
        if spec is not None:
            return as_spec(spec)
    raise RobotError(f"no robot suite defines task {task!r} (suites: {', '.join(suites or available_suites())})")


def suite_of(task: str) -> str:
    return find_task(task).suite


__all__ = ["INTERFACE", "SUITES", "RobotError", "TaskProtocol", "TaskSpec", "as_spec", "available_suites",
           "episode_seed", "find_task", "get_suite", "policy_step", "run_policy_episode", "suite_of", "variant_flags",
           "why_unavailable"]
