"""Checkpoints: atomic training checkpoints, exported teachers, and loading a teacher for evaluation.

API for evaluation code (stable):

    from slotmim.checkpoint import load_teacher
    teacher = load_teacher(path, map_location="cpu")   # a training checkpoint (.pt) or an exported
                                                        # backbone (.safetensors + its .heads.safetensors)
    teacher.backbone            # timm VisionTransformer; backbone.forward_features(x) -> [B, 1+N, E]
                                # normed tokens incl. CLS
    teacher.projector           # patch tokens [.., E] -> [.., 256]
    teacher.prototypes          # [C, 256] tensor, L2-normalised
    teacher.patch_size, teacher.embed_dim, teacher.num_prototypes
    teacher.prototype_scores(images)  # [B, C, H/ps, W/ps] cosine scores (before any temperature)

Images are float tensors normalised with the ImageNet mean/std (`slotmim.model.IMAGENET_MEAN/STD`).
The returned module is in eval mode with requires_grad off.

Export (`slotmim-train export CKPT OUT`) writes two safetensors files:

- OUT: the teacher backbone's state dict with timm's own key names, loadable with
  `timm.create_model(meta["timm_model"], pretrained=False, num_classes=0, **json.loads(meta["timm_kwargs"]))`
  then `load_state_dict(strict=True)`. Metadata: format, timm_model, timm_kwargs (JSON, at least
  img_size), img_size, patch_size, embed_dim, num_prototypes, step, preset, heads_file, pair.
  `create_timm_backbone(OUT)` does exactly this.
- OUT with `.safetensors` -> `.heads.safetensors`: `projector.*` and `prototype_layer.weight`
  (raw, un-normalised), with the full training config as JSON metadata and the same `pair` id: the two
  files are written to temporaries and renamed heads first, and a backbone and heads whose ids differ
  (an export interrupted between the renames, or one file replaced alone) are refused. Every tensor must be
  floating-point and finite.

Training checkpoints (`<out>/checkpoints/last.pt`, written via a temporary file and an atomic
rename) hold the model (student, teacher, center), optimizer, grad scaler, step, RNG states, the
loader's stream position and meters, so that `--resume` continues exactly.

Checkpoints are data, never code: everything in them is a tensor, a plain container, a number or a
string (the config as a dict, RNG states as tensors), so they load with `torch.load(weights_only=True)`,
and that is the only way this project loads a `.pt` file (`load_weights_only`). A file that needs full
unpickling (an arbitrary Python object, or a crafted payload) is refused with one line naming the
objects it asks for: unpickling them could run any code.
"""

from __future__ import annotations

import json
import pickle
import random
import re
import secrets
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import timm
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from slotmim.config import Config
from slotmim.errors import SlotMIMError
from slotmim.methods import build_method, check_fits
from slotmim.model import SlotMIMTeacher, build_teacher, timm_kwargs
from slotmim_data.atomic import atomic_path, write_error
from slotmim_data.atomic import sweep_stale_temps as sweep_temps
from slotmim_data.errors import path_kind, require_file

CHECKPOINT_FORMAT = "slotmim-train-checkpoint"
CHECKPOINT_VERSION = 2  # 2: RNG states as tensors (1: as lists; both load with weights_only=True)
EXPORT_FORMAT = "slotmim-teacher-backbone"
# what read_checkpoint needs, and the type each entry must have
_REQUIRED = {"config": dict, "model": dict, "step": int}
_RESUME_REQUIRED = {"optimizer": dict, "scaler": dict, "ranks": list, "skipped_steps": int, "corrupt_total": int,
                    "kbar": dict, "world_size": int, "num_workers": int}


class UnsafePickleError(SlotMIMError):
    """A .pt file that only full unpickling (which can run arbitrary code) would load."""


