"""Franka Kitchen (gymnasium-robotics ``FrankaKitchen-v1``) as hu2023pre uses it: five single-element tasks, Hu's
cameras added through MuJoCo model editing, a seeded arm start, a scripted IK expert (see :mod:`.env`,
:mod:`.expert` and docs/kitchen.md).

As a robot suite it exposes ``NAME``, ``TASKS`` (name, camera, horizon in environment steps, action repeat,
success rule), ``ACTION_DIM``, ``make_env(task, camera=None, render=None)`` and ``make_expert(env)``.
"""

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
from .expert import KitchenExpert, make_expert, run_expert

NAME = "kitchen"
ACTION_DIM = 9  # joint velocities of the 7 arm joints and the 2 fingers


def make_env(task: str, camera: str | None = None, render: RenderSettings | None = None) -> KitchenEnv:
    return KitchenEnv(task, camera, render)


__all__ = ["ACTION_DIM", "EXTRA_CAMERAS", "HU_TOLERANCE", "NAME", "REST_QPOS", "SUCCESS_THRESHOLD", "SUCCESS_VARIANT",
           "HuSuccess", "TASKS", "KitchenEnv", "KitchenError",
           "KitchenExpert", "KitchenTask", "RenderSettings", "clip_action", "episode_seed", "get_task", "make_env",
           "make_expert", "run_expert", "versions"]
