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

Images are float tensors normalised with the ImageNet mean/std (`slotmim.layers.IMAGENET_MEAN/STD`).
The returned module is in eval mode with requires_grad off.

Export (`slotmim-train export CKPT OUT`, `write_export`): OUT a folder name gives a timm model folder,
OUT/config.json (architecture, model_args, pretrained_cfg: `timm.create_model("local-dir:OUT", pretrained=True)`
loads it as it is) + OUT/model.safetensors + OUT/model.heads.safetensors (SlotMIM), staged and swapped in whole.
OUT ending in .safetensors gives the older pair of two safetensors files:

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

Readers honour only the timm kwargs an export writes (EXPORT_KWARGS). `load_teacher` also reads the CVMI-Lab
SlotMIM reference's ckpt_epoch_*.pth (its EMA teacher encoder_k, projector_k and grouping_k prototypes).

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

import argparse
import hashlib
import json
import math
import os
import pathlib
import pickle
import random
import re
import secrets
import shutil
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import timm
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from slotmim.config import Config, layout_before_moves
from slotmim.errors import SlotMIMError
from slotmim.layers import IMAGENET_MEAN, IMAGENET_STD, mlp, timm_kwargs
from slotmim.methods import build_method, check_fits
from slotmim.methods.slotmim import Prototypes, SlotMIMTeacher, build_teacher
from slotmim_data.atomic import atomic_path, fsync_dir, write_error
from slotmim_data.atomic import sweep_stale_temps as sweep_temps
from slotmim_data.errors import path_kind, require_file

CHECKPOINT_FORMAT = "slotmim-train-checkpoint"
CHECKPOINT_VERSION = 2  # 2: RNG states as tensors (1: as lists; both load with weights_only=True)
EXPORT_FORMAT = "slotmim-teacher-backbone"
# what read_checkpoint needs, and the type each entry must have
_REQUIRED = {"config": dict, "model": dict, "step": int}
_RESUME_REQUIRED = {"optimizer": dict, "scaler": dict, "ranks": list, "skipped_steps": int, "corrupt_total": int,
                    "kbar": dict, "world_size": int, "num_workers": int}


# Classes torch's weights-only unpickler may rebuild as well: plain attribute bags with no code of their own (the
# `args` entry DINO, iBOT, MAE and the CVMI-Lab SlotMIM reference pickle next to their weights). Every path that
# reads a .pt/.pth file goes through load_weights_only, so every one allows exactly these.
SAFE_PICKLE_GLOBALS = (argparse.Namespace, pathlib.PosixPath)


class UnsafePickleError(SlotMIMError):
    """A .pt file that only full unpickling (which can run arbitrary code) would load."""


