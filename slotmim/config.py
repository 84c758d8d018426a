"""Training configuration: typed sections filled from a preset TOML, then from CLI overrides.

Every field defaults to what the reference scripts (CVMI-Lab/SlotMIM, the code that trained the
published models) ran; where the paper's text says otherwise the comment gives the paper's value,
and the `-papertext` preset collects those. The presets in `slotmim/presets/` restate the values per
setting with the source of each. Unknown keys are errors, so a typo in a preset or in `--set` cannot
be silently ignored.

The sections every method shares are defined here (model, loss, mask, views, optim, train); each method's own
section(s) and settings check are declared with the method, in `slotmim.method_config` (torch-free, one module
per method), and `Config` holds whatever is registered there: this module keeps no table of methods.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from slotmim.errors import SlotMIMError

# the methods' config side: every method's section(s) and checks, registered when this package loads
from slotmim.method_config import (
    ABOVE_0,
    AT_LEAST_0,
    AT_LEAST_1,
    DIM,
    HEAD_LAYERS,
    LAYERS,
    METHOD_CHECKS,
    METHOD_SECTIONS,
    SCALE,
    UNIT,
    UNIT_OPEN_TOP,
)
from slotmim_core import tomlcfg
from slotmim_core.tomlcfg import ConfigError, Range, load_chain, load_toml, ranged, suggestion, unknown_key

PRESET_DIR = Path(__file__).parent / "presets"


@dataclass(slots=True)
class ModelConfig:
    arch: str = "vit_base_patch16_224"  # any timm VisionTransformer name
    img_size: int = ranged(224, Range(1, 4096))
    patch_size: int | None = ranged(None, Range(1, 512))  # None: the arch's own patch size
    depth: int | None = ranged(None, LAYERS)  # None: the arch's own depth (override only for tiny test models)
    drop_path_rate: float = ranged(0.1, UNIT_OPEN_TOP)  # student only; the teacher has none
    projector_hidden_dim: int = ranged(2048, DIM)  # appendix A.1: 3-layer MLP, hidden 2048, out 256
    projector_layers: int = ranged(3, HEAD_LAYERS)
    out_dim: int = ranged(256, DIM)
    predictor_hidden_dim: int = ranged(2048, DIM)  # reference code (its --dim-hidden); appendix A.1 says 4096
    num_prototypes: int = ranged(1024, DIM)  # appendix A.1: 512 for COCO+, 1024 otherwise


@dataclass(slots=True)
class LossConfig:
    """The settings every self-distillation method shares (SlotMIM, DINO, iBOT); SlotMIM's own loss settings
    are its `[slotmim]` section (`slotmim.method_config.slotmim.SlotMIMConfig`)."""

    student_temp: float = ranged(0.1, ABOVE_0)
    teacher_temp: float = ranged(0.07, ABOVE_0)
    warmup_teacher_temp: float = ranged(0.04, ABOVE_0)
    warmup_teacher_temp_epochs: int = 50  # reference scripts (30 for 4M); paper text: 30. Stepped per epoch
    center_momentum: float = ranged(0.9, UNIT)


@dataclass(slots=True)
class MaskConfig:
    enabled: bool = True
    ratio_min: float = 0.1  # appendix A.1: r ~ U(0.3 - 0.2, 0.3 + 0.2)
    ratio_max: float = 0.5
    min_patches: int = ranged(16, AT_LEAST_1)  # BEiT/iBOT blockwise masking, min block size
    aspect_min: float = ranged(0.3, SCALE)  # aspect log-uniform in (0.3, 1/0.3)


@dataclass(slots=True)
class ViewConfig:
    crop_scale: tuple[float, float] = ranged((0.08, 1.0), SCALE, pair=True)
    crop_ratio: tuple[float, float] = ranged((3 / 4, 4 / 3), ABOVE_0, pair=True)
    min_overlap: float = ranged(0.01, UNIT_OPEN_TOP)  # second crop must share this fraction of the smaller crop's area
    flip_p: float = ranged(0.5, UNIT)
    jitter: tuple[float, float, float, float] = ranged((0.4, 0.4, 0.2, 0.1), AT_LEAST_0)
    jitter_p: float = ranged(0.8, UNIT)
    grayscale_p: float = ranged(0.2, UNIT)
    blur_p: tuple[float, float] = ranged((1.0, 0.1), UNIT)  # view 1, view 2
    solarize_p: tuple[float, float] = ranged((0.0, 0.2), UNIT)


@dataclass(slots=True)
class OptimConfig:
    base_lr: float = ranged(1.5e-4, ABOVE_0)  # lr = base_lr * batch_size / 256
    min_lr: float = ranged(2e-6, AT_LEAST_0)
    warmup_epochs: float = ranged(10.0, AT_LEAST_0)
    weight_decay: float = ranged(0.04, AT_LEAST_0)  # cosine from weight_decay to weight_decay_end
    weight_decay_end: float = ranged(0.4, AT_LEAST_0)
    betas: tuple[float, float] = ranged((0.9, 0.999), UNIT_OPEN_TOP)
    clip_grad: float = ranged(0.3, AT_LEAST_0)  # 0 disables
    clip_per_param: bool = True  # DINO/iBOT clip each parameter's gradient norm separately
    freeze_prototypes_epochs: float = ranged(3.0, AT_LEAST_0)
    teacher_momentum: float = ranged(0.996, UNIT)  # cosine to 1.0 per iteration


@dataclass(slots=True)
class TrainConfig:
    epochs: float = ranged(800.0, ABOVE_0)
    max_steps: int | None = ranged(None, AT_LEAST_1)  # when set, the run (and every schedule) spans this many steps
    batch_size: int = ranged(1024, Range(1, 2**20))  # global, over all ranks
    precision: str = "bf16"  # "bf16", "fp16" (with a grad scaler) or "fp32"; CPU runs fp32 unless autocast_cpu
    # CPU autocast in `precision` (and fp16's grad scaler): the GPU's op lists on CPU, for tests, benchmarks and
    # smoke runs of bf16/fp16 without a GPU (slow: CPU kernels in half precision are not faster)
    autocast_cpu: bool = False
    seed: int = ranged(0, Range(0, 2**31 - 1))
    num_workers: int = ranged(8, Range(0, 256))
    shuffle_buffer: int = ranged(1000, Range(1, 1_000_000))  # samples (raw JPEG bytes) per loader worker
    # Shards each loader worker reads at once, samples interleaved at random. 0 = auto: 16 for a catalog
    # whose shards hold runs of whole videos (Ego4D, build.json shard_layout "grouped"), else 1.
    open_shards: int = ranged(0, Range(0, 4096))
    checkpoint_every: int = ranged(1000, AT_LEAST_1)  # steps
    # steps: metrics come to the host (and the text log prints) every log_every steps
    log_every: int = ranged(20, AT_LEAST_1)
    compile: bool = False  # torch.compile the student's and the teacher's forward
    # Intra-op threads of each training process. 0 = auto: OMP_NUM_THREADS when set, else the process's
    # share of the cores (cores / local ranks) minus one per loader worker, at least 1 (no oversubscription).
    threads: int = ranged(0, Range(0, 4096))


# Keys that moved to another section, old "section.key" -> the section now holding it (the same name): SlotMIM's
# loss settings left the shared [loss] for [slotmim] (each method section says where its keys came from,
# `Section.moved_from`). Presets, `--set` and checkpoints' stored configs all go through `Config.update`, so
# the old spelling keeps loading everywhere; `to_dict` writes the new one.
MOVED_KEYS = {f"{section.moved_from}.{f.name}": name for name, section in METHOD_SECTIONS.items()
              if section.moved_from for f in dataclasses.fields(section.cls)}


def layout_before_moves(config: dict[str, Any]) -> dict[str, Any]:
    """A config dict (`Config.to_dict`) with the moved keys back where they were: what a run's digest
    (`slotmim.checkpoint.config_digest`) is taken of, so it does not depend on the layout a checkpoint holds."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in config.items()}
    for old, section in MOVED_KEYS.items():
        where, name = old.split(".")
        if isinstance(out.get(section), dict) and name in out[section] and isinstance(out.get(where), dict):
            out[where][name] = out[section].pop(name)
    for section in set(MOVED_KEYS.values()):
        if out.get(section) == {}:
            del out[section]
    return out


