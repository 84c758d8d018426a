"""Meta-World 3.x scripted-expert demonstrations, rendered: the `metaworld` source (no raw data).

A thin reader over the simulator package :mod:`slotmim_core.robots.metaworld` (environment, renderer, experts,
masks), which the behaviour-cloning evaluation (`evals.manipulation`) uses too, with the settings recorded in
the demo catalog, so demos and rollouts cannot drift apart (camera, size, shadows, reflections, anti-aliasing,
the 180-degree fix of the corner cameras, action clipping, action repeat).

`records()` runs each task's scripted expert physics-only, which is fast (about 1-3 ms a step, no rendering),
to learn which episodes succeed within the task's horizon and what the expert does; only successful episodes
become records, one record per policy step. `load()` replays those episodes from their seeds with rendering
on and checks that the replayed expert issues the recorded action at every stored step (MuJoCo is
deterministic; a mismatch becomes a Reject, never a silently different frame).

Everything a frame depends on is a function of (build seed, task, attempt): the episode seed is
BLAKE2b(seed, "demo", task, attempt), which seeds the environment's own generator of initial object and goal
positions. Evaluation rollouts draw their episodes from the stream "eval" instead, so no evaluation episode
is a demonstration.

Recipe options (`[[components]] options = {...}`, see `builders/recipes/metaworld-demos.toml`)::

    tasks = [{name = "hammer-v3", camera = "corner3", horizon = 125, action_repeat = 2, success_steps = 10}, ...]
    demos_per_task = 25        # successful episodes kept per task
    max_attempts = 200         # episodes tried per task before giving up
    width = 640, height = 480  # rendered frame size
    resize = 224               # then resized to 224 x 224 (0: keep the rendered size)
    shadows = false, reflections = false, multisamples = 0   # see RenderSettings

`horizon` counts environment steps; the expert decides every `action_repeat` of them (default 1), so an
episode has ceil(horizon / action_repeat) policy steps, and as many frames. An episode is kept when its success
flag is set on more than `success_steps` policy steps (default 0: at some step; hu2023pre's rule: 10). A record
per frame: id
`metaworld/<task>/<episode>/<step>`, `label` = task, `video_uid` = the episode, `frame_index` = step (policy
steps), `frame_time_s` = step x action_repeat x control period, and `meta` = {task, episode, step, action (the
expert's action at this frame, clipped to the action space as the environment does), success (the task's
success flag after that action's last environment step), camera, horizon, action_repeat, episode_seed,
attempt, first_success_step, render settings, versions}. Frame t is the observation before action t.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slotmim_core.robots import TaskSpec, episode_seed, get_suite, policy_step, run_policy_episode
from slotmim_core.robots.rendering import RenderSettings

from .base import LayoutError, Record, Reject, Source, register

MAX_HORIZON = 500  # Meta-World truncates episodes at 500 environment steps


@dataclass(frozen=True)
class DemoConfig:
    tasks: tuple  # of slotmim_core.robots.TaskSpec
    demos_per_task: int = 25
    max_attempts: int = 200
    seed: int = 0
    render: Any = None  # RenderSettings

    @classmethod
    def from_options(cls, options: dict[str, Any], seed: int | None = None) -> "DemoConfig":
        """The recipe's options; ``seed``: the build's (None: the options' seed, else 0)."""
        raw = options.get("tasks")
        if not raw:
            raise LayoutError("source 'metaworld': the recipe lists no tasks; expected options.tasks = "
                              "[{name = \"hammer-v3\", camera = \"corner3\", horizon = 125}, ...]")
        tasks = []
        for item in raw:
            try:
                tasks.append(TaskSpec("metaworld", str(item["name"]), str(item["camera"]), int(item["horizon"]),
                                      action_repeat=int(item.get("action_repeat", 1)),
                                      success_steps=int(item.get("success_steps", 0))))
            except (KeyError, TypeError, ValueError, AttributeError):
                raise LayoutError(f"source 'metaworld': task entry {item!r} needs name, camera and horizon "
                                  "(and optionally action_repeat, success_steps: integers)") from None
        return cls(tuple(tasks), int(options.get("demos_per_task", 25)), int(options.get("max_attempts", 200)),
                   int(options.get("seed", 0)) if seed is None else seed, RenderSettings.from_dict(options))


def _suite():
    """The Meta-World suite module, from the suite registry (imported on first use: ~0.2 s)."""
    return get_suite("metaworld")


@dataclass
class Demo:
    attempt: int
    episode_seed: int
    actions: np.ndarray  # policy_steps x 4, clipped
    success: np.ndarray  # policy_steps bool

    @property
    def first_success_step(self) -> int | None:
        hits = np.flatnonzero(self.success)
        return int(hits[0]) if hits.size else None


def collect_demos(spec, config: DemoConfig) -> tuple[list[Demo], float]:
    """The first `demos_per_task` successful expert episodes of a task (success flag on more than
    `spec.success_steps` policy steps; 0: at some step), physics only, and the control period (seconds of
    simulated time per environment step)."""

    kept = []
    with _suite().make_env(spec.name) as env:
        expert = _suite().make_expert(env)
        for attempt in range(config.max_attempts):
            seed = episode_seed(config.seed, "demo", spec.name, attempt)
            actions, success, _ = run_policy_episode(env, lambda obs, _frame: expert(obs), seed, spec)
            if int(success.sum()) > spec.success_steps:
                kept.append(Demo(attempt, seed, actions, success))
                if len(kept) == config.demos_per_task:
                    return kept, env.dt
    raise LayoutError(f"source 'metaworld': the {spec.name} expert succeeded (on more than {spec.success_steps} "
                      f"steps) in only {len(kept)} of {config.max_attempts} episodes within {spec.horizon} steps, "
                      f"{config.demos_per_task} "
                      "are needed; raise max_attempts or the horizon in the recipe")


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
    seeded_by_build = True  # the build hands its --seed to the reader's seed
    known_options = ("tasks", "demos_per_task", "max_attempts", "width", "height", "shadows", "reflections",
                     "multisamples", "resize")  # RenderSettings' keys from width on

    def check(self, root: Path, splits: Iterable[str]) -> None:
        config = DemoConfig.from_options(self.options, self.seed)
        tasks = set(_suite().known_tasks())
        for spec in config.tasks:
            if spec.name not in tasks:
                raise LayoutError(f"source 'metaworld': unknown task {spec.name!r} in the recipe; expected a v3 "
                                  "task name such as hammer-v3")
            if spec.horizon <= 0 or spec.horizon > MAX_HORIZON:
                raise LayoutError(f"source 'metaworld': task {spec.name} has horizon {spec.horizon}; expected "
                                  f"1..{MAX_HORIZON} (Meta-World truncates episodes at {MAX_HORIZON} steps)")
            if spec.action_repeat < 1:
                raise LayoutError(f"source 'metaworld': task {spec.name} has action_repeat {spec.action_repeat}; "
                                  "expected 1 or more")

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        config = DemoConfig.from_options(self.options, self.seed)
        render = config.render.to_dict()
        sim = _suite().versions()
        for task_index, spec in enumerate(config.tasks):
            demos, dt = collect_demos(spec, config)
            for episode, demo in enumerate(demos):
                uid = f"metaworld/{spec.name}/{episode:03d}"
                for step in range(spec.policy_steps):
                    yield Record(
                        id=f"{uid}/{step:03d}", source=self.name, source_split="train",
                        source_path=uid,  # simulated, nothing on disk: the episode
                        label=spec.name, label_index=task_index, video_uid=uid,
                        frame_time_s=round(step * spec.action_repeat * dt, 6), frame_index=step,
                        meta={"task": spec.name, "episode": episode, "step": step,
                              "action": _round(demo.actions[step]), "success": bool(demo.success[step]),
                              "camera": spec.camera, "horizon": spec.horizon, "action_repeat": spec.action_repeat,
                              "episode_seed": demo.episode_seed, "attempt": demo.attempt,
                              "kept_if_success_on_more_than": spec.success_steps,
                              "first_success_step": demo.first_success_step,
                              "width": config.render.output_size[0], "height": config.render.output_size[1],
                              "render": render, "versions": sim})

    def load(self, root: Path, records: list[Record]) -> Iterator[tuple[Record, Any]]:
        from PIL import Image

        episodes: dict[str, list[Record]] = {}
        for rec in records:
            episodes.setdefault(rec.video_uid, []).append(rec)
        envs: dict[tuple, Any] = {}
        try:
            for uid in sorted(episodes):  # locality: one replay per episode, frames in step order
                recs = sorted(episodes[uid], key=lambda r: r.frame_index)
                meta = recs[0].meta
                settings = RenderSettings.from_dict(meta["render"])
                key = (meta["task"], meta["camera"], settings)
                if key not in envs:
                    envs[key] = _suite().make_env(meta["task"], meta["camera"], settings)
                yield from _replay(envs[key], recs, Image)
        finally:
            for env in envs.values():
                env.close()


def _replay(env, recs: list[Record], Image) -> Iterator[tuple[Record, Any]]:
    expert = _suite().make_expert(env)
    meta = recs[0].meta
    repeat, left = int(meta.get("action_repeat", 1)), int(meta["horizon"])
    obs = env.reset(meta["episode_seed"])
    wanted = {r.frame_index: r for r in recs}
    for step in range(max(wanted) + 1):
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
        obs, _, taken = policy_step(env, action, repeat, left)
        left -= taken
