"""Export files: a trained teacher's backbone (and SlotMIM's heads) in timm's own layout.

`slotmim-train export CKPT OUT` (`export_teacher`, `write_export`): OUT a folder name gives a timm model folder,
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

Readers honour only the timm kwargs an export writes (EXPORT_KWARGS).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Any

import timm
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from slotmim.checkpoint import CHECKPOINT_FORMAT, config_digest, method_from_checkpoint, read_checkpoint
from slotmim.errors import SlotMIMError
from slotmim.layers import IMAGENET_MEAN, IMAGENET_STD, timm_kwargs
from slotmim.safeload import first_line, load_strict
from slotmim_core.atomic import atomic_path, fsync_dir, write_error
from slotmim_core.errors import require_file

EXPORT_FORMAT = "slotmim-teacher-backbone"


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


def safetensors_metadata(path: Path, what: str) -> dict[str, str]:
    try:
        with safe_open(str(path), framework="pt") as f:
            return f.metadata() or {}
    except Exception as exc:  # not a safetensors file, a truncated header, ...
        raise SlotMIMError(f"{what} {path} is not a readable safetensors file ({first_line(exc)}); "
                           "write it again with `slotmim-train export CKPT OUT`") from None


def export_metadata(path: str | Path) -> dict[str, str]:
    return safetensors_metadata(export_weights_file(path), "exported backbone")


def heads_metadata(path: str | Path) -> dict[str, str]:
    """The metadata of the heads file beside an export's backbone (folder or file)."""
    return safetensors_metadata(heads_path(path), "heads file")


def safetensors_tensors(path: Path, what: str, device: str) -> dict[str, torch.Tensor]:
    """The tensors of an export file, each floating-point and finite: load_state_dict would silently cast int8
    weights, and NaN prototypes would make every assignment NaN."""
    try:
        tensors = load_file(str(path), device=device)
    except Exception as exc:  # the header parsed but the data is short or damaged
        raise SlotMIMError(f"{what} {path} is damaged ({first_line(exc)}); "
                           "write it again with `slotmim-train export CKPT OUT`") from None
    for name, tensor in tensors.items():
        if not tensor.is_floating_point():
            raise SlotMIMError(f"{what} {path}: {name} is {tensor.dtype}, expected floating-point weights; the file "
                               "is damaged or was edited: write it again with `slotmim-train export`")
        if not bool(torch.isfinite(tensor).all()):
            raise SlotMIMError(f"{what} {path}: {name} holds NaN or infinite values; the file is damaged or was "
                               "edited: write it again with `slotmim-train export`")
    return tensors


def create_timm_backbone(path: str | Path, map_location: str = "cpu") -> torch.nn.Module:
    """Rebuild an exported backbone (folder or file) with plain timm and load its weights (strict)."""
    path = export_weights_file(path)
    require_file(path, "exported backbone", "write it with `slotmim-train export CKPT OUT`", SlotMIMError)
    meta = safetensors_metadata(path, "exported backbone")
    if meta.get("format") != EXPORT_FORMAT:
        raise SlotMIMError(f"{path} is not a slotmim export "
                           f"(metadata format={meta.get('format')!r}, expected {EXPORT_FORMAT!r})")
    name, kwargs = export_build_args(meta, path)
    try:
        model = timm.create_model(name, pretrained=False, num_classes=0, **kwargs)
    except Exception as exc:  # an architecture that takes none of these arguments
        raise SlotMIMError(f"exported backbone {path}: its timm_model/timm_kwargs metadata does not build a model "
                           f"({type(exc).__name__}: {first_line(exc)}); "
                           "write it again with `slotmim-train export`") from None
    load_strict(model, safetensors_tensors(path, "exported backbone", str(map_location)), path)
    return model.eval()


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
        why = (write_error(exc, out) if isinstance(exc, OSError) else None) or first_line(exc)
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