_NOT_SECTIONS = ("method", "preset", "description")  # Config's plain fields


def method_sections() -> dict[str, Any]:
    """A fresh instance of every method's registered section (`slotmim.method_config`), in registration order."""
    return {name: section.cls() for name, section in METHOD_SECTIONS.items()}


@dataclass(slots=True)
class Config:
    """The shared sections as fields; the methods' own ([slotmim], [multicrop], [head], [ibot], [mae], and any
    method registered later) in `sections`, read and set as attributes all the same (`cfg.mae.mask_ratio`)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    views: ViewConfig = field(default_factory=ViewConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    sections: dict[str, Any] = field(default_factory=method_sections)
    method: str = "slotmim"  # a name in the slotmim.methods registry: slotmim, mae, dino, ibot
    preset: str = ""
    description: str = ""

    def __getattr__(self, name: str) -> Any:  # only for names that are not fields: the method sections
        try:
            sections = object.__getattribute__(self, "sections")
        except AttributeError:  # not set yet (an object being unpickled or copied)
            raise AttributeError(name) from None
        if name in sections:
            return sections[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __setattr__(self, name: str, value: Any) -> None:
        try:
            object.__setattr__(self, name, value)
        except AttributeError:  # not a field (slots): a method section, replaced whole
            if name not in self.sections:
                raise
            self.sections[name] = value

    def section_items(self) -> list[tuple[str, Any]]:
        """(name, section object) of every section, shared then the methods', in the order `to_dict` writes."""
        items: list[tuple[str, Any]] = []
        for f in dataclasses.fields(self):
            if f.name == "sections":
                items.extend(self.sections.items())
            elif f.name not in _NOT_SECTIONS:
                items.append((f.name, getattr(self, f.name)))
        return items

    def to_dict(self) -> dict[str, Any]:
        """Every section as a plain dict, then method/preset/description: the layout every checkpoint stores."""
        out: dict[str, Any] = {name: dataclasses.asdict(section) for name, section in self.section_items()}
        out.update({name: getattr(self, name) for name in _NOT_SECTIONS})
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "config") -> "Config":
        cfg = cls()
        cfg.update(data, where)
        return cfg

    def update(self, data: dict[str, Any], where: str) -> None:
        tables = dict(self.section_items())
        for key, value in data.items():
            if key in _NOT_SECTIONS:
                setattr(self, key, str(value))
                continue
            if key == "base":
                continue
            if key not in tables:
                raise unknown_key(where, key, tables, kind="section")
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: [{key}] must be a table of settings, got {value!r}")
            moved = {old.split(".")[1]: tables[new] for old, new in MOVED_KEYS.items()  # now in another section
                     if old.split(".")[0] == key}
            tomlcfg.fill(tables[key], value, f"{where}: [{key}]", SlotMIMError, moved)
        self.validate(where)

    def validate(self, where: str) -> None:
        if self.loss.warmup_teacher_temp_epochs < 0:
            raise SlotMIMError(f"{where}: loss.warmup_teacher_temp_epochs must be >= 0")
        if self.train.precision not in ("bf16", "fp16", "fp32"):
            raise SlotMIMError(f"{where}: train.precision must be bf16, fp16 or fp32, got {self.train.precision!r}")
        if not 0 <= self.mask.ratio_min <= self.mask.ratio_max < 1:
            raise SlotMIMError(f"{where}: need 0 <= mask.ratio_min <= mask.ratio_max < 1")
        if self.train.batch_size < 1:
            raise SlotMIMError(f"{where}: train.batch_size must be positive, got {self.train.batch_size}")
        for name in self.sections:  # the methods' sections' own checks, on every config (whatever its method)
            check = METHOD_SECTIONS.get(name).check
            if check is not None:
                check(self, where)
        check_ranges(self, where)
        if self.method not in METHOD_CHECKS:
            raise SlotMIMError(f"{where}: unknown method {self.method!r}; expected one of "
                               f"{', '.join(sorted(METHOD_CHECKS.names()))}")
        METHOD_CHECKS.get(self.method)(self, where)


