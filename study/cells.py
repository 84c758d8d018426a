"""The cell graph of a study: builds, training runs, exports and evaluations, each identified by a digest.

A cell's digest hashes everything that determines its output: a build's recipe file text, size, seed, image
options and the builder's version; a training run's fully resolved config (preset chain + overrides + seed) and
its catalog's build digest; an export's run digest; an evaluation's encoder identity (the export's digest, or a
given spec with the size and time of the files it names) and its protocol (every option of the evaluation, the
catalogs' digests). Two cells that are the same work (one build used by four methods, the k-NN train set that
is also a pre-training set) get one digest and are one cell; a changed input changes exactly the digests
downstream of it. Folders are named after the cell's key (``catalogs/<name>``, ``runs/<data>/<method>/s<seed>``,
``results/<kind>/<encoder>``), so a stale cell is redone in place.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import builders
from builders.recipes import get_recipe
from evals.manipulation.demos import selected_suites, tasks_by_suite
from evals.manipulation.presets import load_preset as load_manipulation_preset
from evals.manipulation.train import evaluation_points
from slotmim.config import load_preset, parse_override
from slotmim_core.catalogs import BadCatalog, BuildInfo
from slotmim_core.catalogs import data_root as default_data_root
from slotmim_core.errors import UserError
from slotmim_core.robots import get_suite

from .config import Study, StudyError, resolve_recipe

VOC_VAL_IMAGES = 1449  # Pascal VOC 2012 segmentation val: the objectness cost when the tree is not here


@dataclass
class Cell:
    key: str  # logical slot: build/<name>, train/<data>/<method>/s<seed>, export/..., eval/<kind>/<encoder>
    kind: str  # build, demos, train, export, eval
    digest: str
    deps: list[str]
    params: dict[str, Any]  # everything the worker needs (paths relative to the study folder)
    out: str  # output path relative to the study folder
    cost: float | None = None
    cost_unit: str = "image passes"
    gpus: int = 0
    aliases: list[str] = field(default_factory=list)  # other keys that were the same work

    @property
    def eval_kind(self) -> str:
        return self.params.get("eval", "") if self.kind == "eval" else ""

    def to_dict(self) -> dict:
        return asdict(self)


def digest_of(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def safe(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "._-" else "-" for ch in text).strip("-") or "cell"


class Graph:
    """Cells in insertion order (a valid topological order: every cell is added after its dependencies)."""

    def __init__(self, study: Study):
        self.study = study
        self.cells: dict[str, Cell] = {}
        self.by_digest: dict[str, str] = {}
        self.alias: dict[str, str] = {}

    def add(self, cell: Cell) -> Cell:
        existing = self.by_digest.get(cell.digest)
        if existing is not None:  # the same work under another name: one cell
            self.alias[cell.key] = existing
            self.cells[existing].aliases.append(cell.key)
            return self.cells[existing]
        if cell.key in self.cells:
            raise StudyError(f"study {self.study.path}: two different cells are both named {cell.key}")
        self.cells[cell.key] = cell
        self.by_digest[cell.digest] = cell.key
        return cell

    def resolve(self, key: str) -> str:
        return self.alias.get(key, key)

    def downstream(self, keys: set[str]) -> set[str]:
        out = set(keys)
        for key, cell in self.cells.items():
            if any(d in out for d in cell.deps):
                out.add(key)
        return out

    def upstream(self, keys: set[str]) -> set[str]:
        out, todo = set(), list(keys)
        while todo:
            key = todo.pop()
            if key in out:
                continue
            out.add(key)
            todo.extend(self.cells[key].deps)
        return out


# ------------------------------------------------------------------------------------------ builds

def _recipe(text: str):
    try:
        return get_recipe(text)  # RecipeError (a UserError) passes through: one line, exit 2
    except KeyError as exc:
        raise StudyError(f"{exc.args[0] if exc.args else exc}") from None


def _file_text(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


def _built_rows(study_dir: Path | None, out: str) -> int | None:
    """Rows of a finished build in the study folder (the real size of a count = "all" recipe)."""
    if study_dir is None:
        return None
    try:
        return BuildInfo.read(study_dir / out).images
    except BadCatalog:
        return None


def build_cell(graph: Graph, name: str, recipe_arg: str, size: int | None, seed: int, max_side: int,
               study_dir: Path | None, expected: int | None = None) -> Cell:
    recipe = _recipe(recipe_arg)
    identity = {"kind": "build", "recipe_text": _file_text(recipe.path) or recipe.name, "size": size, "seed": seed,
                "max_side": max_side, "builders": builders.__version__}
    out = f"catalogs/{name}"
    nominal = min(x for x in (size, recipe.size or expected) if x) if (size or recipe.size or expected) else None
    rows = _built_rows(study_dir, out) or nominal
    cell = Cell(key=f"build/{name}", kind="build", digest=digest_of(identity), deps=[], out=out,
                params={"name": name, "recipe": recipe_arg, "size": size, "seed": seed, "max_side": max_side,
                        "type": recipe.type, "nominal_images": nominal, "sample_tree": recipe.data_subdir == "sample"},
                cost=rows, cost_unit="images")
    return graph.add(cell)


def catalog_cell(graph: Graph, ref: str, study_dir: Path | None) -> Cell:
    """A catalog named in [eval]: a [[data]] entry's build, else a recipe built whole with seed 0."""
    entry = graph.study.data_named(ref)
    if entry is not None:
        return graph.cells[graph.resolve(f"build/{entry.name}")]
    recipe_arg = resolve_recipe(ref, graph.study.path.parent)
    recipe = _recipe(recipe_arg)
    return build_cell(graph, recipe.name, recipe_arg, None, 0, 512, study_dir)


