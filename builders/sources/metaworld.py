"""Meta-World 3.x scripted-expert demonstrations, rendered: the `metaworld` source (no raw data).

`records()` runs each task's scripted expert (`metaworld.policies`) physics-only, which is fast (about 1-3 ms
a step, no rendering), to learn which episodes succeed within the task's horizon and what the expert does;
only successful episodes become records, one record per frame. `load()` replays those episodes from their
seeds with rendering on and checks that the replayed expert issues the recorded action at every stored step
(MuJoCo is deterministic; a mismatch becomes a Reject, never a silently different frame).

Everything a frame depends on is a function of (build seed, task, attempt): the episode seed is
BLAKE2b(seed, "demo", task, attempt), which seeds the environment's own generator of initial object and goal
positions. Evaluation rollouts draw their episodes from the stream "eval" instead, so no evaluation episode
is a demonstration.

This module is also the one place where a Meta-World frame is made (`MetaWorldEnv`): the behaviour-cloning
evaluation (`evals.manipulation`) renders its rollouts through the same class with the settings recorded in
the demo catalog, so demos and rollouts cannot drift apart (camera, size, shadows, reflections, anti-aliasing,
the 180-degree fix of the corner cameras, action clipping).

Recipe options (`[[components]] options = {...}`, see `builders/recipes/metaworld-demos.toml`)::

    tasks = [{name = "hammer-v3", camera = "corner3", horizon = 125}, ...]
    demos_per_task = 25        # successful episodes kept per task
    max_attempts = 200         # episodes tried per task before giving up
    width = 224, height = 224  # rendered frame size
    shadows = false, reflections = false, multisamples = 0   # see RenderSettings

A record per frame: id `metaworld/<task>/<episode>/<step>`, `label` = task, `video_uid` = the episode,
`frame_index` = step, `frame_time_s` = step x control period, and `meta` = {task, episode, step, action (the
expert's action at this frame, clipped to the action space as the environment does), success (the task's
success flag after that action), camera, horizon, episode_seed, attempt, first_success_step, render settings,
versions}. Frame t is the observation before action t.

Rendering is headless: MUJOCO_GL defaults to ``egl`` here (Mesa's llvmpipe on machines without a GPU);
``osmesa`` works too (then PYOPENGL_PLATFORM=osmesa).
"""

from __future__ import annotations

import hashlib
import os
import sys
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import register
from .base import LayoutError, Record, Reject, Source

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
ROLE_LABELS = {"object": 1, "target": 2}  # values in role masks; 0 = everything else


class MetaWorldError(Exception):
    """A Meta-World setup problem (unknown task or camera, no offscreen GL): one line for a person."""


# ------------------------------------------------------------------------------------------ settings

@dataclass(frozen=True)
class RenderSettings:
    """How frames are rendered; demos record these and rollouts reuse them.

    MuJoCo's defaults (shadows and reflections on, 4x multisampling of the offscreen buffer) cost about ten
    times more on a software rasteriser than this project's defaults (all off), for images that differ in
    faint shadows and slightly harder edges (benchmarks/bench_metaworld.py measures the ratio)."""

    width: int = 224
    height: int = 224
    shadows: bool = False
    reflections: bool = False
    multisamples: int = 0

    @classmethod
    def mujoco_defaults(cls, width: int = 224, height: int = 224) -> "RenderSettings":
        return cls(width, height, shadows=True, reflections=True, multisamples=4)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RenderSettings":
        known = {k: data[k] for k in ("width", "height", "shadows", "reflections", "multisamples") if k in data}
        return cls(int(known.get("width", 224)), int(known.get("height", 224)), bool(known.get("shadows", False)),
                   bool(known.get("reflections", False)), int(known.get("multisamples", 0)))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class TaskSpec:
    name: str  # e.g. "hammer-v3"
    camera: str  # e.g. "corner3"
    horizon: int  # episode length in steps