def check_ranges(cfg: Config, where: str) -> None:
    """Every numeric field inside the range declared next to it (`ranged`), every (min, max) pair ordered
    (`ranged(..., pair=True)`), the model buildable."""
    sections = cfg.section_items()
    for name, section in sections:
        tomlcfg.check_ranges(section, where, f"{name}.", error=SlotMIMError)
    for name, section in sections:
        tomlcfg.check_pairs(section, where, f"{name}.", error=SlotMIMError)
    _check_arch(cfg.model, where)


def _check_arch(model: ModelConfig, where: str) -> None:
    import difflib
    import re

    import timm

    if not timm.is_model(model.arch):
        vits = timm.list_models("vit_*")
        close = difflib.get_close_matches(model.arch, vits, n=3)
        hint = f"did you mean {', '.join(close)}?" if close else "see timm.list_models('vit_*')"
        raise SlotMIMError(f"{where}: model.arch {model.arch!r} is not a timm architecture; {hint}")
    if model.patch_size is not None:
        patch = model.patch_size
    else:
        match = re.search(r"patch(\d+)", model.arch)
        if not match:
            raise SlotMIMError(f"{where}: cannot tell the patch size of model.arch {model.arch!r} "
                               "(a timm VisionTransformer name holds patchN); set model.patch_size")
        patch = int(match.group(1))
    if model.img_size % patch:
        raise SlotMIMError(f"{where}: model.img_size {model.img_size} is not a multiple of the patch size {patch}; "
                           f"use e.g. {max(patch, model.img_size // patch * patch)}")


