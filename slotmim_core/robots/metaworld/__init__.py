"""Meta-World 3.x as a robot suite (:mod:`slotmim_core.robots`): the 8 tasks of hu2023pre.

* :mod:`.env`      ``MetaWorldEnv`` (goal-observable v3 environments, seeded episodes, our renderer, role masks);
* :mod:`.experts`  the scripted experts of ``metaworld.policies`` and physics-only expert episodes.

The tasks, cameras and horizons are hu2023pre's (``suite/metaworld.py``: ``CAMERA``, ``MAX_PATH_LENGTH``;
``cfgs/suite/metaworld.yaml``: ``action_repeat: 2``; ``train_bc.py``: success when ``goal_achieved`` holds on
more than 10 policy steps). hu2023pre used the v2 environments, which Meta-World 3.x no longer ships; the v3
tasks of the same names stand in (docs/manipulation.md, protocol table).
"""

from __future__ import annotations

from slotmim_core.robots.metaworld.env import (
    ROLE_BODIES,
    MetaWorldEnv,
    MetaWorldError,
    clip_action,
    known_tasks,
    versions,
)
from slotmim_core.robots.metaworld.experts import ExpertEpisode, expert_policy, make_expert, run_expert
from slotmim_core.robots.protocol import TaskSpec
from slotmim_core.robots.rendering import RenderSettings

NAME = "metaworld"
ACTION_DIM = 4


def _task(name: str, camera: str, horizon: int) -> TaskSpec:
    return TaskSpec(NAME, name, camera, horizon, action_repeat=2, success_steps=10)


TASKS: dict[str, TaskSpec] = {spec.name: spec for spec in (
    _task("hammer-v3", "corner3", 125),
    _task("door-open-v3", "corner3", 125),
    _task("drawer-close-v3", "corner", 125),
    _task("button-press-topdown-v3", "corner", 125),
    _task("window-close-v3", "corner", 125),
    _task("coffee-pull-v3", "corner", 125),
    _task("bin-picking-v3", "corner", 175),
    _task("lever-pull-v3", "corner", 175),
)}


def make_env(task: str, camera: str | None = None, render: RenderSettings | None = None) -> MetaWorldEnv:
    return MetaWorldEnv(task, camera, render)


__all__ = ["ACTION_DIM", "NAME", "ROLE_BODIES", "TASKS", "ExpertEpisode", "MetaWorldEnv", "MetaWorldError",
           "RenderSettings", "clip_action", "expert_policy", "known_tasks", "make_env", "make_expert",
           "run_expert", "versions"]