def load_weights_only(path: str | Path, map_location: str | torch.device = "cpu", what: str = "checkpoint",
                      allowed_globals: tuple = ()) -> Any:
    """`torch.load(path, weights_only=True)`; a file that needs more is refused with one line, never unpickled.

    `allowed_globals` are classes that are safe to rebuild from data (e.g. argparse.Namespace for the
    `args` entry of DINO/iBOT/MAE checkpoints): torch's restricted unpickler then accepts them too.
    """
    path = Path(path)
    try:
        with warnings.catch_warnings():  # e.g. "pickle protocol 4" notes: the error below says what matters
            warnings.simplefilter("ignore")
            with torch.serialization.safe_globals(list(allowed_globals)):
                return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only" not in str(exc).lower():
            raise SlotMIMError(f"{what} {path} could not be read ({_first_line(exc)}); "
                               "is it a file torch.save wrote?") from None
        wanted = _unsafe_globals(path, exc)
        if not wanted:  # no foreign objects: a damaged file or not a pickle at all
            raise SlotMIMError(f"{what} {path} could not be read (not a weights-only torch file: "
                               f"{_weights_only_reason(exc)}); is it a file torch.save wrote?") from None
        raise UnsafePickleError(
            f"{what} {path} refused: it pickles Python objects ({wanted}) that only full unpickling loads, and "
            "unpickling can run arbitrary code; re-save its tensors as a plain state dict or .safetensors "
            "in a trusted environment (docs/evals.md, 'Files that need full pickle')") from None
    except Exception as exc:  # a truncated or foreign file
        raise SlotMIMError(f"{what} {path} could not be read ({type(exc).__name__}: {_first_line(exc)}); "
                           "is it a file torch.save wrote?") from None


def _first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


def _weights_only_reason(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    detail = [line for line in lines if "error" in line.lower() or "unsupported" in line.lower()]
    return (detail or lines or [type(exc).__name__])[-1][:200]


def _unsafe_globals(path: Path, exc: BaseException) -> str:
    """The globals a refused file asks for that the weights-only unpickler does not allow, read without
    executing anything (torch's scanner for zip checkpoints, pickletools for bare/legacy pickles)."""
    names: list[str] = []
    try:
        if zipfile.is_zipfile(path):
            names = list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
        else:
            names = _bare_pickle_globals(path)
    except Exception:  # the error message still names the first one
        names = []
    if not names:
        names = re.findall(r"GLOBAL ([\w.]+)", str(exc))
    if not names:
        return ""
    return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")


def _bare_pickle_globals(path: Path, limit: int = 64) -> list[str]:
    """GLOBAL / STACK_GLOBAL targets of the pickle stream(s) in `path` that torch does not allow by default."""
    import pickletools

    from torch._weights_only_unpickler import _get_allowed_globals

    allowed = set(_get_allowed_globals()) | {f"{g.__module__}.{g.__qualname__}" for g in
                                             torch.serialization.get_safe_globals() if hasattr(g, "__qualname__")}
    found: list[str] = []
    with open(path, "rb") as f:
        for _ in range(8):  # torch's legacy format is a few pickles back to back
            strings: list[str] = []  # string pushes, for STACK_GLOBAL's module and name
            memo: dict[int, str] = {}
            memo_count, top_is_string = 0, False
            try:
                for op, arg, _pos in pickletools.genops(f):
                    name, string_push = op.name, False
                    if name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "BINUNICODE8"):
                        strings.append(arg)
                        string_push = True
                    elif name in ("BINPUT", "LONG_BINPUT", "PUT", "MEMOIZE"):
                        index = memo_count if name == "MEMOIZE" else int(arg)
                        memo_count += name == "MEMOIZE"
                        if top_is_string:
                            memo[index] = strings[-1]
                        string_push = top_is_string  # the pushed string is still on top
                    elif name in ("BINGET", "LONG_BINGET", "GET") and int(arg) in memo:
                        strings.append(memo[int(arg)])
                        string_push = True
                    elif name == "GLOBAL":
                        found.append(str(arg).replace(" ", "."))
                    elif name == "STACK_GLOBAL" and len(strings) >= 2:
                        found.append(f"{strings[-2]}.{strings[-1]}")
                    top_is_string = string_push
            except Exception:  # end of file or not a pickle
                break
    unsafe = [name for name in dict.fromkeys(found) if name not in allowed]
    return unsafe[:limit]


