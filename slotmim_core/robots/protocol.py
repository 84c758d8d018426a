"""What every robot suite shares (see :mod:`slotmim_core.robots` for the suite interface): the task record
(:class:`TaskSpec`), the one-line setup error (:class:`RobotError`), the episode-seed rule and the policy clock
(:func:`policy_step`, :func:`run_policy_episode`). The suites import it; the suite registry
(:data:`slotmim_core.robots.SUITES`) imports the suites."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from slotmim_core.errors import UserError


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


def as_spec(task) -> TaskSpec:
    """A suite's task entry (anything with ``to_dict()`` of TaskSpec's fields) as a TaskSpec."""
    return task if isinstance(task, TaskSpec) else TaskSpec(**task.to_dict())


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


__all__ = ["RobotError", "TaskProtocol", "TaskSpec", "as_spec", "episode_seed", "policy_step", "run_policy_episode",
           "variant_flags"]
