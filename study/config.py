"""The study file: a strict TOML (like recipes and presets) that names the grid of a study.

    name = "tiny"
    description = "..."
    [run]                      executor, jobs, threads, device, images/s per GPU, SLURM resources, data root
    [[data]]                   name (the pre-training dataset label), recipe (name or .toml), size, seed
    [[method]]                 name (the method label), preset, set = ["section.key=value", ...], data = [...]
    [[encoder]]                name, spec (any `slotmim-eval` encoder spec), pretrain_dataset, method, seed
    [eval]                     seeds (pre-training seeds), img_size
    [eval.objectness]          voc_root, split, img_size, limit, maps
    [eval.kbar]                catalog ([[data]] name or recipe), where, limit, img_size
    [eval.knn]                 train, test (catalogs as for kbar), k, temperature, pool, img_size, limits
    [eval.manipulation]        preset, suites, tasks, seeds (policy seeds), steps, eval_every, eval_episodes, ...

An unknown key or a value of the wrong type is one line with a "did you mean" (slotmim_core.tomlcfg). Shipped
studies live in ``study/studies/*.toml`` and are named without the suffix; any other study is a ``.toml`` path.
Relative recipe and weight paths in a study file are read relative to that file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from slotmim_core.catalogs import check_name
from slotmim_core.errors import UserError
from slotmim_core.tomlcfg import check_table, load_toml, suggestion

STUDY_DIR = Path(__file__).parent / "studies"
RECIPE_DIR = Path(__file__).parent / "recipes"
EVAL_KINDS = ("objectness", "kbar", "knn", "manipulation")
# Stated assumption when no MFU figure is measured (README: bench_train_mfu.py has no GPU figures yet): ViT-B/16
# SlotMIM/iBOT steps at 224 px in bf16 on one A100/H100-class GPU, whole step (teacher + student + heads).
DEFAULT_IMAGES_PER_S_PER_GPU = 1000.0


class StudyError(UserError):
    """A study file or argument that cannot be used (one line, exit 2)."""


def _name(value: Any) -> str:
    try:
        return check_name(value, "name")
    except UserError as exc:  # tomlcfg's converter protocol: a ValueError, which it prefixes with the field
        raise ValueError(str(exc)) from None


_name.expected = "a safe name (lower-case letters, digits, '.', '_', '-')"  # type: ignore[attr-defined]


def _positive_int(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"expected a positive integer, got {value!r}")
    return value


_positive_int.expected = "a positive integer"  # type: ignore[attr-defined]


def _positive_float(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"expected a positive number, got {value!r}")
    return float(value)


_positive_float.expected = "a positive number"  # type: ignore[attr-defined]


def _one_of(*choices: str):
    def check(value: Any) -> str:
        if value not in choices:
            raise ValueError(f"expected one of {', '.join(map(repr, choices))}, got {value!r}"
                             f"{suggestion(str(value), choices)}")
        return value

    check.expected = " or ".join(map(repr, choices))  # type: ignore[attr-defined]
    return check


def _override(value: Any) -> str:
    if not isinstance(value, str) or "=" not in value or "." not in value.split("=", 1)[0]:
        raise ValueError(f"expected 'section.key=value' (as slotmim-train --set), got {value!r}")
    return value


_override.expected = "'section.key=value'"  # type: ignore[attr-defined]

RUN_SPEC = {
    "executor": _one_of("local", "slurm"), "jobs": _positive_int, "threads": int, "device": str,
    "data_root": str, "build_workers": _positive_int, "images_per_s_per_gpu": _positive_float,
    "images_per_s_source": str, "batch_per_gpu": _positive_int, "gpus_per_node": _positive_int,
    "cpus_per_task": _positive_int, "partition": str, "timeout_min": _positive_int, "slurm_parameters": dict,
}
DATA_SPEC = {"name": _name, "recipe": str, "size": _positive_int, "seed": int, "max_side": int,
             "expected_images": _positive_int}
METHOD_SPEC = {"name": _name, "preset": str, "set": [_override], "data": [str], "presets": dict}
ENCODER_SPEC = {"name": _name, "spec": str, "pretrain_dataset": str, "method": str, "seed": int}
OBJECTNESS_SPEC = {"voc_root": str, "split": str, "img_size": _positive_int, "limit": _positive_int,
                   "maps": _one_of("auto", "attention", "prototypes"), "batch_size": _positive_int}
KBAR_SPEC = {"catalog": str, "where": str, "limit": _positive_int, "img_size": _positive_int,
             "batch_size": _positive_int}
KNN_SPEC = {"train": str, "test": str, "k": _positive_int, "temperature": _positive_float,
            "pool": _one_of("mean", "cls"), "img_size": _positive_int, "limit_train": _positive_int,
            "limit_test": _positive_int, "batch_size": _positive_int}
MANIPULATION_SPEC = {"preset": str, "suites": [str], "tasks": [str], "seeds": [int], "steps": _positive_int,
                     "eval_every": _positive_int, "eval_episodes": _positive_int, "demos_per_task": _positive_int,
                     "batch_size": _positive_int, "img_size": _positive_int, "demo_seed": int,
                     "rollout_workers": int}
EVAL_SPEC = {"seeds": [int], "img_size": _positive_int, "objectness": OBJECTNESS_SPEC, "kbar": KBAR_SPEC,
             "knn": KNN_SPEC, "manipulation": MANIPULATION_SPEC}
STUDY_SPEC = {"name": _name, "description": str, "run": RUN_SPEC, "data": [dict], "method": [dict],
              "encoder": [dict], "eval": EVAL_SPEC}


@dataclass(frozen=True)
class DataEntry:
    name: str
    recipe: str  # a recipe name or an absolute .toml path
    size: int | None = None
    seed: int = 0
    max_side: int = 512
    expected_images: int | None = None  # for the plan's cost, when the recipe counts "all" of a source


@dataclass(frozen=True)
class MethodEntry:
    name: str
    preset: str
    overrides: tuple[str, ...] = ()
    data: tuple[str, ...] = ()  # the [[data]] names it trains on (empty: every one)
    presets: dict[str, str] = field(default_factory=dict)  # data name -> preset (the paper's per-scale presets)

    def preset_for(self, data_name: str) -> str:
        return self.presets.get(data_name, self.preset)


@dataclass(frozen=True)
class EncoderEntry:
    name: str
    spec: str
    pretrain_dataset: str
    method: str
    seed: int | None = None


@dataclass
class RunSettings:
    executor: str = "local"
    jobs: int = 1
    threads: int = 0  # torch threads per cell; 0: the cores divided by --jobs
    device: str = "cpu"
    data_root: str = ""  # default $SLOTMIM_DATA or ./datasets
    build_workers: int = 1
    images_per_s_per_gpu: float = DEFAULT_IMAGES_PER_S_PER_GPU
    images_per_s_source: str = ""
    batch_per_gpu: int = 128  # a training cell asks SLURM for ceil(batch / batch_per_gpu) GPUs
    gpus_per_node: int = 8
    cpus_per_task: int = 1
    partition: str = ""
    timeout_min: int = 60 * 24 * 3
    slurm_parameters: dict[str, Any] = field(default_factory=dict)


@dataclass
class Study:
    name: str
    description: str
    path: Path
    run: RunSettings
    data: list[DataEntry]
    methods: list[MethodEntry]
    encoders: list[EncoderEntry]
    seeds: list[int]
    img_size: int | None
    evals: dict[str, dict[str, Any]]  # kind -> its checked table (only the kinds the study names)

    def data_named(self, name: str) -> DataEntry | None:
        return next((d for d in self.data if d.name == name), None)


def shipped_studies() -> dict[str, Path]:
    return {p.stem: p for p in sorted(STUDY_DIR.glob("*.toml"))}


def study_path(arg: str) -> Path:
    """A shipped study's name or a path to a .toml."""
    shipped = shipped_studies()
    if arg in shipped:
        return shipped[arg]
    path = Path(arg)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise StudyError(f"study file {path} does not exist; pass a shipped study "
                             f"({', '.join(shipped)}) or a .toml path")
        return path
    raise StudyError(f"unknown study {arg!r}{suggestion(arg, shipped)}; shipped studies: {', '.join(shipped)}, "
                     "or pass a path to a .toml")