def save_atomic(obj: dict[str, Any], path: Path) -> None:
    """torch.save to a temporary name in the same folder, fsync, then rename over `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def sweep_stale_temps(folder: Path) -> list[Path]:
    """Remove checkpoint temp files (`.last.pt.tmp-PID`) left by processes that no longer run."""
    return sweep_temps(folder, ".*.tmp-*")


def rng_state() -> dict[str, Any]:
    """This process's Python, NumPy and torch RNG states as tensors and plain numbers (weights-only loadable)."""
    version, internal, gauss_next = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": {"version": int(version), "state": torch.tensor(internal, dtype=torch.int64),
                   "gauss_next": gauss_next},
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what rng_state() saved (also the version-1 layout: the same states as nested lists)."""
    py, npy = state["python"], state["numpy"]
    if isinstance(py, dict):
        random.setstate((py["version"], tuple(int(x) for x in py["state"].tolist()), py["gauss_next"]))
    else:
        random.setstate(_as_tuple(py))
    if isinstance(npy, dict):
        np.random.set_state((npy["kind"], npy["keys"].numpy().astype(np.uint32), npy["pos"], npy["has_gauss"],
                             npy["cached_gaussian"]))
    else:
        kind, keys, pos, has_gauss, cached = npy
        np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


def _as_tuple(x: Any) -> Any:
    return tuple(_as_tuple(i) for i in x) if isinstance(x, (list, tuple)) else x


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    for_resume: bool = False) -> dict[str, Any]:
    """A slotmim-train checkpoint, loaded weights-only and checked for the entries its users read."""
    path = Path(path)
    require_file(path, "checkpoint", "pass a file written by slotmim-train (e.g. OUT/checkpoints/last.pt)",
                 SlotMIMError)
    ckpt = load_weights_only(path, map_location, "checkpoint")
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise SlotMIMError(f"{path} is not a slotmim-train checkpoint (no format={CHECKPOINT_FORMAT!r} entry)")
    required = {**_REQUIRED, **(_RESUME_REQUIRED if for_resume else {})}
    for key, kind in required.items():
        if not isinstance(ckpt.get(key), kind) or isinstance(ckpt.get(key), bool):
            found = "missing" if key not in ckpt else f"a {type(ckpt[key]).__name__}"
            raise SlotMIMError(f"checkpoint {path} is incomplete: its {key!r} entry is {found}, expected a "
                               f"{kind.__name__}; pass a checkpoint written by slotmim-train")
    if ckpt["step"] < 0:
        raise SlotMIMError(f"checkpoint {path} is damaged: its step is {ckpt['step']}, expected 0 or more; "
                           "pass a checkpoint written by slotmim-train")
    return ckpt


class NoPrototypesError(SlotMIMError):
    """A checkpoint of a method without SlotMIM's projector and prototypes (MAE, DINO, iBOT)."""


def _teacher_from_checkpoint(ckpt: dict[str, Any], where: str = "checkpoint") -> SlotMIMTeacher:
    cfg = Config.from_dict(ckpt["config"], f"{where} config")
    if cfg.method != "slotmim":
        raise NoPrototypesError(f"{where} was trained with {cfg.method}, which has no SlotMIM prototypes; "
                                "load its backbone with slotmim.checkpoint.load_backbone or `slotmim-train export` it")
    check_fits(cfg, f"{where} config", 0.5)  # the teacher: about half of student + teacher
    teacher = build_teacher(cfg)
    prefix = "teacher."
    state = {k[len(prefix):]: v for k, v in ckpt["model"].items() if k.startswith(prefix)}
    try:
        teacher.load_state_dict(state)
    except RuntimeError as exc:
        raise SlotMIMError(f"{where}: its teacher weights do not fit its own config ({_first_line(exc)}); "
                           "the file is damaged or was edited") from None
    return teacher


def heads_path(backbone_path: str | Path) -> Path:
    path = Path(backbone_path)
    stem = path.name[: -len(".safetensors")] if path.name.endswith(".safetensors") else path.name
    return path.with_name(stem + ".heads.safetensors")


def _safetensors_metadata(path: Path, what: str) -> dict[str, str]:
    try:
        with safe_open(str(path), framework="pt") as f:
            return f.metadata() or {}
    except Exception as exc:  # not a safetensors file, a truncated header, ...
        raise SlotMIMError(f"{what} {path} is not a readable safetensors file ({_first_line(exc)}); "
                           "write it again with `slotmim-train export CKPT OUT`") from None


def _safetensors_tensors(path: Path, what: str, device: str) -> dict[str, torch.Tensor]:
    """The tensors of an export file, each floating-point and finite: load_state_dict would silently cast int8
    weights, and NaN prototypes would make every assignment NaN."""
    try:
        tensors = load_file(str(path), device=device)
    except Exception as exc:  # the header parsed but the data is short or damaged
        raise SlotMIMError(f"{what} {path} is damaged ({_first_line(exc)}); "
                           "write it again with `slotmim-train export CKPT OUT`") from None
    for name, tensor in tensors.items():
        if not tensor.is_floating_point():
            raise SlotMIMError(f"{what} {path}: {name} is {tensor.dtype}, expected floating-point weights; the file "
                               "is damaged or was edited: write it again with `slotmim-train export`")
        if not bool(torch.isfinite(tensor).all()):
            raise SlotMIMError(f"{what} {path}: {name} holds NaN or infinite values; the file is damaged or was "
                               "edited: write it again with `slotmim-train export`")
    return tensors


