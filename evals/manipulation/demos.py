"""Demonstrations of a ``metaworld-demos`` catalog, grouped by task, and the frame codec shared with rollouts.

A demo frame is a JPEG inside a shard: rendered by ``slotmim_core.robots.metaworld.MetaWorldEnv`` and encoded by
the builder's image stage with the build's ``max_side`` and ``quality`` (``build.json``). A rollout frame must
look the same to the encoder, so :class:`FrameCodec` sends it through that very image stage (the core's codec,
``slotmim_core.images.process``) and both then share :meth:`FrameCodec.decode` (decode, resize to the encoder's
input size; :mod:`evals.manipulation.frames`). Camera, horizon and render settings come from the catalog rows,
never from defaults.
"""

from __future__ import annotations

import json
import logging
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import pyarrow.parquet as pq

from builders.build import BuildOptions, build
from builders.recipes import Component, Recipe, get_recipe
from evals.catalogs import CatalogImages, CatalogRows
from evals.errors import EvalInputError
from evals.manipulation.frames import FrameCodec
from slotmim_core import robots
from slotmim_core.catalogs import Catalog, catalogs_root, is_finished
from slotmim_core.robots import TaskSpec
from slotmim_core.robots.rendering import RenderSettings

log = logging.getLogger(__name__)


def task_spec(suite: str, meta: dict) -> TaskSpec:
    """The protocol of a demo task: camera, horizon and action repeat as recorded in the catalog; the
    success rule from the suite's task table (the suite's first task's for a task outside it)."""
    tasks = robots.get_suite(suite).TASKS
    known = tasks.get(meta["task"]) or next(iter(tasks.values()))
    return TaskSpec(suite, meta["task"], meta["camera"], int(meta["horizon"]), int(meta.get("action_repeat", 1)),
                    known.success_steps)


@dataclass
class DemoSet:
    """The demonstrations of one task, in (episode, step) order."""

    task: str
    spec: TaskSpec  # suite, camera, horizon (environment steps), action repeat, success rule
    render: RenderSettings
    codec: FrameCodec
    catalog: Path
    build_digest: str
    ids: list[str]
    episodes: np.ndarray  # N episode indices
    steps: np.ndarray  # N step indices
    actions: np.ndarray  # N x A float32, the expert's (clipped) actions
    success: np.ndarray  # N bool, success flag after each action (its last environment step)
    episode_seeds: dict[int, int] = field(default_factory=dict)  # episode -> environment seed
    images: Optional[CatalogImages] = None

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def suite(self) -> str:
        return self.spec.suite

    @property
    def camera(self) -> str:
        return self.spec.camera

    @property
    def horizon(self) -> int:
        return self.spec.horizon

    @property
    def num_episodes(self) -> int:
        return len(np.unique(self.episodes))

    def frame_bytes(self, index: int) -> bytes:
        return self.images.read_bytes(int(index))

    def frames(self, indices, img_size: int) -> np.ndarray:
        """B x S x S x 3 uint8 frames of the given row indices."""
        return np.stack([self.codec.decode(self.frame_bytes(i), img_size) for i in indices])


