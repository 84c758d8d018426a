"""Simulated robot suites: environments, scripted experts and the evaluation protocol of each task.

Two suites are known by name; each lives in its own sub-package and is imported only when asked for (MuJoCo,
Meta-World and gymnasium-robotics are heavy and the ``robot`` extra may be missing):

* ``metaworld`` -> :mod:`slotmim_data.robots.metaworld` (Meta-World 3.x, 8 tasks of hu2023pre)
* ``kitchen``   -> :mod:`slotmim_data.robots.kitchen` (gymnasium-robotics ``FrankaKitchen-v1``, 5 tasks)

**The suite interface.** A suite module exposes

``NAME: str``
    the suite's name (the key in :data:`SUITES`);
``TASKS: dict[str, TaskSpec]``
    its tasks, in protocol order, each with camera, horizon, action repeat and success rule (:class:`TaskSpec`);
``ACTION_DIM: int``
    length of an action vector;
``make_env(task, camera=None, render=None) -> env``
    one environment of ``task``; ``camera=None`` means physics only (no renderer). ``render`` is a
    :class:`slotmim_data.robots.rendering.RenderSettings`;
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

**Registering a suite**: add a sub-package exposing the attributes above and its name to :data:`SUITES`.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import math
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from slotmim_data.errors import UserError

# Suite name -> module. A suite is available when its module exists (see available_suites).
SUITES: dict[str, str] = {
    "metaworld": "slotmim_data.robots.metaworld",
    "kitchen": "slotmim_data.robots.kitchen",
}


class RobotError(UserError):
    """A simulator setup problem (unknown suite, task or camera, no offscreen GL): one line for a person."""


class TaskProtocol:
    """What every suite's task record derives from its protocol fields (``suite``, ``name``, ``camera``,
    ``horizon``, ``action_repeat``, ``success_steps``): shared by :class:`TaskSpec` and the suites' own
    richer task records (e.g. Kitchen's)."""

    suite: str
    name: str
    camera: str
    horizon: int
    action_repeat: int
    success_steps: int

    @property
    def policy_steps(self) -> int:
        return math.ceil(self.horizon / self.action_repeat)

    @property
    def success_rule(self) -> str:
        return f"more_than_{self.success_steps}"

    def to_dict(self) -> dict:
        return {"suite": self.suite, "name": self.name, "camera": self.camera, "horizon": self.horizon,
                "action_repeat": self.action_repeat, "success_steps": self.success_steps}


@dataclass(frozen=True)
class TaskSpec(TaskProtocol):
    """One task of a suite's protocol.

    ``horizon`` counts environment steps (hu2023pre's ``max_path_length``); a policy decides every
    ``action_repeat`` of them, so an episode has :attr:`policy_steps` decisions, and as many frames.
    ``success_steps``: an episode succeeds when the task's success flag is set on more than this many policy
    steps (hu2023pre: 10 on Meta-World, 5 on Kitchen)."""

    suite: str
    name: str
    camera: str
    horizon: int
    action_repeat: int = 1
    success_steps: int = 0


INTERFACE = ("NAME", "TASKS", "ACTION_DIM", "make_env", "make_expert")


def _load(name: str) -> tuple[ModuleType | None, str]:
    """(module, "") when suite ``name`` is installed and implements the interface, else (None, why not)."""
    module_name = SUITES[name]
    try:
        if importlib.util.find_spec(module_name) is None:
            return None, f"no module {module_name}"
    except ModuleNotFoundError:
        return None, f"no module {module_name}"
    module = importlib.import_module(module_name)  # suite modules import their simulators lazily
    missing = [attr for attr in INTERFACE if not hasattr(module, attr)]
    if missing:
        return None, f"{module_name} lacks {', '.join(missing)} of the suite interface"
    return module, ""


def available_suites() -> list[str]:
    """Suites installed here that implement the interface, in :data:`SUITES` order."""
    return [name for name in SUITES if _load(name)[0] is not None]


def get_suite(name: str) -> ModuleType:
    """The suite module of ``name`` (see the module docstring for what it exposes)."""
    if name not in SUITES:
        raise RobotError(f"unknown robot suite {name!r}; known: {', '.join(SUITES)}")
    module, why = _load(name)
    if module is None:
        raise RobotError(f"robot suite {name!r} is not available here ({why})")
    return module


def why_unavailable(name: str) -> str:
    return _load(name)[1]


def as_spec(task) -> TaskSpec:
    """A suite's task entry (anything with ``to_dict()`` of TaskSpec's fields) as a TaskSpec."""
    return task if isinstance(task, TaskSpec) else TaskSpec(**task.to_dict())


def find_task(task: str, suites: list[str] | None = None) -> TaskSpec:
    """The TaskSpec of ``task`` in the first suite that defines it."""
    for name in suites or available_suites():
        spec = get_suite(name).TASKS.get(task)
        if spec is not None:
            return as_spec(spec)
    raise RobotError(f"no robot suite defines task {task!r} (suites: {', '.join(suites or available_suites())})")


def suite_of(task: str) -> str:
    return find_task(task).suite


def episode_seed(seed: int, stream: str, task: str, index: int) -> int:
    """Seed of one episode: a function of (seed, stream, task, index) only ("demo" and "eval" streams)."""
    digest = hashlib.blake2b(f"{stream}/{task}/{index}".encode(), digest_size=4, key=str(seed).encode()).digest()
    return int.from_bytes(digest, "big") & 0x7FFFFFFF


def policy_step(env, action: np.ndarray, action_repeat: int = 1, env_steps_left: int | None = None):
    """Apply one policy action for ``action_repeat`` environment steps (at most ``env_steps_left``).

    Returns (obs, success after the last environment step, environment steps taken)."""
    repeat = action_repeat if env_steps_left is None else max(1, min(action_repeat, env_steps_left))
    for _ in range(repeat):
        obs, success = env.step(action)
    return obs, success, repeat


def variant_flags(env) -> dict[str, bool]:
    """The flags of a task's other success rules after the last step (an env's optional ``variant_flags()``,
    e.g. Kitchen's "gymnasium" rule beside Hu's); {} for suites with one rule."""
    get = getattr(env, "variant_flags", None)
    return dict(get()) if get is not None else {}


def run_policy_episode(env, act, seed: int, spec: TaskSpec, render: bool = False,
                       variants: dict | None = None):
    """One episode under ``spec``'s clock: ``act(obs, frame)`` is asked once per policy step.

    Returns (actions: policy_steps x A float32, success: policy_steps bool, frames: list or None). Frame t (when
    ``render``) is the observation before action t. ``variants``, when given, is filled with the other success
    rules' flags per policy step (name -> policy_steps bool; see :func:`variant_flags`)."""
    obs = env.reset(seed)
    steps = spec.policy_steps
    actions, success, frames = [], np.zeros(steps, dtype=bool), [] if render else None
    left = spec.horizon
    for t in range(steps):
        frame = env.render() if render else None
        if render:
            frames.append(frame)
        action = np.asarray(act(obs, frame), dtype=np.float32)
        actions.append(action)
        obs, success[t], taken = policy_step(env, action, spec.action_repeat, left)
        if variants is not None:
            for name, flag in variant_flags(env).items():
                variants.setdefault(name, np.zeros(steps, dtype=bool))[t] = flag
        left -= taken
    return np.stack(actions), success, frames


__all__ = ["INTERFACE", "SUITES", "RobotError", "TaskSpec", "as_spec", "available_suites", "episode_seed",
           "find_task", "get_suite", "policy_step", "run_policy_episode", "suite_of", "variant_flags",
           "why_unavailable"]
