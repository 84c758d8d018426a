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
  img_size), img_size, patch_size, embed_dim, num_prototypes, step, preset, heads_file.
  `create_timm_backbone(OUT)` does exactly this.
- OUT with `.safetensors` -> `.heads.safetensors`: `projector.*` and `prototype_layer.weight`
  (raw, un-normalised), with the full training config as JSON metadata.

Training checkpoints (`<out>/checkpoints/last.pt`, written via a temporary file and an atomic
rename) hold the model (student, teacher, center), optimizer, grad scaler, step, RNG states, the
loader's stream position and meters, so that `--resume` continues exactly.
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import timm
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from slotmim.config import Config
from slotmim.errors import SlotMIMError
from slotmim.model import SlotMIMTeacher, build_teacher, timm_kwargs

CHECKPOINT_FORMAT = "slotmim-train-checkpoint"
EXPORT_FORMAT = "slotmim-teacher-backbone"


def save_atomic(obj: dict[str, Any], path: Path) -> None:
    """torch.save to a temporary name in the same folder, fsync, then rename over `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def rng_state() -> dict[str, Any]:
    state = {
        "python": random.getstate(),
        "numpy": [x.tolist() if isinstance(x, np.ndarray) else x for x in np.random.get_state()],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(_as_tuple(state["python"]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


def _as_tuple(x: Any) -> Any:
    return tuple(_as_tuple(i) for i in x) if isinstance(x, (list, tuple)) else x


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise SlotMIMError(f"checkpoint {path} does not exist; pass a file written by slotmim-train (e.g. OUT/checkpoints/last.pt)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise SlotMIMError(f"checkpoint {path} could not be read ({type(exc).__name__}: {exc}); is it a slotmim-train checkpoint?") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise SlotMIMError(f"{path} is not a slotmim-train checkpoint (no format={CHECKPOINT_FORMAT!r} entry)")
    return ckpt


def _teacher_from_checkpoint(ckpt: dict[str, Any]) -> SlotMIMTeacher:
    cfg = Config.from_dict(ckpt["config"], "checkpoint config")
    teacher = build_teacher(cfg)
    prefix = "teacher."
    state = {k[len(prefix):]: v for k, v in ckpt["model"].items() if k.startswith(prefix)}
    teacher.load_state_dict(state)
    return teacher


def heads_path(backbone_path: str | Path) -> Path:
    path = Path(backbone_path)
    stem = path.name[: -len(".safetensors")] if path.name.endswith(".safetensors") else path.name
    return path.with_name(stem + ".heads.safetensors")


def create_timm_backbone(path: str | Path, map_location: str = "cpu") -> torch.nn.Module:
    """Rebuild an exported backbone with plain timm and load its weights (strict)."""
    path = Path(path)
    if not path.is_file():
        raise SlotMIMError(f"exported backbone {path} does not exist; write it with `slotmim-train export CKPT OUT`")
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != EXPORT_FORMAT:
        raise SlotMIMError(f"{path} is not a slotmim export (metadata format={meta.get('format')!r}, expected {EXPORT_FORMAT!r})")
    model = timm.create_model(meta["timm_model"], pretrained=False, num_classes=0, **json.loads(meta["timm_kwargs"]))
    model.load_state_dict(load_file(str(path), device=str(map_location)))
    return model.eval()


def load_teacher(path: str | Path, map_location: str | torch.device = "cpu") -> SlotMIMTeacher:
    """A SlotMIMTeacher (eval mode, no grad) from a training checkpoint or an exported backbone."""
    path = Path(path)
    if path.name.endswith(".safetensors"):
        sidecar = heads_path(path)
        if not sidecar.is_file():
            raise SlotMIMError(f"{sidecar} is missing: load_teacher needs the heads file written next to {path.name} by `slotmim-train export`")
        with safe_open(str(sidecar), framework="pt") as f:
            cfg = Config.from_dict(json.loads(f.metadata()["config"]), f"{sidecar} config")
        with safe_open(str(path), framework="pt") as f:
            pretrain_dataset = (f.metadata() or {}).get("pretrain_dataset") or None
        teacher = build_teacher(cfg)
        teacher.backbone.load_state_dict(load_file(str(path), device=str(map_location)))
        heads = load_file(str(sidecar), device=str(map_location))
        teacher.projector.load_state_dict({k[len("projector."):]: v for k, v in heads.items() if k.startswith("projector.")})
        teacher.prototype_layer.weight.data.copy_(heads["prototype_layer.weight"])
    else:
        ckpt = read_checkpoint(path, map_location)
        pretrain_dataset = ckpt.get("pretrain_dataset")
        teacher = _teacher_from_checkpoint(ckpt)
    teacher.pretrain_dataset = pretrain_dataset  # recipe of the training catalog (None for old files)
    teacher.requires_grad_(False)
    return teacher.eval().to(map_location)


def export_teacher(checkpoint: str | Path, out: str | Path) -> tuple[Path, Path]:
    """Write the teacher backbone (timm keys) and its heads as two safetensors files."""
    ckpt = read_checkpoint(checkpoint)
    cfg = Config.from_dict(ckpt["config"], "checkpoint config")
    teacher = _teacher_from_checkpoint(ckpt)
    out = Path(out)
    if not out.name.endswith(".safetensors"):
        raise SlotMIMError(f"export target {out} must end in .safetensors")
    out.parent.mkdir(parents=True, exist_ok=True)
    sidecar = heads_path(out)
    meta = {
        "format": EXPORT_FORMAT,
        "timm_model": cfg.model.arch,
        "timm_kwargs": json.dumps(timm_kwargs(cfg.model)),
        "img_size": str(cfg.model.img_size),
        "patch_size": str(teacher.patch_size),
        "embed_dim": str(teacher.embed_dim),
        "num_prototypes": str(teacher.num_prototypes),
        "step": str(ckpt["step"]),
        "pretrain_dataset": str(ckpt.get("pretrain_dataset") or ""),
        "preset": cfg.preset,
        "heads_file": sidecar.name,
    }
    backbone_state = {k: v.contiguous() for k, v in teacher.backbone.state_dict().items()}
    save_file(backbone_state, str(out), metadata=meta)
    heads = {f"projector.{k}": v.contiguous() for k, v in teacher.projector.state_dict().items()}
    heads["prototype_layer.weight"] = teacher.prototype_layer.weight.detach().contiguous()
    save_file(heads, str(sidecar), metadata={"format": "slotmim-teacher-heads", "config": json.dumps(cfg.to_dict())})
    return out, sidecar