def load_weights_only(path: str | Path, map_location: str | torch.device = "cpu", what: str = "checkpoint",
                      allowed_globals: tuple = SAFE_PICKLE_GLOBALS) -> Any:
    """`torch.load(path, weights_only=True)`; a file that needs more is refused with one line, never unpickled.

    `allowed_globals` are classes that are safe to rebuild from data (default :data:`SAFE_PICKLE_GLOBALS`):
    torch's restricted unpickler then accepts them too.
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


# Layouts a SlotMIM loader recognises, named in the error for a file that matches none of them.
REFERENCE_FORMAT = "cvmi-lab-slotmim"
KNOWN_LAYOUTS = (
    "slotmim-train checkpoint (format='slotmim-train-checkpoint', config, model: student.*/teacher.*)",
    "CVMI-Lab SlotMIM ckpt_epoch_*.pth / current.pth (args, model: encoder_k.*, projector_k.mlp.*, "
    "grouping_k.prototypes_patch.weight)",
    "slotmim export (a folder with config.json + model.safetensors, or a .safetensors file with timm_model "
    "metadata)",
)


def key_prefixes(obj: Any, limit: int = 8) -> str:
    """What a loaded file holds, for error messages: top-level entries, and the key prefixes of the tensors in
    each nested state dict, e.g. "args, epoch, model{encoder_q.(152), encoder_k.(152), projector_k.(6)}"."""
    def prefixes(state: dict) -> str:
        counts: dict[str, int] = {}
        for key in state:
            head = str(key).split(".", 1)[0] + ("." if "." in str(key) else "")
            counts[head] = counts.get(head, 0) + 1
        items = list(counts.items())
        text = ", ".join(f"{k}({n})" for k, n in items[:limit])
        return text + (f", ... {len(items) - limit} more" if len(items) > limit else "")

    if isinstance(obj, dict):
        if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
            return prefixes(obj)
        parts = []
        for key, value in list(obj.items())[:limit]:
            tensors = isinstance(value, dict) and any(isinstance(v, torch.Tensor) for v in value.values())
            parts.append(f"{key}{{{prefixes(value)}}}" if tensors else str(key))
        return ", ".join(parts) + (f", ... {len(obj) - limit} more entries" if len(obj) > limit else "") or "{}"
    return f"a {type(obj).__name__}, not a dict"


def not_a_known_layout(path: Path | str, obj: Any, what: str = "checkpoint") -> SlotMIMError:
    return SlotMIMError(f"{what} {path} matches no known layout: it holds {key_prefixes(obj)}; known layouts: "
                        + "; ".join(KNOWN_LAYOUTS))


def check_checkpoint(ckpt: Any, path: Path | str, for_resume: bool = False) -> dict[str, Any]:
    """A loaded object checked for the entries of a slotmim-train checkpoint that its users read."""
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        if is_reference_checkpoint(ckpt):
            raise SlotMIMError(f"{path} is a CVMI-Lab SlotMIM checkpoint, not a slotmim-train checkpoint: "
                               f"evaluate it as slotmim:{path} or convert it with `slotmim-eval convert {path} OUT`")
        raise SlotMIMError(f"{path} is not a slotmim-train checkpoint (no format={CHECKPOINT_FORMAT!r} entry; "
                           f"it holds {key_prefixes(ckpt)})")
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


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    for_resume: bool = False) -> dict[str, Any]:
    """A slotmim-train checkpoint, loaded weights-only and checked for the entries its users read."""
    path = Path(path)
    require_file(path, "checkpoint", "pass a file written by slotmim-train (e.g. OUT/checkpoints/last.pt)",
                 SlotMIMError)
    return check_checkpoint(load_weights_only(path, map_location, "checkpoint"), path, for_resume)


def config_digest(config: dict[str, Any]) -> str:
    """Digest of a training config without its seed: runs of one recipe that differ only in the seed share it."""
    plain = json.loads(json.dumps(layout_before_moves(config), default=str))  # the same for either layout
    if isinstance(plain.get("train"), dict):
        plain["train"].pop("seed", None)
    return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()[:16]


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


# ------------------------------------------------------------------------------------- the CVMI-Lab reference
# The reference's main_pretrain_mim.py saves {"args": Namespace, "model": SlotMIM.state_dict() with "module." and
# "_orig_mod." stripped, "optimizer", "epoch"[, "scaler"]} as ckpt_epoch_<E>.pth (and current.pth). The model holds
# encoder_q/encoder_k (timm ViTs with a mask_token and no head), projector_q/projector_k (DINOHead: .mlp = Linear,
# GELU, Linear, GELU, Linear), grouping_q/grouping_k (prototypes_patch: nn.Embedding(C, 256)), predictor_slot and
# the center. Its eval_voc.py evaluates encoder_k + projector_k + grouping_k: the EMA teacher, as here.
_VIT_SIZES = {192: "tiny", 384: "small", 768: "base", 1024: "large", 1280: "huge"}


def is_reference_checkpoint(obj: Any) -> bool:
    model = obj.get("model") if isinstance(obj, dict) else None
    if not isinstance(model, dict):
        return False
    keys = [_strip_wrappers(k) for k in model]
    return "grouping_k.prototypes_patch.weight" in keys and any(k.startswith("encoder_k.") for k in keys)


def _strip_wrappers(key: str) -> str:
    return str(key).replace("module.", "").replace("_orig_mod.", "")


def infer_vit(state: dict[str, torch.Tensor], where: str, hint: str | None = None) -> tuple[str, dict]:
    """(timm name, kwargs) of the plain ViT whose timm-named state dict this is (DINO, iBOT, MAE, the reference):
    width from cls_token, patch from the patch embedding, input size from pos_embed, depth from the blocks.
    `hint` (the file's own arch argument, e.g. 'vit_small', 'mae_vit_base_patch16') must agree."""
    needed = [k for k in ("cls_token", "pos_embed", "patch_embed.proj.weight", "blocks.0.mlp.fc1.weight")
              if k not in state]
    if needed:
        raise SlotMIMError(f"{where} holds no plain ViT backbone (no {needed[0]}; it holds {key_prefixes(state)}); "
                           "pass its timm architecture with --arch")
    embed_dim = int(state["cls_token"].shape[-1])
    patch = int(state["patch_embed.proj.weight"].shape[-1])
    depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks.") and k.split(".")[1].isdigit())
    tokens = int(state["pos_embed"].shape[1])
    grid = math.isqrt(max(tokens - 1, 0))
    size = _VIT_SIZES.get(embed_dim)
    mlp_ratio = state["blocks.0.mlp.fc1.weight"].shape[0] / embed_dim
    if size is None or grid * grid != tokens - 1 or mlp_ratio != 4:
        raise SlotMIMError(f"{where}: a ViT of width {embed_dim}, {tokens} position embeddings and MLP ratio "
                           f"{mlp_ratio:g} is not one of timm's standard ViTs; pass its timm architecture with --arch")
    named = re.search(r"(tiny|small|base|large|huge)", hint or "")
    if named and named.group(1) != size:
        raise SlotMIMError(f"{where}: its arguments say {hint!r} but its tensors are a ViT-{size} "
                           f"(width {embed_dim}); the file is damaged or was edited")
    name = f"vit_{size}_patch{patch}_224"
    if not timm.is_model(name):
        name = f"vit_{size}_patch16_224" if size != "huge" else "vit_huge_patch14_224"
    return name, {"img_size": grid * patch, "patch_size": patch, "depth": depth}


def projector_from_state(state: dict[str, torch.Tensor], where: str) -> torch.nn.Sequential:
    """The Linear-GELU projector (slotmim.layers.mlp; the reference's DINOHead.mlp) a `{i}.weight` state dict holds."""
    linear = sorted(int(k.split(".")[0]) for k in state if k.endswith(".weight") and k.split(".")[0].isdigit())
    if not linear or linear != list(range(0, 2 * len(linear), 2)):
        raise SlotMIMError(f"{where}: its projector tensors ({', '.join(sorted(state)) or 'none'}) are not a "
                           "Linear-GELU stack; the file is damaged or was edited")
    first, last = state[f"{linear[0]}.weight"], state[f"{linear[-1]}.weight"]
    head = mlp(int(first.shape[1]), int(first.shape[0]), int(last.shape[0]), len(linear))
    try:
        head.load_state_dict(state)
    except RuntimeError as exc:
        raise SlotMIMError(f"{where}: its projector tensors do not form one MLP ({_first_line(exc)}); "
                           "the file is damaged or was edited") from None
    return head


def _create_vit(name: str, kwargs: dict, where: str) -> torch.nn.Module:
    try:
        return timm.create_model(name, pretrained=False, num_classes=0, **kwargs)
    except Exception as exc:  # an unknown name or arguments the family does not take
        raise SlotMIMError(f"{where}: timm cannot build {name} with {kwargs} ({type(exc).__name__}: "
                           f"{_first_line(exc)})") from None


def reference_teacher(ckpt: dict[str, Any], where: str) -> tuple[SlotMIMTeacher, dict[str, Any]]:
    """The EMA teacher (encoder_k + projector_k + grouping_k) of a CVMI-Lab SlotMIM checkpoint, and what the file
    says about itself: {"method", "step" (its epoch), "timm_model", "timm_kwargs", "source_format", "source_args"}."""
    model = {_strip_wrappers(k): v for k, v in ckpt["model"].items() if isinstance(v, torch.Tensor)}

    def part(prefix: str) -> dict[str, torch.Tensor]:
        return {k[len(prefix):]: v for k, v in model.items() if k.startswith(prefix)}

    args = ckpt.get("args")
    arch_hint = getattr(args, "arch", None) if args is not None else None
    backbone_state = {k: v for k, v in part("encoder_k.").items() if k != "mask_token" and not k.startswith("head.")}
    name, kwargs = infer_vit(backbone_state, where, arch_hint if isinstance(arch_hint, str) else None)
    backbone = _create_vit(name, kwargs, where)
    _load_strict(backbone, backbone_state, Path(where))
    projector = projector_from_state(part("projector_k.mlp."), where)
    prototypes = model["grouping_k.prototypes_patch.weight"]
    if prototypes.dim() != 2 or prototypes.shape[1] != projector[-1].out_features:
        raise SlotMIMError(f"{where}: grouping_k.prototypes_patch.weight has shape {tuple(prototypes.shape)}, its "
                           f"projector gives {projector[-1].out_features}-d features; the file is damaged")
    layer = Prototypes(int(prototypes.shape[0]), int(prototypes.shape[1]))
    layer.weight.data.copy_(prototypes)
    teacher = SlotMIMTeacher(backbone, projector, layer)
    plain_args = {k: v for k, v in vars(args).items() if isinstance(v, (str, int, float, bool)) or v is None} \
        if isinstance(args, argparse.Namespace) else (args if isinstance(args, dict) else {})
    epoch = ckpt.get("epoch")
    info = {"method": "slotmim", "step": int(epoch) if isinstance(epoch, int) and not isinstance(epoch, bool) else None,
            "timm_model": name, "timm_kwargs": kwargs, "source_format": REFERENCE_FORMAT,
            "source_args": {k: plain_args[k] for k in ("arch", "dataset", "data_dir", "num_prototypes", "epochs",
                                                       "image_size") if k in plain_args}}
    return teacher, info


# ------------------------------------------------------------------------------------- exports
EXPORT_WEIGHTS = "model.safetensors"  # inside an export folder; timm's local-dir loader reads this name
EXPORT_CONFIG = "config.json"
# The only timm kwargs an export writes (slotmim.layers.timm_kwargs, infer_vit), each an integer: a metadata value
# outside this set (e.g. checkpoint_path, which would make timm open a file) is refused, never passed on.
EXPORT_KWARGS = ("img_size", "patch_size", "depth")


def export_weights_file(path: str | Path) -> Path:
    """The backbone file of an export given as its folder or as the file itself."""
    path = Path(path)
    # A folder without the weights file stays as it is, so the error names the folder ("is a folder").
    return path / EXPORT_WEIGHTS if path.is_dir() and (path / EXPORT_WEIGHTS).exists() else path


def is_export_folder(path: str | Path) -> bool:
    path = Path(path)
    return path.is_dir() and (path / EXPORT_CONFIG).is_file() and (path / EXPORT_WEIGHTS).is_file()


def heads_path(backbone_path: str | Path) -> Path:
    path = export_weights_file(backbone_path)
    stem = path.name[: -len(".safetensors")] if path.name.endswith(".safetensors") else path.name
    return path.with_name(stem + ".heads.safetensors")


def export_build_args(meta: dict[str, str], path: Path | str) -> tuple[str, dict[str, int]]:
    """(timm name, kwargs) from an export's metadata, allowing only what an export writes."""
    name = meta.get("timm_model")
    if not name or not timm.is_model(name):
        raise SlotMIMError(f"{path}: its timm_model metadata {name!r} is not a timm architecture; "
                           "write it again with `slotmim-eval convert` or `slotmim-train export`")
    try:
        kwargs = json.loads(meta.get("timm_kwargs") or "{}")
    except ValueError as exc:
        raise SlotMIMError(f"{path}: its timm_kwargs metadata is not JSON ({exc}); export it again") from None
    if not isinstance(kwargs, dict):
        raise SlotMIMError(f"{path}: its timm_kwargs metadata is not a JSON object; export it again")
    foreign = sorted(set(kwargs) - set(EXPORT_KWARGS))
    if foreign:
        raise SlotMIMError(f"{path}: its timm_kwargs metadata holds {', '.join(map(repr, foreign))}, which an export "
                           f"never writes (only {', '.join(EXPORT_KWARGS)}); export it again from its checkpoint")
    for key, value in kwargs.items():
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 4096:
            raise SlotMIMError(f"{path}: its timm_kwargs {key}={value!r} is not an integer in [1, 4096]; "
                               "export it again")
    return name, kwargs


def export_int(meta: dict[str, str], key: str, path: Path | str) -> int | None:
    """An integer metadata entry of an export (step, img_size, ...), None where it is empty."""
    text = meta.get(key)
    if text in (None, ""):
        return None
    try:
        return int(text)
    except ValueError:
        raise SlotMIMError(f"{path}: its {key!r} metadata is {text!r}, not an integer; export it again") from None


def _safetensors_metadata(path: Path, what: str) -> dict[str, str]:
    try:
        with safe_open(str(path), framework="pt") as f:
            return f.metadata() or {}
    except Exception as exc:  # not a safetensors file, a truncated header, ...
        raise SlotMIMError(f"{what} {path} is not a readable safetensors file ({_first_line(exc)}); "
                           "write it again with `slotmim-train export CKPT OUT`") from None


def export_metadata(path: str | Path) -> dict[str, str]:
    return _safetensors_metadata(export_weights_file(path), "exported backbone")


def heads_metadata(path: str | Path) -> dict[str, str]:
    """The metadata of the heads file beside an export's backbone (folder or file)."""
    return _safetensors_metadata(heads_path(path), "heads file")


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
    """Rebuild an exported backbone (folder or file) with plain timm and load its weights (strict)."""
    path = export_weights_file(path)
    require_file(path, "exported backbone", "write it with `slotmim-train export CKPT OUT`", SlotMIMError)
    meta = _safetensors_metadata(path, "exported backbone")
    if meta.get("format") != EXPORT_FORMAT:
        raise SlotMIMError(f"{path} is not a slotmim export "
                           f"(metadata format={meta.get('format')!r}, expected {EXPORT_FORMAT!r})")
    name, kwargs = export_build_args(meta, path)
    try:
        model = timm.create_model(name, pretrained=False, num_classes=0, **kwargs)
    except Exception as exc:  # an architecture that takes none of these arguments
        raise SlotMIMError(f"exported backbone {path}: its timm_model/timm_kwargs metadata does not build a model "
                           f"({type(exc).__name__}: {_first_line(exc)}); "
                           "write it again with `slotmim-train export`") from None
    _load_strict(model, _safetensors_tensors(path, "exported backbone", str(map_location)), path)
    return model.eval()


def _teacher_from_export(path: Path, map_location: str | torch.device) -> SlotMIMTeacher:
    sidecar = heads_path(path)
    if path_kind(sidecar) == "does not exist":
        raise SlotMIMError(f"{sidecar} is missing: load_teacher needs the heads file written next to "
                           f"{path.name} by `slotmim-train export`")
    require_file(sidecar, "heads file", "write it again with `slotmim-train export`", SlotMIMError)
    heads_meta = _safetensors_metadata(sidecar, "heads file")
    pairs = (heads_meta.get("pair"), _safetensors_metadata(path, "exported backbone").get("pair"))
    if any(pairs) and pairs[0] != pairs[1]:
        raise SlotMIMError(f"heads file {sidecar} does not belong to {path.name}: they come from different "
                           "exports (one was replaced alone, or an export was interrupted); write the pair again "
                           "with `slotmim-train export`")
    heads = _safetensors_tensors(sidecar, "heads file", str(map_location))
    if "config" not in heads_meta:  # a conversion (e.g. of the CVMI-Lab reference): shapes define the heads
        backbone = create_timm_backbone(path, str(map_location))
        if "prototype_layer.weight" not in heads:
            raise SlotMIMError(f"heads file {sidecar} lacks prototype_layer.weight; "
                               "write it again with `slotmim-train export`")
        projector = projector_from_state({k[len("projector."):]: v for k, v in heads.items()
                                          if k.startswith("projector.")}, str(sidecar))
        weight = heads["prototype_layer.weight"]
        if weight.dim() != 2 or weight.shape[1] != projector[-1].out_features:
            raise SlotMIMError(f"heads file {sidecar}: prototype_layer.weight has shape {tuple(weight.shape)}, its "
                               f"projector gives {projector[-1].out_features}-d features; the file is damaged")
        layer = Prototypes(int(weight.shape[0]), int(weight.shape[1]))
        layer.weight.data.copy_(weight)
        return SlotMIMTeacher(backbone, projector, layer)
    try:
        config = json.loads(heads_meta["config"])
    except ValueError as exc:
        raise SlotMIMError(f"heads file {sidecar} has no readable 'config' metadata ({type(exc).__name__}); "
                           "write it again with `slotmim-train export`") from None
    if not isinstance(config, dict):
        raise SlotMIMError(f"heads file {sidecar}: its 'config' metadata is not a table; "
                           "write it again with `slotmim-train export`")
    cfg = Config.from_dict(config, f"{sidecar} config")
    check_fits(cfg, f"{sidecar} config", 0.5)  # the teacher: about half of student + teacher
    teacher = build_teacher(cfg)
    _load_strict(teacher.backbone, _safetensors_tensors(path, "exported backbone", str(map_location)), path)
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
    return teacher


def load_teacher(path: str | Path, map_location: str | torch.device = "cpu") -> SlotMIMTeacher:
    """A SlotMIMTeacher (eval mode, no grad) from a training checkpoint, a CVMI-Lab SlotMIM checkpoint or an
    export (folder, or backbone .safetensors with its .heads.safetensors). Sets `teacher.pretrain_dataset` and
    `teacher.source` ({"method", "step", "source_format", "run_config", ...}: what the file says about itself)."""
    path = Path(path)
    source: dict[str, Any] = {"method": "slotmim"}
    if path.is_dir() or path.name.endswith(".safetensors"):
        path = export_weights_file(path)
        meta = _safetensors_metadata(path, "exported backbone")
        teacher = _teacher_from_export(path, map_location)
        pretrain_dataset = meta.get("pretrain_dataset") or None
        source.update(step=export_int(meta, "step", path), source_format=meta.get("source_format") or EXPORT_FORMAT,
                      run_config=meta.get("run_config") or None)
    else:
        require_file(path, "checkpoint", "pass a file written by slotmim-train (e.g. OUT/checkpoints/last.pt)",
                     SlotMIMError)
        ckpt = load_weights_only(path, map_location, "checkpoint")
        if is_reference_checkpoint(ckpt):
            teacher, info = reference_teacher(ckpt, f"CVMI-Lab SlotMIM checkpoint {path}")
            pretrain_dataset = None  # the reference records only a data path, not which recipe it holds
            source.update({k: info[k] for k in ("step", "source_format", "source_args")})
        else:
            if not (isinstance(ckpt, dict) and ckpt.get("format") == CHECKPOINT_FORMAT):
                raise not_a_known_layout(path, ckpt)
            ckpt = check_checkpoint(ckpt, path)
            pretrain_dataset = ckpt.get("pretrain_dataset")
            teacher = _teacher_from_checkpoint(ckpt, f"checkpoint {path}")
            source.update(step=ckpt["step"], source_format=CHECKPOINT_FORMAT, run_config=config_digest(ckpt["config"]))
    teacher.pretrain_dataset = pretrain_dataset  # recipe of the training catalog (None for old files)
    teacher.source = source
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
    {"method", "pretrain_dataset", "step", "run_config"}."""
    ckpt = read_checkpoint(path, "cpu")
    cfg, method = method_from_checkpoint(ckpt, f"checkpoint {path}")
    info = {"method": cfg.method, "pretrain_dataset": ckpt.get("pretrain_dataset"), "step": ckpt["step"],
            "run_config": config_digest(ckpt["config"])}
    return method.export_backbone().eval().to(map_location), info


def _timm_config(backbone: torch.nn.Module, name: str, kwargs: dict, meta: dict[str, str]) -> dict[str, Any]:
    """config.json of an export folder: what timm's local-dir loader reads (architecture, model_args,
    pretrained_cfg), plus this project's own description under "slotmim" (timm ignores it)."""
    img_size = int(kwargs.get("img_size") or backbone.patch_embed.img_size[0])
    return {
        "architecture": name,
        "num_classes": 0,
        "num_features": int(backbone.num_features),
        "global_pool": str(getattr(backbone, "global_pool", "token")),
        "model_args": {**kwargs, "num_classes": 0},
        "pretrained_cfg": {"input_size": [3, img_size, img_size], "fixed_input_size": True,
                           "interpolation": "bicubic", "crop_pct": 0.875, "crop_mode": "center",
                           "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD), "num_classes": 0,
                           "first_conv": "patch_embed.proj", "classifier": "head"},
        "slotmim": {k: v for k, v in meta.items() if k not in ("timm_model", "timm_kwargs")},
    }