@dataclass(frozen=True)
class DemoConfig:
    tasks: tuple[TaskSpec, ...]
    demos_per_task: int = 25
    max_attempts: int = 200
    seed: int = 0
    render: RenderSettings = field(default_factory=RenderSettings)

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> "DemoConfig":
        raw = options.get("tasks")
        if not raw:
            raise LayoutError("source 'metaworld': the recipe lists no tasks; expected options.tasks = "
                              "[{name = \"hammer-v3\", camera = \"corner3\", horizon = 125}, ...]")
        tasks = []
        for item in raw:
            try:
                tasks.append(TaskSpec(str(item["name"]), str(item["camera"]), int(item["horizon"])))
            except (KeyError, TypeError, ValueError):
                raise LayoutError(f"source 'metaworld': task entry {item!r} needs name, camera and horizon") from None
        return cls(tuple(tasks), int(options.get("demos_per_task", 25)), int(options.get("max_attempts", 200)),
                   int(options.get("seed", 0)), RenderSettings.from_dict(options))


def episode_seed(seed: int, stream: str, task: str, index: int) -> int:
    """Seed of one episode: a function of (seed, stream, task, index) only ("demo" and "eval" streams)."""
    digest = hashlib.blake2b(f"{stream}/{task}/{index}".encode(), digest_size=4, key=str(seed).encode()).digest()
    return int.from_bytes(digest, "big") & 0x7FFFFFFF


def versions() -> dict[str, str]:
    from importlib.metadata import version
    return {"metaworld": version("metaworld"), "mujoco": version("mujoco")}


# ------------------------------------------------------------------------------------------ simulator

def ensure_offscreen_gl() -> None:
    """Headless default: MuJoCo reads MUJOCO_GL when it is first imported, so set it before that."""
    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")


def _import_triton_first() -> None:
    """Mesa's llvmpipe and Triton each bring their own LLVM: once a software GL context has loaded Mesa's,
    importing Triton (which torch does lazily, e.g. when torchvision or timm is imported) segfaults. Imported
    first, both coexist, so a process that renders and later runs an encoder (a one-worker build, the
    robot-objectness masks, the tests) stays alive. Costs ~0.3 s once per rendering process."""
    if "triton" in sys.modules:
        return
    import importlib.util

    try:
        if importlib.util.find_spec("triton") is not None:
            import triton  # noqa: F401
    except Exception:  # a broken triton install is torch's problem, not the renderer's
        pass


def known_tasks() -> list[str]:
    ensure_offscreen_gl()
    from metaworld.policies import ENV_POLICY_MAP
    return sorted(ENV_POLICY_MAP)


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


def clip_action(action: np.ndarray) -> np.ndarray:
    """The action the environment executes: Meta-World clips xyz to [-1, 1], the gripper actuator's
    control range is [-1, 1]. Demos store, and rollouts send, clipped actions."""
    return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