def _load_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], path: Path) -> None:
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:
        raise SlotMIMError(f"{path} does not fit the architecture its metadata names ({_first_line(exc)}); "
                           "the file is damaged or was edited") from None


def create_timm_backbone(path: str | Path, map_location: str = "cpu") -> torch.nn.Module:
    """Rebuild an exported backbone with plain timm and load its weights (strict)."""
    path = Path(path)
    require_file(path, "exported backbone", "write it with `slotmim-train export CKPT OUT`", SlotMIMError)
    meta = _safetensors_metadata(path, "exported backbone")
    if meta.get("format") != EXPORT_FORMAT:
        raise SlotMIMError(f"{path} is not a slotmim export "
                           f"(metadata format={meta.get('format')!r}, expected {EXPORT_FORMAT!r})")
    try:
        kwargs = json.loads(meta["timm_kwargs"])
        model = timm.create_model(meta["timm_model"], pretrained=False, num_classes=0, **kwargs)
    except Exception as exc:  # missing/garbled metadata, an unknown architecture
        raise SlotMIMError(f"exported backbone {path}: its timm_model/timm_kwargs metadata does not build a model "
                           f"({type(exc).__name__}: {_first_line(exc)}); "
                           "write it again with `slotmim-train export`") from None
    _load_strict(model, _safetensors_tensors(path, "exported backbone", str(map_location)), path)
    return model.eval()


def load_teacher(path: str | Path, map_location: str | torch.device = "cpu") -> SlotMIMTeacher:
    """A SlotMIMTeacher (eval mode, no grad) from a training checkpoint or an exported backbone."""
    path = Path(path)
    if path.name.endswith(".safetensors"):
        sidecar = heads_path(path)
        if path_kind(sidecar) == "does not exist":
            raise SlotMIMError(f"{sidecar} is missing: load_teacher needs the heads file written next to "
                               f"{path.name} by `slotmim-train export`")
        require_file(sidecar, "heads file", "write it again with `slotmim-train export`", SlotMIMError)
        heads_meta = _safetensors_metadata(sidecar, "heads file")
        backbone_meta = _safetensors_metadata(path, "exported backbone")
        pairs = (heads_meta.get("pair"), backbone_meta.get("pair"))
        if any(pairs) and pairs[0] != pairs[1]:
            raise SlotMIMError(f"heads file {sidecar} does not belong to {path.name}: they come from different "
                               "exports (one was replaced alone, or an export was interrupted); write the pair again "
                               "with `slotmim-train export`")
        try:
            config = json.loads(heads_meta["config"])
        except (KeyError, ValueError) as exc:
            raise SlotMIMError(f"heads file {sidecar} has no readable 'config' metadata ({type(exc).__name__}); "
                               "write it again with `slotmim-train export`") from None
        if not isinstance(config, dict):
            raise SlotMIMError(f"heads file {sidecar}: its 'config' metadata is not a table; "
                               "write it again with `slotmim-train export`")
        cfg = Config.from_dict(config, f"{sidecar} config")
        pretrain_dataset = backbone_meta.get("pretrain_dataset") or None
        check_fits(cfg, f"{sidecar} config", 0.5)  # the teacher: about half of student + teacher
        teacher = build_teacher(cfg)
        _load_strict(teacher.backbone, _safetensors_tensors(path, "exported backbone", str(map_location)), path)
        heads = _safetensors_tensors(sidecar, "heads file", str(map_location))
        if "prototype_layer.weight" not in heads:
            raise SlotMIMError(f"heads file {sidecar} lacks prototype_layer.weight; "
                               "write it again with `slotmim-train export`")
        projector = {k[len("projector."):]: v for k, v in heads.items() if k.startswith("projector.")}
        _load_strict(teacher.projector, projector, sidecar)
        if heads["prototype_layer.weight"].shape != teacher.prototype_layer.weight.shape:
            raise SlotMIMError(f"heads file {sidecar}: prototype_layer.weight has shape "
                               f"{tuple(heads['prototype_layer.weight'].shape)}, its config wants "
                               f"{tuple(teacher.prototype_layer.weight.shape)}; the file is damaged or was edited")
        teacher.prototype_layer.weight.data.copy_(heads["prototype_layer.weight"])
    else:
        ckpt = read_checkpoint(path, map_location)
        pretrain_dataset = ckpt.get("pretrain_dataset")
        teacher = _teacher_from_checkpoint(ckpt, f"checkpoint {path}")
    teacher.pretrain_dataset = pretrain_dataset  # recipe of the training catalog (None for old files)
    teacher.requires_grad_(False)
    return teacher.eval().to(map_location)