def resolve_recipe(text: str, base: Path) -> str:
    """A recipe argument for ``builders.build``: the study package's own recipes by name, a ``.toml`` path
    relative to the study file, or a recipe name left to the builder's registry."""
    if text.endswith(".toml"):
        path = Path(text) if Path(text).is_absolute() else base / text
        if not path.is_file():
            raise StudyError(f"recipe file {path} does not exist (named in the study {base})")
        return str(path.resolve())
    own = RECIPE_DIR / f"{text}.toml"
    if own.is_file():
        return str(own)
    return text


def _where(path: Path, table: str, i: int | None = None) -> str:
    return f"study {path}: [[{table}]] #{i}" if i is not None else f"study {path}: [{table}]"


def load_study(arg: str) -> Study:
    return _load(study_path(arg))  # ConfigError (a UserError) passes through: one line, exit 2


def _load(path: Path) -> Study:
    raw = check_table(load_toml(path), STUDY_SPEC, f"study {path}:", required=("name",))
    base = path.resolve().parent
    run = RunSettings(**check_table(raw.get("run", {}), RUN_SPEC, _where(path, "run")))
    data = []
    for i, table in enumerate(raw.get("data", []), 1):
        t = check_table(table, DATA_SPEC, _where(path, "data", i), required=("name", "recipe"))
        data.append(DataEntry(name=t["name"], recipe=resolve_recipe(t["recipe"], base), size=t.get("size"),
                              seed=t.get("seed", 0), max_side=t.get("max_side", 512),
                              expected_images=t.get("expected_images")))
    methods = []
    for i, table in enumerate(raw.get("method", []), 1):
        t = check_table(table, METHOD_SPEC, _where(path, "method", i), required=("name", "preset"))
        presets = t.get("presets", {})
        for key, value in presets.items():
            if not isinstance(value, str):
                raise StudyError(f"{_where(path, 'method', i)} presets.{key} must be a preset name, got {value!r}")
        methods.append(MethodEntry(name=t["name"], preset=t["preset"], overrides=tuple(t.get("set", [])),
                                   data=tuple(t.get("data", [])), presets=dict(presets)))
    encoders = []
    for i, table in enumerate(raw.get("encoder", []), 1):
        t = check_table(table, ENCODER_SPEC, _where(path, "encoder", i),
                        required=("name", "spec", "pretrain_dataset", "method"))
        spec = t["spec"]
        kind, _, rest = spec.partition(":")
        if "@" in rest:  # timm:<arch>@<weights>: weights relative to the study file
            arch, _, weights = rest.partition("@")
            spec = f"{kind}:{arch}@{weights if Path(weights).is_absolute() else (base / weights).resolve()}"
        elif kind == "slotmim" and rest and not Path(rest).is_absolute():
            spec = f"slotmim:{(base / rest).resolve()}"
        encoders.append(EncoderEntry(name=t["name"], spec=spec, pretrain_dataset=t["pretrain_dataset"],
                                     method=t["method"], seed=t.get("seed")))
    eval_table = raw.get("eval", {})
    evals = {k: eval_table[k] for k in EVAL_KINDS if k in eval_table}
    study = Study(name=raw["name"], description=raw.get("description", ""), path=path.resolve(), run=run, data=data,
                  methods=methods, encoders=encoders, seeds=list(eval_table.get("seeds", [0])) or [0],
                  img_size=eval_table.get("img_size"), evals=evals)
    _check_references(study)
    return study


def _check_references(study: Study) -> None:
    where = f"study {study.path}:"
    names = [d.name for d in study.data]
    for kind, entries in (("data", names), ("method", [m.name for m in study.methods]),
                          ("encoder", [e.name for e in study.encoders])):
        dupes = sorted({n for n in entries if entries.count(n) > 1})
        if dupes:
            raise StudyError(f"{where} two [[{kind}]] entries are named {dupes[0]!r}; names must be unique")
    for i, method in enumerate(study.methods, 1):
        for name in (*method.data, *method.presets):
            if name not in names:
                raise StudyError(f"{where} [[method]] #{i} ({method.name}) names data {name!r}, which is no [[data]] "
                                 f"entry{suggestion(name, names)}; entries: {', '.join(names) or 'none'}")
    for seed in study.seeds:
        if not 0 <= seed < 2**31:
            raise StudyError(f"{where} [eval] seeds: {seed} is not a training seed (0 .. 2^31-1)")
    if not study.data and not study.encoders:
        raise StudyError(f"{where} no [[data]] and no [[encoder]] entries: nothing to study")
    if study.data and not study.methods:
        raise StudyError(f"{where} [[data]] entries but no [[method]]: name at least one training preset")