def read_demos(catalog: Path | str, tasks: Optional[list[str]] = None,
               demos_per_task: Optional[int] = None) -> dict[str, DemoSet]:
    """Demo sets of a catalog, one per task (the catalog's task order); ``demos_per_task`` keeps the first N
    episodes of each task (episodes are numbered in the order the expert produced them)."""
    opened = Catalog.open(catalog)  # the one finished-build rule: its one-line errors pass through
    parquet, info = opened.path, opened.info
    params = info.params
    codec = FrameCodec(int(params.get("max_side", 512)), int(params.get("quality", 90)))
    columns = ["id", "source", "shard", "offset", "size", "label", "meta"]
    schema = pq.read_schema(parquet)
    missing = [c for c in columns if c not in schema.names]
    if missing:
        raise EvalInputError(f"catalog {parquet} lacks columns {', '.join(missing)}; rebuild it with `builders build`")
    table = pq.read_table(parquet, columns=columns).to_pydict()
    rows_by_task: dict[str, list[tuple]] = defaultdict(list)
    task_order: list[str] = []
    suites: dict[str, str] = {}
    for i, source in enumerate(table["source"]):
        if table["meta"][i] is None:
            continue
        meta = json.loads(table["meta"][i])
        suite = meta.get("suite", source)
        if suite not in robots.SUITES or not {"task", "episode", "step", "action"} <= set(meta):
            continue
        task = meta["task"]
        suites[task] = suite
        if task not in rows_by_task:
            task_order.append(task)
        rows_by_task[task].append((meta["episode"], meta["step"], i, meta))
    if not rows_by_task:
        raise EvalInputError(f"catalog {parquet} holds no robot demonstrations ({', '.join(robots.SUITES)}); build one "
                             "with `builders build metaworld-demos` (or kitchen-demos) and pass its folder")
    wanted = list(tasks) if tasks else task_order
    unknown = [t for t in wanted if t not in rows_by_task]
    if unknown:
        raise EvalInputError(f"catalog {parquet} has no demos of {', '.join(unknown)}; it holds "
                             f"{', '.join(task_order)}")
    out = {}
    for task in wanted:
        rows = sorted(rows_by_task[task], key=lambda r: (r[0], r[1]))
        episodes_present = sorted({r[0] for r in rows})
        if demos_per_task is not None:
            if len(episodes_present) < demos_per_task:
                raise EvalInputError(f"catalog {parquet} has {len(episodes_present)} demos of {task}, "
                                     f"{demos_per_task} were asked for; pass --demos-per-task "
                                     f"{len(episodes_present)} or rebuild with more")
            keep = set(episodes_present[:demos_per_task])
            rows = [r for r in rows if r[0] in keep]
        first = rows[0][3]
        render = RenderSettings.from_dict(first["render"])
        for r in rows:
            if r[3]["camera"] != first["camera"] or RenderSettings.from_dict(r[3]["render"]) != render:
                raise EvalInputError(f"catalog {parquet}: {task} frames were rendered with different cameras or "
                                     "render settings; rebuild the catalog")
        index = [r[2] for r in rows]
        catalog_rows = CatalogRows(
            path=parquet, ids=[table["id"][i] for i in index], shards=[table["shard"][i] for i in index],
            offsets=np.asarray([table["offset"][i] for i in index], dtype=np.int64),
            sizes=np.asarray([table["size"][i] for i in index], dtype=np.int64), labels=None)
        out[task] = DemoSet(
            task=task, spec=task_spec(suites[task], first), render=render, codec=codec,
            catalog=parquet, build_digest=str(info.plan_digest or ""), ids=catalog_rows.ids,
            episodes=np.asarray([r[0] for r in rows], dtype=np.int64),
            steps=np.asarray([r[1] for r in rows], dtype=np.int64),
            actions=np.asarray([r[3]["action"] for r in rows], dtype=np.float32),
            success=np.asarray([bool(r[3]["success"]) for r in rows]),
            episode_seeds={int(r[0]): int(r[3]["episode_seed"]) for r in rows},
            images=CatalogImages(catalog_rows, img_size=render.output_size[0]))
    return out


# ------------------------------------------------------------------------------------------ building

def default_catalogs_root() -> Path:
    return catalogs_root()


def restricted_recipe(recipe: str, name: str, tasks: list[str], demos_per_task: int) -> Recipe:
    """``recipe`` restricted to ``tasks`` (all when empty) and at most ``demos_per_task`` demos, named ``name``: a
    :class:`Recipe` for ``builders.build.build`` (its type, provenance and [defaults] kept; its file recorded as
    the one it derives from)."""
    base = get_recipe(recipe)
    comps = [c for c in base.components if c.options.get("tasks")]  # the simulated-demo component
    if len(comps) != 1:
        raise EvalInputError(f"recipe {recipe} has no single component with options.tasks (a robot demo source); "
                             "pass --catalog of a built one")
    options = dict(comps[0].options)
    known = [t["name"] for t in options.get("tasks", [])]
    unknown = [t for t in tasks if t not in known]
    if unknown:
        raise EvalInputError(f"recipe {recipe} has no task {unknown[0]!r}; its tasks: {', '.join(known)}")
    if tasks:
        options["tasks"] = [t for t in options["tasks"] if t["name"] in tasks]
    options["demos_per_task"] = min(int(options.get("demos_per_task", 25)), int(demos_per_task))
    description = f"{base.name} restricted to {len(options['tasks'])} task(s) x {options['demos_per_task']} demos"
    return Recipe(name=name, description=description, type=base.type, provenance=base.provenance,
                  components=(Component(source=comps[0].source, splits=None, count=None, options=options),),
                  defaults=dict(base.defaults), path=base.path)


def ensure_demo_catalog(catalog_dir: Path, recipe: str, tasks: list[str], demos_per_task: int, *,
                        seed: int = 0, workers: int = 0) -> Path:
    """Build the demo catalog ``catalog_dir`` if it is not a finished build: ``recipe`` itself when the folder is
    named after it, else the recipe restricted to ``tasks`` x ``demos_per_task`` (the cpu-smoke catalog), passed
    to the builder as a :class:`Recipe` object. The builder's one-line errors pass through."""
    catalog_dir = Path(catalog_dir)
    if is_finished(catalog_dir):
        return catalog_dir
    source: str | Recipe = recipe
    if catalog_dir.name != recipe:
        source = restricted_recipe(recipe, catalog_dir.name, tasks, demos_per_task)
    what = recipe if isinstance(source, str) else f"{recipe} restricted to {', '.join(tasks) or 'every task'}"
    log.info(f"building the demo catalog {catalog_dir} from {what} (seed {seed}); later runs reuse it")
    build(BuildOptions(recipe=source, data_root=Path("datasets"), out=catalog_dir.parent, workers=workers,
                       seed=seed, name=catalog_dir.name))
    return catalog_dir