class MetaWorldEnv:
    """One Meta-World task with the goal observable (the experts need it), seeded episodes and our renderer.

    Rendering bypasses gymnasium's viewer: a `mujoco.Renderer` on the environment's model with the scene flags
    of `RenderSettings`, and the frame is turned upright from the camera's own geometry (see `needs_flip`).
    Close it (or use it as a context manager): an EGL context left to the interpreter's exit raises noise.
    """

    def __init__(self, task: str, camera: str | None = None, render: RenderSettings | None = None):
        ensure_offscreen_gl()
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
        self._renderer = None
        self.flip = False
        if camera is not None:
            import mujoco
            if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
                names = [self.model.camera(i).name for i in range(self.model.ncam)]
                raise MetaWorldError(f"task {task} has no camera {camera!r}; cameras: {', '.join(names)}")
            self.flip = needs_flip(self.model, self.data, camera)
        self.obs: np.ndarray | None = None

    # -- episodes
    def reset(self, seed: int) -> np.ndarray:
        self.env.seed(int(seed))
        self.obs, _ = self.env.reset()
        return self.obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        self.obs, _, _, _, info = self.env.step(clip_action(action))
        return self.obs, bool(info["success"])

    # -- pixels
    @property
    def renderer(self):
        if self._renderer is None:
            import mujoco
            if self.camera is None:
                raise MetaWorldError(f"MetaWorldEnv({self.task}) was made without a camera; pass camera= to render")
            _import_triton_first()
            s = self.render_settings
            self.model.vis.quality.offsamples = int(s.multisamples)
            self.model.vis.global_.offwidth = max(int(self.model.vis.global_.offwidth), s.width)
            self.model.vis.global_.offheight = max(int(self.model.vis.global_.offheight), s.height)
            try:
                renderer = mujoco.Renderer(self.model, height=s.height, width=s.width)
            except Exception as exc:
                gl = os.environ.get("MUJOCO_GL", "")
                raise MetaWorldError(
                    f"offscreen rendering failed with MUJOCO_GL={gl or '(unset)'} ({str(exc).splitlines()[0]}); "
                    "install libegl1 libegl-mesa0 libgl1-mesa-dri and use MUJOCO_GL=egl, or libosmesa6 with "
                    "MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa") from None
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(s.shadows)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(s.reflections)
            self._renderer = renderer
        return self._renderer

    def _upright(self, image: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(image[::-1, ::-1]) if self.flip else image

    def render(self) -> np.ndarray:
        """H x W x 3 uint8 RGB of the current state, upright."""
        r = self.renderer
        r.update_scene(self.data, camera=self.camera)
        return self._upright(r.render())

    def segmentation(self) -> np.ndarray:
        """H x W int32 geom id per pixel (-1: no geom), upright, from the same camera and scene."""
        import mujoco
        r = self.renderer
        r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=self.camera)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1).astype(np.int32)
        return self._upright(ids)

    def role_geoms(self) -> dict[str, np.ndarray]:
        """Geom ids of each role (object, target) of the task: every geom in the role body's subtree."""
        import mujoco
        roles = ROLE_BODIES.get(self.task)
        if roles is None:
            raise MetaWorldError(f"no object/target bodies are defined for task {self.task}; known: "
                                 f"{', '.join(sorted(ROLE_BODIES))} (builders/sources/metaworld.py ROLE_BODIES)")
        out = {}
        for role, body_name in roles.items():
            root = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body_name)
            if root < 0:
                raise MetaWorldError(f"task {self.task} has no body {body_name!r} (role {role})")
            in_subtree = np.zeros(self.model.nbody, dtype=bool)
            for b in range(self.model.nbody):  # parents come before children in MuJoCo's body order
                in_subtree[b] = b == root or (b > root and in_subtree[self.model.body_parentid[b]])
            out[role] = np.flatnonzero(in_subtree[self.model.geom_bodyid])
        return out

    def role_mask(self) -> np.ndarray:
        """H x W uint8: 1 where the manipulated object is visible, 2 where the target is, 0 elsewhere."""
        seg = self.segmentation()
        mask = np.zeros(seg.shape, dtype=np.uint8)
        for role, geoms in self.role_geoms().items():
            mask[np.isin(seg, geoms)] = ROLE_LABELS[role]
        return mask

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()

    def __enter__(self) -> "MetaWorldEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def needs_flip(model, data, camera: str) -> bool:
    """Whether a camera renders upside down: its image 'up' axis points downwards in the world.

    Meta-World 3.x defines the corner cameras that way (their frames come out rotated by 180 degrees);
    rotating by 180 degrees (img[::-1, ::-1]) makes them upright. A top-down camera (up axis horizontal) is
    left alone."""
    import mujoco
    mujoco.mj_forward(model, data)
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    up_in_world = data.cam_xmat[cam].reshape(3, 3)[:, 1]  # camera frame: x right, y up, -z forward
    return bool(up_in_world[2] < -1e-6)


@dataclass
class ExpertEpisode:
    task: str
    episode_seed: int
    actions: np.ndarray  # horizon x 4, clipped
    success: np.ndarray  # horizon bool: the success flag after each action

    @property
    def first_success_step(self) -> int | None:
        hits = np.flatnonzero(self.success)
        return int(hits[0]) if hits.size else None


def run_expert(env: MetaWorldEnv, seed: int, horizon: int, expert=None) -> ExpertEpisode:
    """One expert episode, physics only."""
    expert = expert or expert_policy(env.task)
    obs = env.reset(seed)
    actions = np.zeros((horizon, 4), dtype=np.float32)
    success = np.zeros(horizon, dtype=bool)
    for t in range(horizon):
        actions[t] = expert(obs)
        obs, success[t] = env.step(actions[t])
    return ExpertEpisode(env.task, seed, actions, success)


def collect_demos(spec: TaskSpec, config: DemoConfig) -> tuple[list[tuple[int, ExpertEpisode]], float]:
    """(attempt, episode) of the first `demos_per_task` successful expert episodes of a task, and the
    control period (seconds of simulated time per step)."""
    kept = []
    with MetaWorldEnv(spec.name) as env:
        expert = expert_policy(spec.name)
        for attempt in range(config.max_attempts):
            episode = run_expert(env, episode_seed(config.seed, "demo", spec.name, attempt), spec.horizon, expert)
            if episode.first_success_step is not None:
                kept.append((attempt, episode))
                if len(kept) == config.demos_per_task:
                    return kept, env.dt
    raise LayoutError(f"source 'metaworld': the {spec.name} expert succeeded in only {len(kept)} of "
                      f"{config.max_attempts} episodes within {spec.horizon} steps, {config.demos_per_task} "
                      "are needed; raise max_attempts or the horizon in the recipe")