def _save_safetensors(tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str]) -> None:
    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous() for k, v in tensors.items()}, str(tmp), metadata=metadata)


def write_export(out: str | Path, backbone: torch.nn.Module, *, name: str, kwargs: dict, meta: dict[str, str],
                 heads: dict[str, torch.Tensor] | None = None, heads_meta: dict[str, str] | None = None
                 ) -> tuple[Path, Path | None]:
    """Write an export: a folder (config.json + model.safetensors [+ model.heads.safetensors]) that timm loads with
    create_model("local-dir:OUT", pretrained=True), or, for OUT ending in .safetensors, the older file pair. A folder
    is staged beside OUT and swapped in whole, so a reader never sees one export's backbone with another's heads.
    Returns (backbone file, heads file or None)."""
    out = Path(out)
    meta = {"format": EXPORT_FORMAT, "timm_model": name, "timm_kwargs": json.dumps(kwargs),
            "img_size": str(kwargs.get("img_size") or int(backbone.patch_embed.img_size[0])),
            "patch_size": str(int(backbone.patch_embed.patch_size[0])), "embed_dim": str(int(backbone.embed_dim)),
            **meta}
    if heads is not None:
        meta["num_prototypes"] = str(int(heads["prototype_layer.weight"].shape[0]))
    # The two files are one export: both carry the same pair id, and a loader refuses a backbone and heads of
    # different exports (the file pair is renamed heads first: a crash between the renames leaves a pair that
    # does not match, refused, never a mixed one; a folder is swapped in whole).
    meta["pair"] = secrets.token_hex(8)
    heads_meta = {"format": "slotmim-teacher-heads", **(heads_meta or {}), "pair": meta["pair"]}
    try:
        return _write_export(out, backbone, name, kwargs, meta, heads, heads_meta)
    except (OSError, SafetensorError) as exc:
        why = (write_error(exc, out) if isinstance(exc, OSError) else None) or _first_line(exc)
        raise SlotMIMError(f"export to {out} failed ({why}); the previous export, if any, is kept as it was: "
                           "free space (or raise the limit) and rerun") from None