# ---------------------------------------------------------------------------------------------
# Presets: a registry of TOML files; a preset may name a `base` preset whose values it overrides.


def list_presets() -> dict[str, str]:
    """Preset name -> one-line description."""
    return {path.stem: str(load_toml(path).get("description", "")) for path in sorted(PRESET_DIR.glob("*.toml"))}


def _preset_file(name: str) -> Path:
    """A preset's file: a name under slotmim/presets/, or a path to your own ``.toml`` (its ``base`` may name
    a shipped preset or another ``.toml`` path)."""
    if name.endswith(".toml"):
        path = Path(name).expanduser()
        if not path.is_file():
            raise ConfigError(f"preset file {path} does not exist; pass a preset name (slotmim-train presets) "
                              "or the path of a .toml file")
        return path
    path = PRESET_DIR / f"{name}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in PRESET_DIR.glob("*.toml"))
        raise ConfigError(f"unknown preset {name!r}{suggestion(name, known)}; known presets: {', '.join(known)}")
    return path


def load_preset(name: str) -> Config:
    """A preset through its `base` chain (strict TOML: unknown keys and wrong types are one-line errors)."""
    cfg = Config()
    description = ""
    for path, data in load_chain(name, _preset_file):
        description = str(data.pop("description", description))
        cfg.update(data, f"preset {path.stem} ({path})")
    cfg.preset = Path(name).stem if name.endswith(".toml") else name
    cfg.description = description
    return cfg


def parse_override(text: str) -> dict[str, Any]:
    """`section.key=value` (value in TOML syntax, bare words read as strings) -> nested dict."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise SlotMIMError(f"--set {text!r}: expected SECTION.KEY=VALUE, e.g. --set model.img_size=96")
    dotted, raw = text.split("=", 1)
    section, key = dotted.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except RecursionError:
        raise SlotMIMError(f"--set {dotted.strip()}: the value is nested too deeply to be a setting") from None
    return {section: {key: value}}