# ------------------------------------------------------------------------------------------ suites

def selected_suites(suite: str) -> list[str]:
    """``metaworld``, ``kitchen`` or ``all`` -> the suites to evaluate; ``all`` skips (and logs) suites whose
    package is not installed here."""
    available = robots.available_suites()
    if suite == "all":
        for name in robots.SUITES:
            if name not in available:
                log.warning("suite %s is not available here (%s); evaluating %s", name, robots.why_unavailable(name),
                            ", ".join(available) or "nothing")
        if not available:
            raise EvalInputError("no robot suite is available here: " + "; ".join(
                f"{name}: {robots.why_unavailable(name)}" for name in robots.SUITES))
        return available
    if suite not in robots.SUITES:
        raise EvalInputError(f"--suite {suite!r}: expected {', '.join(robots.SUITES)} or all")
    if suite not in available:
        raise EvalInputError(f"suite {suite!r} is not available here ({robots.why_unavailable(suite)})")
    return [suite]


def tasks_by_suite(tasks: list[str], suites: list[str]) -> dict[str, list[str]]:
    """A flat task list (``--tasks``) -> suite -> tasks, by the suites' task tables."""
    out: dict[str, list[str]] = {}
    for task in tasks:
        try:
            suite = robots.find_task(task, suites).suite
        except robots.RobotError as exc:
            if len(suites) != 1:  # a task outside the tables (a custom recipe's) needs --suite to place it
                raise EvalInputError(f"{exc}; pass --suite to name its suite") from None
            suite = suites[0]
        out.setdefault(suite, []).append(task)
    return out


def load_suite_demos(suites: list[str], tasks: dict[str, list[str]], demos_per_task: int, *,
                     catalogs: Optional[list[Path]] = None, catalog_names: Optional[dict[str, str]] = None,
                     recipes: Optional[dict[str, str]] = None, build: bool = True, seed: int = 0,
                     workers: int = 0, strict: bool = False) -> dict[str, DemoSet]:
    """The demo sets of every selected suite, in suite order.

    With ``catalogs``: the tasks of those catalogs that belong to the selected suites (``strict``: every task
    of ``tasks`` must be there; otherwise a suite a catalog holds nothing of is skipped). Otherwise each suite's
    catalog ``catalog_names[suite]`` under the catalogs root, built from ``recipes[suite]`` (restricted to the
    suite's ``tasks`` x ``demos_per_task``) on first use when ``build``."""
    out: dict[str, DemoSet] = {}
    if catalogs:
        # A task may be in any of the catalogs (e.g. a suite's tasks built as two catalogs): the first that holds
        # it is read; a task is missing only when none holds it.
        found = [(path, read_demos(path, None, None)) for path in catalogs]
        where = "catalog" if len(catalogs) == 1 else "catalogs"
        for suite in suites:
            holder: dict[str, Path] = {}
            for path, held in found:
                for task, demos in held.items():
                    if demos.suite == suite:
                        holder.setdefault(task, path)
            wanted = tasks.get(suite) or list(holder)
            missing = [t for t in wanted if t not in holder]
            if missing and (strict or len(catalogs) == 1 and holder):
                raise EvalInputError(f"{where} {', '.join(map(str, catalogs))} ha{'s' if len(catalogs) == 1 else 've'}"
                                     f" no demos of {', '.join(missing)}; "
                                     f"{'it holds' if len(catalogs) == 1 else 'they hold'} "
                                     f"{', '.join(t for _, held in found for t in held)}")
            wanted = [t for t in wanted if t in holder]
            if not wanted:
                log.info("%s %s hold%s no %s demos: suite %s skipped", where, ", ".join(map(str, catalogs)),
                         "s" if len(catalogs) == 1 else "", suite, suite)
            read = {}
            for path in catalogs:
                mine = [t for t in wanted if holder[t] == path]
                if mine:
                    read.update(read_demos(path, mine, demos_per_task))
            out.update((t, read[t]) for t in wanted)  # in the asked-for order
        if not out:
            raise EvalInputError(f"the catalog(s) {', '.join(map(str, catalogs))} hold no demos of the suite(s) "
                                 f"{', '.join(suites)}")
        return out
    root = default_catalogs_root()
    for suite in suites:
        name = (catalog_names or {}).get(suite)
        if not name:
            raise EvalInputError(f"the preset names no demo catalog for suite {suite!r} (demos_catalogs)")
        folder = root / name
        if build:
            ensure_demo_catalog(folder, (recipes or {}).get(suite, name), tasks.get(suite, []), demos_per_task,
                                seed=seed, workers=workers)
        out.update(read_demos(folder, tasks.get(suite) or None, demos_per_task))
    return out