# ------------------------------------------------------------------------------------------ training

def resolved_config(preset: str, overrides: list[str], where: str) -> dict:
    try:
        cfg = load_preset(preset)
        for text in overrides:
            cfg.update(parse_override(text), f"{where}: set {text!r}")
        cfg.validate(where)
    except UserError as exc:
        raise StudyError(f"{where}: {exc}") from None
    return cfg.to_dict()


def train_cost(cfg: dict, rows: int | None) -> tuple[int | None, int | None]:
    """(steps, image passes) of a run: steps x global batch (each image through the method's step once)."""
    batch = cfg["train"]["batch_size"]
    if cfg["train"]["max_steps"]:
        steps = cfg["train"]["max_steps"]
    elif rows:
        steps = max(1, round(cfg["train"]["epochs"] * max(1, rows // batch)))
    else:
        return None, None
    return steps, steps * batch


# ------------------------------------------------------------------------------------------ encoders

@dataclass
class Subject:
    """One encoder under evaluation."""
    name: str  # <data>/<method>/s<seed> or the [[encoder]] name
    spec: str  # an encoder spec; "study:<relative export path>" for a trained one
    method: str
    pretrain_dataset: str
    seed: int | None
    identity: str  # the export's digest, or the spec + file stamps
    deps: list[str]
    img_size: int | None  # the size it was trained at (None: the evaluation's default)
    prototypes: bool  # SlotMIM's prototypes come with it (K-bar needs them)


def spec_identity(spec: str) -> str:
    stamps = []
    _, _, rest = spec.partition(":")
    for part in rest.split("@"):
        path = Path(part)
        if part and path.exists():
            files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())[:50]
            for f in files:
                st = f.stat()
                stamps.append((str(f), st.st_size, st.st_mtime_ns))
    return digest_of({"spec": spec, "files": stamps})


# ------------------------------------------------------------------------------------------ the graph

def build_graph(study: Study, study_dir: Path | None = None) -> Graph:
    graph = Graph(study)
    where = f"study {study.path}"
    for entry in study.data:
        build_cell(graph, entry.name, entry.recipe, entry.size, entry.seed, entry.max_side, study_dir,
                   entry.expected_images)
    subjects: list[Subject] = []
    for method in study.methods:
        for entry in study.data:
            if method.data and entry.name not in method.data:
                continue
            build = graph.cells[graph.resolve(f"build/{entry.name}")]
            preset = method.preset_for(entry.name)
            for seed in study.seeds:
                overrides = [*method.overrides, f"train.seed={seed}"]
                cfg = resolved_config(preset, overrides, f"{where} [[method]] {method.name} on {entry.name}")
                name = f"{entry.name}/{method.name}/s{seed}"
                steps, passes = train_cost(cfg, build.cost)
                run_out = f"runs/{name}"
                batch = cfg["train"]["batch_size"]
                train = graph.add(Cell(
                    key=f"train/{name}", kind="train",
                    digest=digest_of({"kind": "train", "config": _identity_config(cfg), "catalog": build.digest}),
                    deps=[build.key], out=run_out, cost=passes,
                    gpus=max(1, math.ceil(batch / study.run.batch_per_gpu)),
                    params={"catalog": build.out, "preset": preset, "overrides": overrides, "steps": steps,
                            "batch_size": batch, "method": cfg["method"]}))
                export = graph.add(Cell(
                    key=f"export/{name}", kind="export", digest=digest_of({"kind": "export", "run": train.digest}),
                    deps=[train.key], out=f"{train.out}/teacher.safetensors", cost=0,
                    params={"checkpoint": f"{train.out}/checkpoints/last.pt"}))
                subjects.append(Subject(name=name, spec=f"study:{export.out}", method=method.name,
                                        pretrain_dataset=entry.name, seed=seed, identity=export.digest,
                                        deps=[export.key], img_size=cfg["model"]["img_size"],
                                        prototypes=cfg["method"] == "slotmim"))
    for enc in study.encoders:
        subjects.append(Subject(name=enc.name, spec=enc.spec, method=enc.method, pretrain_dataset=enc.pretrain_dataset,
                                seed=enc.seed, identity=spec_identity(enc.spec), deps=[], img_size=None,
                                prototypes=enc.method == "slotmim"))
    for kind in ("objectness", "kbar", "knn", "manipulation"):
        if kind in study.evals:
            add_evals(graph, kind, study.evals[kind], subjects, study_dir)
    return graph


def _identity_config(cfg: dict) -> dict:
    """The config without its free-text description (which changes no output)."""
    out = copy.deepcopy(cfg)
    out.pop("description", None)
    return out


def _img_size(study: Study, table: dict, subject: Subject) -> int:
    return table.get("img_size") or study.img_size or subject.img_size or 224


def _voc_images(voc_root: Path, split: str) -> int | None:
    for base in (voc_root / "voc" / "VOCdevkit" / "VOC2012", voc_root / "VOCdevkit" / "VOC2012", voc_root):
        ids = base / "ImageSets" / "Segmentation" / f"{split}.txt"
        if ids.is_file():
            return sum(1 for line in ids.read_text().splitlines() if line.strip())
    return None


def data_root_of(study: Study) -> Path:
    root = study.run.data_root
    if root and not Path(root).is_absolute():
        return (study.path.parent / root).resolve()
    return Path(root) if root else default_data_root().resolve()


def add_evals(graph: Graph, kind: str, table: dict, subjects: list[Subject], study_dir: Path | None) -> None:
    study = graph.study
    protocol: dict[str, Any] = {}
    deps: list[str] = []
    cost: float | None = None
    unit = "image passes"
    if kind == "objectness":
        voc = data_root_of(study) / table.get("voc_root", "")
        split = table.get("split", "val")
        protocol = {"voc_root": str(voc), "split": split, "limit": table.get("limit"),
                    "maps": table.get("maps", "auto"), "batch_size": table.get("batch_size", 32)}
        images = _voc_images(voc, split) or VOC_VAL_IMAGES
        cost = min(images, table.get("limit") or images)
    elif kind == "kbar":
        build = catalog_cell(graph, table.get("catalog", ""), study_dir) if table.get("catalog") else None
        if build is None:
            raise StudyError(f"study {study.path}: [eval.kbar] needs catalog = a [[data]] name or a recipe")
        protocol = {"catalog": build.out, "catalog_digest": build.digest, "where": table.get("where"),
                    "limit": table.get("limit"), "batch_size": table.get("batch_size", 32)}
        deps = [build.key]
        cost = min(x for x in (build.cost, table.get("limit")) if x) if (build.cost or table.get("limit")) else None
    elif kind == "knn":
        if not table.get("train") or not table.get("test"):
            raise StudyError(f"study {study.path}: [eval.knn] needs train and test (a [[data]] name or a recipe)")
        train, test = catalog_cell(graph, table["train"], study_dir), catalog_cell(graph, table["test"], study_dir)
        protocol = {"train": train.out, "test": test.out, "train_digest": train.digest, "test_digest": test.digest,
                    "k": table.get("k", 20), "temperature": table.get("temperature", 0.07),
                    "pool": table.get("pool", "mean"), "limit_train": table.get("limit_train"),
                    "limit_test": table.get("limit_test"), "batch_size": table.get("batch_size", 64)}
        deps = [train.key, test.key]
        n_train = min(x for x in (train.cost, table.get("limit_train")) if x) if train.cost else None
        n_test = min(x for x in (test.cost, table.get("limit_test")) if x) if test.cost else None
        cost = n_train + n_test if n_train and n_test else None
    elif kind == "manipulation":
        protocol, demo_cells, cost = manipulation_protocol(graph, table, study_dir)
        deps = [c.key for c in demo_cells]
        unit = "rollouts"
    for subject in subjects:
        if kind == "kbar" and not subject.prototypes:
            continue  # K-bar counts active prototypes: only SlotMIM encoders have them
        img_size = _img_size(study, table, subject)
        full = {**protocol, "img_size": img_size}
        cell = Cell(
            key=f"eval/{kind}/{subject.name}", kind="eval",
            digest=digest_of({"kind": kind, "encoder": subject.identity, "protocol": full,
                              "labels": [subject.method, subject.pretrain_dataset, subject.seed]}),
            deps=[*subject.deps, *deps],
            out=f"results/{kind}/{safe(subject.name)}" + ("" if kind == "manipulation" else ".json"),
            cost=cost, cost_unit=unit,
            params={"eval": kind, "encoder": subject.spec, "encoder_name": subject.name, "method": subject.method,
                    "pretrain_dataset": subject.pretrain_dataset, "seed": subject.seed, **full})
        graph.add(cell)


def manipulation_protocol(graph: Graph, table: dict, study_dir: Path | None) -> tuple[dict, list[Cell], float]:
    study = graph.study
    try:
        config = load_manipulation_preset(table.get("preset", "paper"))
        for key in ("steps", "eval_every", "eval_episodes", "demos_per_task", "batch_size"):
            if key in table:
                setattr(config, key, table[key])
        if "seeds" in table:
            config.seeds = list(table["seeds"])
        suites = list(table.get("suites") or selected_suites(config.suite))
        for suite in suites:
            get_suite(suite)
        if table.get("tasks"):
            config.tasks = tasks_by_suite(list(table["tasks"]), suites)
        else:
            for suite in suites:
                if config.tasks_per_suite and not config.tasks.get(suite):
                    config.tasks[suite] = list(get_suite(suite).TASKS)[:config.tasks_per_suite]
                config.tasks.setdefault(suite, [])
        config.tasks = {s: list(config.tasks.get(s) or get_suite(s).TASKS) for s in suites}
        config.suite = suites[0] if len(suites) == 1 else "all"
        config.validate()
    except (UserError, ValueError) as exc:
        raise StudyError(f"study {study.path}: [eval.manipulation] {exc}") from None
    demo_seed = table.get("demo_seed", 0)
    cells = []
    for suite in suites:
        name = config.demos_catalogs[suite]
        recipe = config.demos_recipes[suite]
        tasks = config.tasks[suite]
        identity = {"kind": "demos", "recipe_text": _file_text(_recipe(recipe).path), "tasks": tasks,
                    "demos_per_task": config.demos_per_task, "seed": demo_seed, "builders": builders.__version__}
        cells.append(graph.add(Cell(
            key=f"build/{name}", kind="demos", digest=digest_of(identity), deps=[], out=f"catalogs/{name}",
            cost=len(tasks) * config.demos_per_task, cost_unit="demos",
            params={"name": name, "recipe": recipe, "tasks": tasks, "demos_per_task": config.demos_per_task,
                    "seed": demo_seed})))
    num_tasks = sum(len(t) for t in config.tasks.values())
    rollouts = num_tasks * len(config.seeds) * len(evaluation_points(config.steps, config.eval_every)) \
        * config.eval_episodes
    settings = asdict(config)
    settings.pop("description", None)
    protocol = {"config": settings, "suites": suites, "catalogs": [c.out for c in cells],
                "catalog_digests": [c.digest for c in cells], "rollout_workers": table.get("rollout_workers", 0)}
    return protocol, cells, rollouts


def gpu_hours(passes: float | None, images_per_s: float) -> float | None:
    return None if passes is None else passes / images_per_s / 3600.0


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
