"""One Meta-World 3.x task as an environment of the suite interface (:mod:`slotmim_core.robots`)."""

from __future__ import annotations

import warnings
from importlib.metadata import version

import numpy as np

from slotmim_core.extras import require
from slotmim_core.robots.protocol import RobotError
from slotmim_core.robots.rendering import Camera, RenderSettings, ensure_offscreen_gl, subtree_geoms

# Bodies whose subtree is the manipulated object / the visible target of each task (from the task XMLs:
# the body that carries the joint the task moves, and the body the goal is defined on). Tasks whose goal is
# only a point in space (a site) have no target role.
ROLE_BODIES: dict[str, dict[str, str]] = {
    "hammer-v3": {"object": "hammerbody", "target": "nail_link"},
    "door-open-v3": {"object": "door_link"},
    "drawer-close-v3": {"object": "drawer_link"},
    "button-press-topdown-v3": {"object": "button"},
    "window-close-v3": {"object": "windowb_a"},
    "coffee-pull-v3": {"object": "obj"},
    "bin-picking-v3": {"object": "obj", "target": "bin_goal"},
    "lever-pull-v3": {"object": "lever_link1"},
}


class MetaWorldError(RobotError):
    """A Meta-World setup problem (unknown task or camera, no offscreen GL): one line for a person."""


def versions() -> dict[str, str]:
    return {"metaworld": version("metaworld"), "mujoco": version("mujoco")}


def known_tasks() -> list[str]:
    """Every task with a scripted expert (``metaworld.policies``)."""
    ensure_offscreen_gl()
    from metaworld.policies import ENV_POLICY_MAP
    return sorted(ENV_POLICY_MAP)


def clip_action(action: np.ndarray) -> np.ndarray:
    """The action the environment executes: Meta-World clips xyz to [-1, 1], the gripper actuator's
    control range is [-1, 1]. Demos store, and rollouts send, clipped actions."""
    return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


class MetaWorldEnv:
    """One Meta-World task with the goal observable (the experts need it), seeded episodes and our renderer.

    Rendering bypasses gymnasium's viewer: a :class:`slotmim_core.robots.rendering.Camera` on the environment's
    model, with the scene flags of ``RenderSettings``, turned upright from the camera's own geometry.
    ``camera=None``: physics only. Close it (or use it as a context manager): an EGL context left to the
    interpreter's exit raises noise.
    """

    def __init__(self, task: str, camera: str | None = None, render: RenderSettings | None = None):
        ensure_offscreen_gl()
        require("mujoco", "the Meta-World suite")
        require("metaworld", "the Meta-World suite")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as ENVS
        key = f"{task}-goal-observable"
        if key not in ENVS:
            raise MetaWorldError(f"unknown Meta-World task {task!r}; expected a v3 task name such as hammer-v3 "
                                 f"or door-open-v3 ({len(ENVS)} exist)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.env = ENVS[key]()
        # Fresh initial object/goal positions per episode, drawn from the env's seeded generator (the class
        # freezes one configuration after construction; `_get_state_rand_vec` then honours seeded_rand_vec).
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.task = task
        self.model, self.data = self.env.model, self.env.data
        self.dt = float(self.env.dt)
        self.camera = camera
        self.render_settings = render or RenderSettings()
        self.view = (Camera(self.model, self.data, camera, self.render_settings, where=f"task {task}")
                     if camera is not None else None)
        self.obs: np.ndarray | None = None

    # -- episodes
    def reset(self, seed: int) -> np.ndarray:
        self.env.seed(int(seed))
        self.obs, _ = self.env.reset()
        return self.obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        self.obs, _, _, _, info = self.env.step(clip_action(action))
        return self.obs, bool(info["success"])

    def policy_state(self) -> np.ndarray:
        """The low-dimensional state a state-based policy sees: Meta-World's 39-d observation (hand, gripper,
        objects, the previous frame's, the goal)."""
        return np.asarray(self.obs, dtype=np.float32)

    # -- pixels
    def _camera(self) -> Camera:
        if self.view is None:
            raise MetaWorldError(f"MetaWorldEnv({self.task}) was made without a camera; pass camera= to render")
        return self.view

    @property
    def flip(self) -> bool:
        return self.view is not None and self.view.flip

    @property
    def renderer(self):
        return self._camera().renderer

    def upright(self, image: np.ndarray) -> np.ndarray:
        return self._camera().upright(image)

    def render(self) -> np.ndarray:
        """H x W x 3 uint8 RGB of the current state, upright."""
        return self._camera().render()

    def segmentation(self) -> np.ndarray:
        """H x W int32 geom id per pixel (-1: no geom), upright."""
        return self._camera().segmentation()

    def role_geoms(self) -> dict[str, np.ndarray]:
        """Geom ids of each role (object, target) of the task: every geom in the role body's subtree."""
        roles = ROLE_BODIES.get(self.task)
        if roles is None:
            raise MetaWorldError(f"no object/target bodies are defined for task {self.task}; known: "
                                 f"{', '.join(sorted(ROLE_BODIES))} (slotmim_core/robots/metaworld/env.py)")
        out = {}
        for role, body_name in roles.items():
            geoms = subtree_geoms(self.model, body_name)
            if geoms.size == 0:
                raise MetaWorldError(f"task {self.task} has no body {body_name!r} (role {role})")
            out[role] = geoms
        return out

    def role_mask(self) -> np.ndarray:
        """H x W uint8: 1 where the manipulated object is visible, 2 where the target is, 0 elsewhere."""
        return self._camera().role_mask(self.role_geoms())

    def close(self) -> None:
        if self.view is not None:
            self.view.close()
        self.env.close()

    def __enter__(self) -> "MetaWorldEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
