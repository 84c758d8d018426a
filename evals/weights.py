"""Weight files of released and own checkpoints, read as a timm backbone's state dict.

Weight files may wrap the state dict (``model`` / ``state_dict`` / ``teacher`` / ``target_encoder`` keys, as
MAE, iBOT and DINO save them) and may prefix keys with ``module.``, ``backbone.`` or ``encoder.``; both are
unwrapped. timm's own checkpoint filter then converts the original DINOv2/MAE layouts and resamples position
embeddings to ``img_size``. Missing backbone weights are an error (one line naming the file and a key), never
a silently random layer. Which released format a file is comes from its own entries (:func:`identify_source`).
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
from safetensors import safe_open
from safetensors.torch import load_file

from evals.errors import EvalInputError
from slotmim.checkpoint import CHECKPOINT_FORMAT
from slotmim.export import EXPORT_FORMAT, export_int
from slotmim.reference import REFERENCE_FORMAT, is_reference_checkpoint
from slotmim.safeload import SAFE_PICKLE_GLOBALS, key_prefixes, load_weights_only
from slotmim.teacher import KNOWN_LAYOUTS
from slotmim_core.errors import require_file

# Keys under which training scripts nest the backbone state dict, tried in this order (DINO saves both
# "student" and "teacher": the teacher is the one evaluated, as in DINO's own eval scripts).
_WRAPPER_KEYS = ("teacher", "target_encoder", "model_ema", "state_dict", "model", "module", "backbone", "encoder")


_KEY_PREFIXES = ("module.", "backbone.", "encoder.", "_orig_mod.")


# Momentum-encoder prefixes (MoCo naming, kept by the CVMI-Lab SlotMIM reference: encoder_q = student,
# encoder_k = EMA teacher): where a state dict holds one, its tensors are the backbone evaluated.
_TEACHER_PREFIXES = ("encoder_k.",)


TIMM_LAYOUTS = ("a timm / DINO / iBOT / MAE / DINOv2 backbone state dict, optionally under "
                + "/".join(_WRAPPER_KEYS) + " and prefixed " + ", ".join(_KEY_PREFIXES + _TEACHER_PREFIXES))


# ---------------------------------------------------------------------- weight files
def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Load a local weight file and unwrap it to a flat ``name -> tensor`` dict."""
    return read_weights(path)[0]


def load_weights_object(path: Path) -> Any:
    """The object a local weights file holds (safetensors: its tensors), read weights-only."""
    path = Path(path)
    require_file(path, "weights file", "pass an existing local file (nothing is downloaded)", EvalInputError)
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        try:
            return load_file(str(path), device="cpu")
        except Exception as exc:  # corrupt / not safetensors
            raise EvalInputError(f"weights file {path} is not a readable safetensors file ({exc})") from None
    if suffix in (".pth", ".pt", ".bin", ".ckpt"):
        return torch_load_weights_only(path)
    raise EvalInputError(
        f"weights file {path} has suffix {suffix or '(none)'}; expected .safetensors, .pth, .pt, .bin or .ckpt"
    )


