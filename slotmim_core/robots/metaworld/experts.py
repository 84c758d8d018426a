"""Meta-World's scripted experts (``metaworld.policies``) and physics-only expert episodes."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from slotmim_core.robots.metaworld.env import MetaWorldEnv, MetaWorldError, clip_action
from slotmim_core.robots.rendering import ensure_offscreen_gl


def expert_policy(task: str) -> Callable[[np.ndarray], np.ndarray]:
    """The scripted expert of a task: state observation -> action clipped to [-1, 1]."""
    ensure_offscreen_gl()
    from metaworld.policies import ENV_POLICY_MAP
    if task not in ENV_POLICY_MAP:
        raise MetaWorldError(f"Meta-World has no scripted expert for task {task!r}; tasks end in -v3, e.g. "
                             "hammer-v3 (see metaworld.policies.ENV_POLICY_MAP)")
    policy = ENV_POLICY_MAP[task]()

    def act(obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():  # "Constant(s) may be too high": the environment clips, as we do
            warnings.simplefilter("ignore")
            return clip_action(policy.get_action(obs))

    return act


def make_expert(env: MetaWorldEnv) -> Callable[[np.ndarray], np.ndarray]:
    """The suite interface's expert: Meta-World's experts read the state observation only."""
    return expert_policy(env.task)


@dataclass
class ExpertEpisode:
    task: str
    episode_seed: int
    actions: np.ndarray  # steps x 4, clipped
    success: np.ndarray  # steps bool: the success flag after each action

    @property
    def first_success_step(self) -> int | None:
        hits = np.flatnonzero(self.success)
        return int(hits[0]) if hits.size else None


def run_expert(env: MetaWorldEnv, seed: int, horizon: int, expert=None) -> ExpertEpisode:
    """One expert episode of ``horizon`` environment steps, one decision per step, physics only."""
    expert = expert or expert_policy(env.task)
    obs = env.reset(seed)
    actions = np.zeros((horizon, 4), dtype=np.float32)
    success = np.zeros(horizon, dtype=bool)
    for t in range(horizon):
        actions[t] = expert(obs)
        obs, success[t] = env.step(actions[t])
    return ExpertEpisode(env.task, seed, actions, success)