# ------------------------------------------------------------------------------------------ the source

def _round(values: Iterable[float]) -> list[float]:
    return [round(float(v), 6) for v in values]


@register
class MetaWorld(Source):
    name = "metaworld"
    dirname = ""  # generated: nothing is read from the data root
    splits = ("train",)
    default_splits = ("train",)
    layout = "nothing: scripted-expert episodes are simulated and rendered (Meta-World 3.x, MuJoCo 3)"
    kind = "Robot"
    needs_raw_data = False  # the runner accepts a missing data root for recipes made only of such sources
    seeded_by_build = True  # the runner hands its --seed to options["seed"]

    def check(self, root: Path, splits: Iterable[str]) -> None:
        config = DemoConfig.from_options(self.options)
        tasks = set(known_tasks())
        for spec in config.tasks:
            if spec.name not in tasks:
                raise LayoutError(f"source 'metaworld': unknown task {spec.name!r} in the recipe; expected a v3 "
                                  "task name such as hammer-v3")
            if spec.horizon <= 0 or spec.horizon > 500:
                raise LayoutError(f"source 'metaworld': task {spec.name} has horizon {spec.horizon}; expected "
                                  "1..500 (Meta-World truncates episodes at 500 steps)")

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        config = DemoConfig.from_options(self.options)
        render = config.render.to_dict()
        sim = versions()
        for task_index, spec in enumerate(config.tasks):
            demos, dt = collect_demos(spec, config)
            for episode, (attempt, demo) in enumerate(demos):
                uid = f"metaworld/{spec.name}/{episode:03d}"
                for step in range(spec.horizon):
                    yield Record(
                        id=f"{uid}/{step:03d}", source=self.name, source_split="train",
                        source_path=uid,  # simulated, nothing on disk: the episode
                        label=spec.name, label_index=task_index, video_uid=uid,
                        frame_time_s=round(step * dt, 6), frame_index=step,
                        meta={"task": spec.name, "episode": episode, "step": step,
                              "action": _round(demo.actions[step]), "success": bool(demo.success[step]),
                              "camera": spec.camera, "horizon": spec.horizon, "episode_seed": demo.episode_seed,
                              "attempt": attempt, "first_success_step": demo.first_success_step,
                              "width": config.render.width, "height": config.render.height,
                              "render": render, "versions": sim})

    def load(self, root: Path, records: list[Record]) -> Iterator[tuple[Record, Any]]:
        from PIL import Image

        episodes: dict[str, list[Record]] = {}
        for rec in records:
            episodes.setdefault(rec.video_uid, []).append(rec)
        envs: dict[tuple[str, str, RenderSettings], MetaWorldEnv] = {}
        try:
            for uid in sorted(episodes):  # locality: one replay per episode, frames in step order
                recs = sorted(episodes[uid], key=lambda r: r.frame_index)
                meta = recs[0].meta
                settings = RenderSettings.from_dict(meta["render"])
                key = (meta["task"], meta["camera"], settings)
                if key not in envs:
                    envs[key] = MetaWorldEnv(meta["task"], meta["camera"], settings)
                yield from _replay(envs[key], recs, Image)
        finally:
            for env in envs.values():
                env.close()


def _replay(env: MetaWorldEnv, recs: list[Record], Image) -> Iterator[tuple[Record, Any]]:
    expert = expert_policy(env.task)
    obs = env.reset(recs[0].meta["episode_seed"])
    wanted = {r.frame_index: r for r in recs}
    last = max(wanted)
    for step in range(last + 1):
        action = expert(obs)
        rec = wanted.get(step)
        if rec is not None:
            if not np.allclose(action, rec.meta["action"], atol=1e-5):
                # Not the recorded episode any more: reject it and every later frame of it.
                for later in recs:
                    if later.frame_index >= step:
                        yield later, Reject("replay diverged", f"{rec.id}: expert action {action.tolist()} "
                                            f"!= recorded {rec.meta['action']}")
                return
            yield rec, Image.fromarray(env.render())
        obs, _ = env.step(action)

