"""``slotmim-eval convert SRC OUT``: a released or trained checkpoint -> this project's export, with everything the
source carries that an evaluation reads.

Sources (:func:`convert`): the CVMI-Lab SlotMIM reference's ``ckpt_epoch_*.pth`` (teacher backbone ``encoder_k``,
projector ``projector_k`` and prototypes ``grouping_k``), a ``slotmim-train`` checkpoint or run folder (any method;
SlotMIM with its heads), an export (folder or ``.safetensors`` pair: rewritten as a folder), and DINO, iBOT, MAE,
DINOv2 or plain timm state dicts (teacher or encoder backbone; their projection heads are not prototypes and no
evaluation reads them, so they are dropped and named). The export is a timm model folder (``config.json``,
``model.safetensors``, ``model.heads.safetensors`` where there are prototypes; :func:`slotmim.export.write_export`)
whose metadata records the method, step and source format the file itself states, never one guessed from its name.
What cannot be converted (no ViT backbone, a layout none of the readers knows) is refused with one line that names
the key prefixes found and the layouts known.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import timm
import torch
from safetensors.torch import load_file
from timm.models.vision_transformer import VisionTransformer

from evals.errors import EvalInputError
from evals.weights import (
    identify_source,
    load_timm_weights,
    load_weights_object,
    unwrap_state_dict,
)
from slotmim.checkpoint import CHECKPOINT_FORMAT
from slotmim.errors import SlotMIMError
from slotmim.export import (
    EXPORT_FORMAT,
    create_timm_backbone,
    export_build_args,
    export_metadata,
    export_teacher,
    export_weights_file,
    heads_metadata,
    heads_path,
    is_export_folder,
    write_export,
)
from slotmim.reference import REFERENCE_FORMAT, infer_vit, is_reference_checkpoint, reference_teacher
from slotmim.safeload import key_prefixes

FORMAT_NAMES = {REFERENCE_FORMAT: "CVMI-Lab SlotMIM", CHECKPOINT_FORMAT: "slotmim-train checkpoint",
                EXPORT_FORMAT: "slotmim export", "dino": "DINO", "ibot": "iBOT", "mae": "MAE",
                "state-dict": "timm-layout state dict"}


def convert(src: Path | str, out: Path | str, *, arch: Optional[str] = None, method: Optional[str] = None,
            pretrain_dataset: Optional[str] = None) -> dict[str, Any]:
    """Convert ``src`` to an export at ``out``; returns {"format", "method", "step", "backbone", "heads",
    "num_prototypes", "dropped"}. ``method``/``pretrain_dataset`` label a file that does not say (an explicit
    value that contradicts what the file says is refused)."""
    return _convert(Path(src), Path(out), arch, method, pretrain_dataset)


def _labels(stated: dict, method: Optional[str], pretrain_dataset: Optional[str], src: Path) -> dict[str, str]:
    said = stated.get("method")
    if method and said and method != said:
        raise EvalInputError(f"{src} says it was trained with {said}, not {method}; drop --method")
    out = {"method": str(method or said or ""), "pretrain_dataset": str(pretrain_dataset or
                                                                         stated.get("pretrain_dataset") or "")}
    if stated.get("step") is not None:
        out["step"] = str(stated["step"])
    return out


def _convert(src: Path, out: Path, arch, method, pretrain_dataset) -> dict[str, Any]:
    if not src.exists():
        raise EvalInputError(f"{src} does not exist; pass a checkpoint, weights file, run folder or export")
    if src.resolve() == out.resolve():
        raise EvalInputError(f"convert {src} onto itself: pass another OUT")
    if src.is_dir() and not is_export_folder(src):
        last = src / "checkpoints" / "last.pt"
        if not last.is_file():
            raise EvalInputError(f"{src} is a folder but neither an export (config.json + model.safetensors) nor a "
                                 "run folder (checkpoints/last.pt); pass the file to convert")
        src = last
    if is_export_folder(src) or (src.name.endswith(".safetensors") and
                                 _quiet_metadata(src).get("format") == EXPORT_FORMAT):
        return _from_export(src, out, method, pretrain_dataset)
    obj = load_weights_object(src)
    if isinstance(obj, dict) and obj.get("format") == CHECKPOINT_FORMAT:
        if arch or method:
            raise EvalInputError(f"{src} is a slotmim-train checkpoint: its config gives the architecture and "
                                 "method; drop --arch/--method")
        backbone_file, heads_file = export_teacher(src, out)
        meta = export_metadata(backbone_file)
        return _summary(CHECKPOINT_FORMAT, meta, backbone_file, heads_file, [])
    if is_reference_checkpoint(obj):
        teacher, info = reference_teacher(obj, f"CVMI-Lab SlotMIM checkpoint {src}")
        labels = _labels(info, method, pretrain_dataset, src)
        meta = {**labels, "source_format": REFERENCE_FORMAT, "source_args": json.dumps(info["source_args"])}
        heads = {**{f"projector.{k}": v for k, v in teacher.projector.state_dict().items()},
                 "prototype_layer.weight": teacher.prototype_layer.weight.detach()}
        dropped = ["encoder_q.* (student)", "projector_q.*", "grouping_q.*", "predictor_slot.*", "center",
                   "encoder_k.mask_token"]
        backbone_file, heads_file = write_export(out, teacher.backbone, name=info["timm_model"],
                                                 kwargs=info["timm_kwargs"], meta=meta, heads=heads)
        return _summary(REFERENCE_FORMAT, meta, backbone_file, heads_file, dropped)
    stated = identify_source(obj)
    try:
        state = unwrap_state_dict(obj, src)
    except EvalInputError:
        raise EvalInputError(f"{src} holds no backbone state dict this tool knows: it holds {key_prefixes(obj)}; "
                             "known layouts: CVMI-Lab SlotMIM, slotmim-train checkpoint, slotmim export, DINO, "
                             "iBOT, MAE, DINOv2 or timm state dicts") from None
    state = {k: v for k, v in state.items()}
    hint = _arch_hint(obj)
    if arch:
        if not timm.is_model(arch):
            raise EvalInputError(f"--arch {arch!r} is not a timm architecture")
        with torch.device("meta"):  # its class only (before ViT arguments reach it): no memory, no init
            probe = timm.create_model(arch, pretrained=False, num_classes=0)
        if not isinstance(probe, VisionTransformer):
            raise EvalInputError(f"convert writes ViT exports; {arch} is a {type(probe).__name__}: evaluate it as "
                                 f"timm:{arch}@{src} instead")
        name, kwargs = arch, (infer_vit(state, str(src), None)[1] if "pos_embed" in state else {})
    else:
        name, kwargs = infer_vit(state, f"weights file {src}", hint)
    model = timm.create_model(name, pretrained=False, num_classes=0, **kwargs)  # a ViT: infer_vit names only ViTs
    load_timm_weights(model, state, src)  # every backbone tensor present, shapes checked
    own = model.state_dict()
    dropped = _prefix_list([k for k in state if k not in own])
    fmt = stated.get("source_format") or "state-dict"
    meta = {**_labels(stated, method, pretrain_dataset, src), "source_format": fmt}
    backbone_file, heads_file = write_export(out, model, name=name, kwargs=kwargs, meta=meta)
    return _summary(fmt, meta, backbone_file, heads_file, dropped)


def _from_export(src: Path, out: Path, method, pretrain_dataset) -> dict[str, Any]:
    weights = export_weights_file(src)
    meta = export_metadata(weights)
    name, kwargs = export_build_args(meta, weights)
    backbone = create_timm_backbone(weights)
    sidecar = heads_path(weights)
    heads = load_file(str(sidecar)) if sidecar.is_file() else None
    heads_meta = {k: v for k, v in heads_metadata(weights).items() if k == "config"} if heads is not None else {}
    stated = {"method": meta.get("method"), "pretrain_dataset": meta.get("pretrain_dataset"), "step": meta.get("step")}
    carried = {k: meta[k] for k in ("preset", "run_config", "source_args") if meta.get(k)}
    new_meta = {**_labels(stated, method, pretrain_dataset, src), **carried,
                "source_format": meta.get("source_format") or EXPORT_FORMAT}
    backbone_file, heads_file = write_export(out, backbone, name=name, kwargs=kwargs, meta=new_meta, heads=heads,
                                             heads_meta=heads_meta)
    return _summary(EXPORT_FORMAT, new_meta, backbone_file, heads_file, [])


def _quiet_metadata(path: Path) -> dict:
    try:
        return export_metadata(path)
    except SlotMIMError:
        return {}


def _arch_hint(obj: Any) -> Optional[str]:
    args = obj.get("args") if isinstance(obj, dict) else None
    for field in ("arch", "model"):
        value = getattr(args, field, None) if not isinstance(args, dict) else args.get(field)
        if isinstance(value, str):
            return value
    return None


def _prefix_list(keys: list[str]) -> list[str]:
    counts: dict[str, int] = {}
    for key in keys:
        head = key.split(".", 1)[0]
        counts[head] = counts.get(head, 0) + 1
    return [f"{head}.* ({n})" if n > 1 else head for head, n in counts.items()]


def _summary(fmt: str, meta: dict, backbone: Path, heads: Optional[Path], dropped: list[str]) -> dict[str, Any]:
    num_prototypes = None
    if heads is not None:
        num_prototypes = int(export_metadata(backbone).get("num_prototypes") or 0)
    return {"format": fmt, "format_name": FORMAT_NAMES.get(fmt, fmt), "method": meta.get("method") or "",
            "step": meta.get("step"), "pretrain_dataset": meta.get("pretrain_dataset") or "",
            "backbone": backbone, "heads": heads, "num_prototypes": num_prototypes, "dropped": dropped,
            "folder": backbone.parent if backbone.name == "model.safetensors" else None}
