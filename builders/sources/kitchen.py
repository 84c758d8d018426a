"""Franka Kitchen demonstrations, rendered: the `kitchen` source (no raw data).

A thin source over :mod:`slotmim_core.robots.kitchen` (environment, tasks, cameras, demonstrators). Like the
`metaworld` source: `records()` runs each task's demonstrator physics-only to find the first `demos_per_task`
successful episodes (success: Hu's test, mj_envs' `solved`, on more than 5 of the 50 steps); `load()` replays
them from their seeds with rendering on. The demonstrator is the scripted IK expert or, where no script reaches
Hu's region (`DEMONSTRATORS`), the sampling-based MPC planner; a scripted episode is replayed by running the
script again (a frame whose action differs from the recorded one is rejected), a planned one by sending the
recorded actions (planning is not repeated), and an episode whose replayed success flags differ from the
recorded ones is rejected from there on.

Episode seeds are `slotmim_core.robots.episode_seed(seed, "demo", task, attempt)` (the suites' one rule);
evaluation episodes use the stream "eval", so no evaluation episode is a demonstration.

Recipe options (see `builders/recipes/kitchen-demos.toml`)::

    tasks = [{name = "micro_open"}, ...]    # camera and horizon default to Hu's (left_cap2/right_cap2, 50)
    demos_per_task = 25, max_attempts = 100, width = 224, height = 224
    shadows = false, reflections = false, multisamples = 0
    episode_cache = true    # planned episodes cached under $SLOTMIM_CACHE/kitchen-episodes (~/.cache/slotmim)

A record per frame: id `kitchen/<task>/<episode>/<step>`, `label` = task, `video_uid` = the episode, and `meta` =
{task, episode, step, action (9 joint velocities, clipped), state (the 9 arm and finger joint positions the
policy would observe, before the action), objects (mj_envs' 15 object joint values, before the action),
element (the task's joint positions in gymnasium-robotics' element), success (Hu's test after the action),
gymnasium_success (gymnasium-robotics' rule after the action), demonstrator ("script" or "planner"), camera,
horizon, episode_seed, attempt, first_success_step, success_steps, gymnasium_success_steps, render, versions}.
Frame t is the observation before action t.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slotmim_core.robots import episode_seed, get_suite
from slotmim_core.robots.rendering import RenderSettings

from .base import LayoutError, Record, Reject, Source, register


@dataclass(frozen=True)
class KitchenDemoTask:
    name: str
    camera: str
    horizon: int


def _suite():
    """The Kitchen suite module, from the suite registry (imported on first use: ~0.2 s)."""
    return get_suite("kitchen")


def _config(options: dict[str, Any], seed: int | None = None):
    """(tasks, demos per task, max attempts, seed, render settings); ``seed``: the build's (None: options')."""
    raw = options.get("tasks")
    if not raw:
        raise LayoutError("source 'kitchen': the recipe lists no tasks; expected options.tasks = "
                          f"[{{name = \"micro_open\"}}, ...] with names from {', '.join(_suite().TASKS)}")
    tasks = []
    for item in raw:
        if not isinstance(item, dict) or "name" not in item:
            raise LayoutError(f"source 'kitchen': task entry {item!r} needs a name, e.g. {{name = \"micro_open\"}}")
        name = str(item["name"])
        if name not in _suite().TASKS:
            raise LayoutError(f"source 'kitchen': unknown task {name!r} in the recipe; expected one of "
                              f"{', '.join(_suite().TASKS)}")
        spec = _suite().TASKS[name]
        horizon = int(item.get("horizon", spec.horizon))
        if not 0 < horizon <= 280:
            raise LayoutError(f"source 'kitchen': task {name} has horizon {horizon}; expected 1..280")
        tasks.append(KitchenDemoTask(name, str(item.get("camera", spec.camera)), horizon))
    return (tasks, int(options.get("demos_per_task", 25)), int(options.get("max_attempts", 100)),
            int(options.get("seed", 0)) if seed is None else seed, RenderSettings.from_dict(options))


def _round(values) -> list[float]:
    return [round(float(v), 6) for v in values]


@register
class Kitchen(Source):
    name = "kitchen"
    dirname = ""  # generated: nothing is read from the data root
    splits = ("train",)
    default_splits = ("train",)
    layout = "nothing: scripted-expert episodes are simulated and rendered (gymnasium-robotics FrankaKitchen-v1)"
    kind = "Robot"
    needs_raw_data = False
    seeded_by_build = True
    known_options = ("tasks", "demos_per_task", "max_attempts", "episode_cache", "width", "height", "shadows",
                     "reflections", "multisamples", "resize")  # RenderSettings' keys from width on

    def check(self, root: Path, splits: Iterable[str]) -> None:
        _config(self.options, self.seed)

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        tasks, demos_per_task, max_attempts, seed, render = _config(self.options, self.seed)
        # Planned episodes (about a second of planning a step) are cached physics-only, keyed by the code that
        # planned them: a rebuild, or a build after the benchmark, plans nothing twice.
        cache = _suite().default_episode_cache() if self.options.get("episode_cache", True) else None
        sim = _suite().versions()
        for task_index, spec in enumerate(tasks):
            kept = 0
            with _suite().KitchenEnv(spec.name) as env:
                min_steps = env.spec.success_steps
                for attempt in range(max_attempts):
                    ep_seed = episode_seed(seed, "demo", spec.name, attempt)
                    episode = _suite().demonstrate(env, ep_seed, spec.horizon, cache)
                    steps = list(zip(episode.states, episode.objects, episode.actions, episode.success,
                                     episode.gymnasium, episode.elements))
                    flags = np.asarray(episode.success)
                    if flags.sum() <= min_steps:
                        continue
                    first = int(np.flatnonzero(flags)[0])
                    gym_steps = int(sum(s[4] for s in steps))
                    uid = f"kitchen/{spec.name}/{kept:03d}"
                    for step, (state, objects, action, solved, gym, element) in enumerate(steps):
                        yield Record(
                            id=f"{uid}/{step:03d}", source=self.name, source_split="train", source_path=uid,
                            label=spec.name, label_index=task_index, video_uid=uid,
                            frame_time_s=round(step * env.dt, 6), frame_index=step,
                            meta={"task": spec.name, "episode": kept, "step": step, "action": _round(action),
                                  "state": _round(state), "objects": _round(objects), "element": _round(element),
                                  "success": bool(solved), "gymnasium_success": bool(gym),
                                  "demonstrator": _suite().demonstrator_name(spec.name), "camera": spec.camera,
                                  "horizon": spec.horizon, "episode_seed": ep_seed, "attempt": attempt,
                                  "first_success_step": first, "success_steps": int(flags.sum()),
                                  "gymnasium_success_steps": gym_steps, "width": render.width,
                                  "height": render.height, "render": render.to_dict(), "versions": sim})
                    kept += 1
                    if kept == demos_per_task:
                        break
            if kept < demos_per_task:
                raise LayoutError(f"source 'kitchen': the {spec.name} demonstrator succeeded in only {kept} of "
                                  f"{max_attempts} episodes, {demos_per_task} are needed; raise max_attempts in "
                                  "the recipe (docs/kitchen.md lists the expert's success rates)")

    def load(self, root: Path, records: list[Record]) -> Iterator[tuple[Record, Any]]:
        from PIL import Image

        suite = _suite()
        cache = suite.default_episode_cache() if self.options.get("episode_cache", True) else None

        episodes: dict[str, list[Record]] = {}
        for rec in records:
            episodes.setdefault(rec.video_uid, []).append(rec)
        envs: dict[tuple, Any] = {}
        try:
            for uid in sorted(episodes):
                recs = sorted(episodes[uid], key=lambda r: r.frame_index)
                meta = recs[0].meta
                settings = RenderSettings.from_dict(meta["render"])
                key = (meta["task"], meta["camera"], settings)
                if key not in envs:
                    envs[key] = suite.KitchenEnv(meta["task"], meta["camera"], settings)
                env = envs[key]
                # A scripted episode is replayed by its script (checked against the recorded actions); a
                # planned one by its actions as the demonstrator sent them (the planner rounds them as the
                # catalog does): the whole episode from the episode cache, or planned again (deterministic given
                # the seed) where there is none, since a shard may hold only some of an episode's frames and a
                # planner that skips steps would plan the others differently.
                scripted = meta.get("demonstrator", "script") == "script"
                planned = None
                if not scripted:
                    planned = suite.demonstrate(env, meta["episode_seed"], meta["horizon"], cache).actions
                env.reset(meta["episode_seed"])
                expert = suite.KitchenExpert(env.task) if scripted else None
                wanted = {r.frame_index: r for r in recs}
                for step in range(max(wanted) + 1):
                    rec = wanted.get(step)
                    if scripted:
                        action = np.asarray(expert(env), dtype=np.float64)
                    else:
                        action = np.asarray(planned[step], dtype=np.float64)
                    if rec is None:
                        env.step(action)
                        continue
                    why = ""
                    if not np.allclose(action, rec.meta["action"], atol=1e-5):
                        why = (f"{rec.id}: demonstrator action {np.round(action, 6).tolist()} != recorded "
                               f"{rec.meta['action']}")
                    else:
                        frame = Image.fromarray(env.render())
                        _, solved = env.step(action)
                        if solved != rec.meta["success"]:
                            why = f"{rec.id}: replayed success {solved} != recorded {rec.meta['success']}"
                    if why:
                        for later in recs:
                            if later.frame_index >= step:
                                yield later, Reject("replay diverged", why)
                        break
                    yield rec, frame
        finally:
            for env in envs.values():
                env.close()