def read_weights(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(flat ``name -> tensor`` backbone state, what the file says about itself: :func:`identify_source`)."""
    path = Path(path)
    obj = load_weights_object(path)
    source = identify_source(obj)
    if path.suffix.lower() == ".safetensors":
        source.update(_export_source(path))
    return unwrap_state_dict(obj, path), source


def identify_source(obj: Any) -> dict:
    """Which released format a loaded file is, from its own entries (never from its name): ``source_format``,
    ``method`` and ``step`` where the file says so. DINO and iBOT save ``{student, teacher, optimizer, epoch, args,
    dino_loss | ibot_loss}``, MAE ``{model, optimizer, epoch, scaler, args}`` (args.model ``mae_vit_*``), the
    CVMI-Lab SlotMIM reference ``{args, model: encoder_q/encoder_k/..., optimizer, epoch}``."""
    if not isinstance(obj, dict):
        return {}
    args = obj.get("args")
    fields = vars(args) if isinstance(args, argparse.Namespace) else (args if isinstance(args, dict) else {})
    epoch = obj.get("epoch")
    step = {"step": epoch} if isinstance(epoch, int) and not isinstance(epoch, bool) else {}
    if obj.get("format") == CHECKPOINT_FORMAT:
        config = obj.get("config") if isinstance(obj.get("config"), dict) else {}
        method = config.get("method", "slotmim")
        return {"source_format": CHECKPOINT_FORMAT, "method": str(method)}
    if is_reference_checkpoint(obj):
        return {"source_format": REFERENCE_FORMAT, "method": "slotmim", **step}
    if "teacher" in obj and "student" in obj:
        if "ibot_loss" in obj or any(k in fields for k in ("pred_ratio", "pred_shape", "lambda1")):
            return {"source_format": "ibot", "method": "ibot", **step}
        if "dino_loss" in obj or "local_crops_number" in fields:
            return {"source_format": "dino", "method": "dino", **step}
    if isinstance(obj.get("model"), dict) and (str(fields.get("model", "")).startswith("mae_")
                                               or "mask_ratio" in fields):
        return {"source_format": "mae", "method": "mae", **step}
    return {}


def _export_source(path: Path) -> dict:
    """What a slotmim export's metadata says (method, step, pretrain_dataset, run_config); {} for other files."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = handle.metadata() or {}
    except Exception:  # read_weights has already said what is wrong with the file
        return {}
    if meta.get("format") != EXPORT_FORMAT:
        return {}
    out: dict = {"source_format": meta.get("source_format") or EXPORT_FORMAT}
    for key in ("method", "pretrain_dataset", "run_config"):
        if meta.get(key):
            out[key] = str(meta[key])
    step = export_int(meta, "step", path)
    if step is not None:
        out["step"] = step
    return out


def tensor_digest(state: dict[str, torch.Tensor]) -> str:
    """sha256 (first 16 hex digits) over every tensor's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().to("cpu").contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}\n".encode())
        if tensor.numel():
            digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:16]


def torch_load_weights_only(path: Path):
    """`torch.load(weights_only=True)`: a file that needs full unpickling is refused (one line), never loaded."""
    return load_weights_only(path, "cpu", "weights file", allowed_globals=SAFE_PICKLE_GLOBALS)


def unwrap_state_dict(state, path: Path | str = "<memory>") -> dict[str, torch.Tensor]:
    original = state
    for _ in range(3):  # nested wrappers, e.g. {"teacher": {"backbone.x": ...}} or {"model": {"module.x": ...}}
        if not isinstance(state, dict):
            break
        if any(isinstance(v, torch.Tensor) for v in state.values()) and not any(
            k in state and isinstance(state[k], dict) for k in _WRAPPER_KEYS
        ):
            break
        for key in _WRAPPER_KEYS:
            if key in state and isinstance(state[key], dict):
                state = state[key]
                break
        else:
            break
    if not isinstance(state, dict) or not any(isinstance(v, torch.Tensor) for v in state.values()):
        raise EvalInputError(f"weights file {path} holds no tensor state dict (looked under "
                             f"{', '.join(_WRAPPER_KEYS)}): it holds {key_prefixes(original)}; known layouts: "
                             f"{TIMM_LAYOUTS}; " + "; ".join(KNOWN_LAYOUTS))
    state = {k: v for k, v in state.items() if isinstance(v, torch.Tensor)}
    for prefix in _TEACHER_PREFIXES:
        if any(k.replace("module.", "").startswith(prefix) for k in state):
            state = {k.replace("module.", "")[len(prefix):]: v for k, v in state.items()
                     if k.replace("module.", "").startswith(prefix)}
            state.pop("mask_token", None)  # the reference's masked-image token: a training-time input, no layer
    changed = True
    while changed:
        changed = False
        for prefix in _KEY_PREFIXES:
            matching = [k for k in state if k.startswith(prefix)]
            if matching and len(matching) >= 0.5 * len(state):
                # keep only the prefixed part: e.g. iBOT's "backbone." next to its "head." entries
                state = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
                changed = True
    return state


def load_timm_weights(model: nn.Module, state: dict[str, torch.Tensor], path: Path | str) -> dict:
    """Load ``state`` into a timm model; error on missing backbone weights, report what was unused."""
    state = {k: v for k, v in state.items() if not k.startswith("head.")}  # classifier heads are not evaluated
    try:
        from timm.models.vision_transformer import VisionTransformer, checkpoint_filter_fn

        if isinstance(model, VisionTransformer):
            state = checkpoint_filter_fn(state, model)  # DINOv2/original-layout conversion, pos-embed resampling
    except Exception as exc:
        raise EvalInputError(f"weights file {path} does not fit {type(model).__name__}: {exc}") from None
    own = model.state_dict()
    mismatched = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
    if mismatched:
        k = mismatched[0]
        raise EvalInputError(
            f"weights file {path} does not match the architecture: {k} has shape {tuple(state[k].shape)}, the model "
            f"expects {tuple(own[k].shape)} ({len(mismatched)} mismatched tensors); check the arch in the spec"
        )
    result = model.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(("head.", "fc_norm.", "head_drop"))]
    if missing:
        raise EvalInputError(
            f"weights file {path} lacks {len(missing)} backbone tensors of the architecture (first: {missing[0]}): "
            f"its tensors have the key prefixes {key_prefixes(state)}; known layouts: {TIMM_LAYOUTS}; "
            + "; ".join(KNOWN_LAYOUTS) + " (check the arch in the spec, or the file's format)"
        )
    return {"unexpected_keys": len(result.unexpected_keys), "loaded_tensors": len(state) - len(result.unexpected_keys)}


def file_digest(model: nn.Module, state: dict[str, torch.Tensor]) -> str:
    """Digest of the tensors a file gave the model, as stored (position embeddings before any resampling), so
    the same weights digest alike whatever size they are evaluated at and whichever wrapper held them; a file
    in another layout (timm's filter renamed its keys) digests the loaded model."""
    own = model.state_dict()
    used = {k: v for k, v in state.items() if k in own}
    return tensor_digest(used) if len(used) >= 0.9 * len(own) else tensor_digest(own)


def source_info(source: dict) -> dict:
    return {k: source[k] for k in ("method", "pretrain_dataset", "step", "source_format", "run_config")
            if source.get(k) not in (None, "")}