def _write_export(out: Path, backbone: torch.nn.Module, name: str, kwargs: dict, meta: dict[str, str],
                  heads: dict[str, torch.Tensor] | None, heads_meta: dict[str, str]) -> tuple[Path, Path | None]:
    if out.name.endswith(".safetensors"):
        if out.is_dir():
            raise SlotMIMError(f"export target {out} is a folder; pass a new name (a folder export takes a path "
                               "without .safetensors)")
        out.parent.mkdir(parents=True, exist_ok=True)
        sidecar = heads_path(out)
        meta["heads_file"] = sidecar.name if heads is not None else ""
        if heads is None:
            _save_safetensors(backbone.state_dict(), out, meta)
            sidecar.unlink(missing_ok=True)  # a stale heads file would be read as this export's
            return out, None
        with atomic_path(out) as tmp_backbone:  # both written first; the heads renamed first
            save_file({k: v.detach().contiguous() for k, v in backbone.state_dict().items()}, str(tmp_backbone),
                      metadata=meta)
            _save_safetensors(heads, sidecar, heads_meta)
        return out, sidecar
    if out.exists() and not (out.is_dir() and (is_export_folder(out) or not any(out.iterdir()))):
        raise SlotMIMError(f"export target {out} exists and is not an export folder; pass a new folder name")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        meta["heads_file"] = heads_path(staging).name if heads is not None else ""
        _save_safetensors(backbone.state_dict(), staging / EXPORT_WEIGHTS, meta)
        if heads is not None:
            _save_safetensors(heads, heads_path(staging), heads_meta)
        with atomic_path(staging / EXPORT_CONFIG) as tmp:
            tmp.write_text(json.dumps(_timm_config(backbone, name, kwargs, meta), indent=2) + "\n")
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        if out.exists():
            os.replace(out, old)
        os.replace(staging, out)
        fsync_dir(out.parent)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out / EXPORT_WEIGHTS, heads_path(out) if heads is not None else None


def export_teacher(checkpoint: str | Path, out: str | Path) -> tuple[Path, Path | None]:
    """Write the evaluated backbone (the EMA teacher's; MAE's encoder) with timm's key names, and, for
    SlotMIM, its projector and prototypes beside it (see write_export). Returns (backbone file, heads file or None)."""
    ckpt = read_checkpoint(checkpoint)
    cfg, method = method_from_checkpoint(ckpt, f"checkpoint {checkpoint}")
    backbone = method.export_backbone()
    heads = method.export_heads()
    meta = {"method": cfg.method, "step": str(ckpt["step"]),
            "pretrain_dataset": str(ckpt.get("pretrain_dataset") or ""), "preset": cfg.preset,
            "source_format": CHECKPOINT_FORMAT, "run_config": config_digest(ckpt["config"])}
    return write_export(out, backbone, name=cfg.model.arch, kwargs=timm_kwargs(cfg.model), meta=meta, heads=heads,
                        heads_meta={"config": json.dumps(cfg.to_dict())})
