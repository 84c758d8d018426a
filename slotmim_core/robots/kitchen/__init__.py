"""Franka Kitchen (gymnasium-robotics ``FrankaKitchen-v1``) as hu2023pre uses it: five single-element tasks, Hu's
cameras added through MuJoCo model editing, Hu's start state and success test, a scripted IK expert and a
sampling-based MPC demonstrator (see :mod:`.env`, :mod:`.expert`, :mod:`.planner`, :mod:`.demonstrators` and
docs/kitchen.md).

As a robot suite it exposes ``NAME``, ``TASKS`` (name, camera, horizon in environment steps, action repeat,
success rule), ``ACTION_DIM``, ``make_env(task, camera=None, render=None)`` and ``make_expert(env)``.
"""

from .demonstrators import (
    DEMONSTRATORS,
    Episode,
    default_episode_cache,
    demonstrate,
    demonstrator_name,
    make_demonstrator,
    make_expert,
)
from .env import (
    EXTRA_CAMERAS,
    HU_TOLERANCE,
    REST_QPOS,
    SUCCESS_THRESHOLD,
    SUCCESS_VARIANT,
    TASKS,
    HuSuccess,
    KitchenEnv,
    KitchenError,
    KitchenTask,
    RenderSettings,
    clip_action,
    episode_seed,
    get_task,
    versions,
)
from .expert import KitchenExpert, run_expert
from .planner import Planner, run_planner

NAME = "kitchen"
ACTION_DIM = 9  # joint velocities of the 7 arm joints and the 2 fingers


def make_env(task: str, camera: str | None = None, render: RenderSettings | None = None) -> KitchenEnv:
    return KitchenEnv(task, camera, render)


def replay_from_actions(task: str) -> bool:
    """Whether a demo of ``task`` is replayed from its recorded actions (a planned one: the planner would give
    the same actions, at about a second of CPU a step) rather than by running its demonstrator again."""
    return DEMONSTRATORS[task] == "planner"


__all__ = ["ACTION_DIM", "DEMONSTRATORS", "EXTRA_CAMERAS", "HU_TOLERANCE", "NAME", "REST_QPOS", "SUCCESS_THRESHOLD",
           "SUCCESS_VARIANT", "TASKS", "HuSuccess", "KitchenEnv", "KitchenError", "KitchenExpert", "KitchenTask",
           "Episode", "Planner", "RenderSettings", "clip_action", "default_episode_cache", "demonstrate",
           "demonstrator_name", "episode_seed", "get_task", "make_demonstrator", "make_env", "make_expert",
           "replay_from_actions", "run_expert", "run_planner", "versions"]