def method_from_checkpoint(ckpt: dict[str, Any], where: str = "checkpoint"):
    """(config, the trained method module in eval mode) of a training checkpoint, for any method."""
    cfg = Config.from_dict(ckpt["config"], f"{where} config")
    method = build_method(cfg, f"{where} config")
    try:
        method.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise SlotMIMError(f"{where}: its weights do not fit its own {cfg.method} config ({_first_line(exc)}); "
                           "the file is damaged or was edited") from None
    method.requires_grad_(False)
    return cfg, method.eval()


def load_backbone(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict[str, Any]]:
    """The evaluated backbone (timm ViT, eval mode, no grad) of a training checkpoint of any method, and
    {"method", "pretrain_dataset", "step"}."""
    ckpt = read_checkpoint(path, "cpu")
    cfg, method = method_from_checkpoint(ckpt, f"checkpoint {path}")
    info = {"method": cfg.method, "pretrain_dataset": ckpt.get("pretrain_dataset"), "step": ckpt["step"]}
    return method.export_backbone().eval().to(map_location), info


def export_teacher(checkpoint: str | Path, out: str | Path) -> tuple[Path, Path | None]:
    """Write the evaluated backbone (the EMA teacher's; MAE's encoder) with timm's key names, and, for
    SlotMIM, its projector and prototypes beside it. Returns (backbone file, heads file or None)."""
    out = Path(out)
    if not out.name.endswith(".safetensors"):
        raise SlotMIMError(f"export target {out} must end in .safetensors")
    ckpt = read_checkpoint(checkpoint)
    cfg, method = method_from_checkpoint(ckpt, f"checkpoint {checkpoint}")
    backbone = method.export_backbone()
    heads = method.export_heads()
    out.parent.mkdir(parents=True, exist_ok=True)
    sidecar = heads_path(out)
    meta = {
        "format": EXPORT_FORMAT,
        "method": cfg.method,
        "timm_model": cfg.model.arch,
        "timm_kwargs": json.dumps(timm_kwargs(cfg.model)),
        "img_size": str(cfg.model.img_size),
        "patch_size": str(int(backbone.patch_embed.patch_size[0])),
        "embed_dim": str(int(backbone.embed_dim)),
        "step": str(ckpt["step"]),
        "pretrain_dataset": str(ckpt.get("pretrain_dataset") or ""),
        "preset": cfg.preset,
        "heads_file": sidecar.name if heads is not None else "",
    }
    if heads is not None:
        meta["num_prototypes"] = str(int(heads["prototype_layer.weight"].shape[0]))
    # The two files are one export: both carry the same pair id, and a loader refuses a backbone and heads of
    # different exports. Both are written to temporaries first; then the heads file is renamed, then the
    # backbone: a crash between the two renames leaves a pair that does not match (refused), never a mixed one.
    pair = secrets.token_hex(8)
    meta["pair"] = pair
    backbone_state = {k: v.contiguous() for k, v in backbone.state_dict().items()}
    try:
        with atomic_path(out) as tmp_backbone:
            save_file(backbone_state, str(tmp_backbone), metadata=meta)
            if heads is not None:
                with atomic_path(sidecar) as tmp_heads:
                    save_file({k: v.contiguous() for k, v in heads.items()}, str(tmp_heads),
                              metadata={"format": "slotmim-teacher-heads", "config": json.dumps(cfg.to_dict()),
                                        "pair": pair})
    except (OSError, SafetensorError) as exc:
        why = (write_error(exc, out) if isinstance(exc, OSError) else None) or _first_line(exc)
        raise SlotMIMError(f"export to {out} failed ({why}); the previous export, if any, is kept as it was: "
                           "free space (or raise the limit) and rerun") from None
    if heads is None:
        sidecar.unlink(missing_ok=True)  # a stale heads file would be read as this export's (and is refused)
        return out, None
    return out, sidecar
