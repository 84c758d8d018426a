"""Loading a SlotMIM teacher for evaluation, from any file that holds one.

API for evaluation code (stable):

    from slotmim.teacher import load_teacher
    teacher = load_teacher(path, map_location="cpu")   # a training checkpoint (.pt), a CVMI-Lab SlotMIM
                                                        # checkpoint, or an export (folder, or .safetensors
                                                        # + its .heads.safetensors)
    teacher.backbone            # timm VisionTransformer; backbone.forward_features(x) -> [B, 1+N, E]
                                # normed tokens incl. CLS
    teacher.projector           # patch tokens [.., E] -> [.., 256]
    teacher.prototypes          # [C, 256] tensor, L2-normalised
    teacher.patch_size, teacher.embed_dim, teacher.num_prototypes
    teacher.prototype_scores(images)  # [B, C, H/ps, W/ps] cosine scores (before any temperature)

Images are float tensors normalised with the ImageNet mean/std (`slotmim.layers.IMAGENET_MEAN/STD`).
The returned module is in eval mode with requires_grad off. Any method's backbone: `slotmim.checkpoint.load_backbone`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from slotmim.checkpoint import CHECKPOINT_FORMAT, check_checkpoint, config_digest
from slotmim.config import Config
from slotmim.errors import SlotMIMError
from slotmim.export import (
    EXPORT_FORMAT,
    create_timm_backbone,
    export_int,
    export_weights_file,
    heads_path,
    safetensors_metadata,
    safetensors_tensors,
)
from slotmim.methods import check_fits
from slotmim.methods.slotmim import Prototypes, SlotMIMTeacher, build_teacher
from slotmim.reference import is_reference_checkpoint, projector_from_state, reference_teacher
from slotmim.safeload import first_line, key_prefixes, load_strict, load_weights_only
from slotmim_core.errors import path_kind, require_file

# Layouts a SlotMIM loader recognises, named in the error for a file that matches none of them.
KNOWN_LAYOUTS = (
    "slotmim-train checkpoint (format='slotmim-train-checkpoint', config, model: student.*/teacher.*)",
    "CVMI-Lab SlotMIM ckpt_epoch_*.pth / current.pth (args, model: encoder_k.*, projector_k.mlp.*, "
    "grouping_k.prototypes_patch.weight)",
    "slotmim export (a folder with config.json + model.safetensors, or a .safetensors file with timm_model "
    "metadata)",
)


def not_a_known_layout(path: Path | str, obj: Any, what: str = "checkpoint") -> SlotMIMError:
    return SlotMIMError(f"{what} {path} matches no known layout: it holds {key_prefixes(obj)}; known layouts: "
                        + "; ".join(KNOWN_LAYOUTS))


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
        raise SlotMIMError(f"{where}: its teacher weights do not fit its own config ({first_line(exc)}); "
                           "the file is damaged or was edited") from None
    return teacher


def _teacher_from_export(path: Path, map_location: str | torch.device) -> SlotMIMTeacher:
    sidecar = heads_path(path)
    if path_kind(sidecar) == "does not exist":
        raise SlotMIMError(f"{sidecar} is missing: load_teacher needs the heads file written next to "
                           f"{path.name} by `slotmim-train export`")
    require_file(sidecar, "heads file", "write it again with `slotmim-train export`", SlotMIMError)
    heads_meta = safetensors_metadata(sidecar, "heads file")
    pairs = (heads_meta.get("pair"), safetensors_metadata(path, "exported backbone").get("pair"))
    if any(pairs) and pairs[0] != pairs[1]:
        raise SlotMIMError(f"heads file {sidecar} does not belong to {path.name}: they come from different "
                           "exports (one was replaced alone, or an export was interrupted); write the pair again "
                           "with `slotmim-train export`")
    heads = safetensors_tensors(sidecar, "heads file", str(map_location))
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
    load_strict(teacher.backbone, safetensors_tensors(path, "exported backbone", str(map_location)), path)
    if "prototype_layer.weight" not in heads:
        raise SlotMIMError(f"heads file {sidecar} lacks prototype_layer.weight; "
                           "write it again with `slotmim-train export`")
    projector = {k[len("projector."):]: v for k, v in heads.items() if k.startswith("projector.")}
    load_strict(teacher.projector, projector, sidecar)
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
        meta = safetensors_metadata(path, "exported backbone")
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
