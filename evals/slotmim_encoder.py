"""The ``slotmim:`` encoder kind: SlotMIM teachers (with their prototypes) and any method's training checkpoint,
through slotmim's own loaders (:func:`slotmim.teacher.load_teacher`, :func:`slotmim.checkpoint.load_backbone`,
:mod:`slotmim.export`), as frozen :class:`evals.encoder.Encoder` objects."""

from __future__ import annotations

from pathlib import Path

import timm
import torch
import torch.nn as nn
import torch.nn.functional as F

from evals.encoder import Encoder
from evals.errors import EvalInputError
from evals.weights import (
    file_digest,
    identify_source,
    load_timm_weights,
    load_weights_object,
    read_weights,
    source_info,
    tensor_digest,
)
from slotmim.checkpoint import CHECKPOINT_FORMAT, load_backbone
from slotmim.errors import SlotMIMError
from slotmim.export import export_build_args, export_weights_file, heads_path, is_export_folder, safetensors_metadata
from slotmim.teacher import NoPrototypesError, load_teacher
from slotmim_core.errors import path_kind


class _TeacherPrototypeHead(nn.Module):
    """Adapter around a SlotMIM teacher: normalised images -> B×C×h×w prototype cosine scores."""

    def __init__(self, teacher: nn.Module) -> None:
        super().__init__()
        self.teacher = teacher
        self.num_prototypes = int(teacher.num_prototypes)

    def forward(self, normalized_images: torch.Tensor) -> torch.Tensor:
        return self.teacher.prototype_scores(normalized_images)

    def features_and_scores(self, normalized_images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features, scores = self.teacher.heads(normalized_images)  # B×N×D projected tokens, B×N×C cosines
        batch, _, height, width = normalized_images.shape
        patch = self.teacher.patch_size
        scores = scores.transpose(1, 2).reshape(batch, -1, height // patch, width // patch)
        return F.normalize(features.float(), dim=-1), scores

    def prototypes(self) -> torch.Tensor:
        return F.normalize(self.teacher.prototypes.float(), dim=-1)


def _backbone_arch(backbone: nn.Module) -> str:
    cfg = getattr(backbone, "pretrained_cfg", None) or getattr(backbone, "default_cfg", None) or {}
    return str(cfg.get("architecture") or type(backbone).__name__)


def _rebuild_at_size(backbone: nn.Module, img_size: int, spec: str) -> nn.Module:
    """Same ViT at another input size: position embeddings resampled by timm's checkpoint filter."""
    kwargs = {"img_size": img_size, "patch_size": int(backbone.patch_embed.patch_size[0]),
              "depth": len(backbone.blocks)}
    model = timm.create_model(_backbone_arch(backbone), pretrained=False, num_classes=0, **kwargs)
    load_timm_weights(model, backbone.state_dict(), spec)
    return model.eval()


SLOTMIM_KIND = ("slotmim:<run dir | checkpoint .pt | CVMI-Lab ckpt_epoch_*.pth | export folder or .safetensors> "
                "(prototypes where the file has them)")


def load_slotmim(spec: str, rest: str, *, img_size: int, seed: int) -> Encoder:
    path = Path(rest)
    if not path.exists():
        raise EvalInputError(f"SlotMIM checkpoint {path} does not exist; "
                             "pass a run folder, checkpoint or export of slotmim-train, or a CVMI-Lab checkpoint")
    if path.is_dir() and is_export_folder(path):
        path = export_weights_file(path)
    elif path.is_dir():
        candidates = [path / "checkpoints" / "last.pt", path / "last.pt"]
        found = [c for c in candidates if c.is_file()] or sorted(path.glob("checkpoints/*.pt"))
        if not found:
            raise EvalInputError(f"SlotMIM run folder {path} holds no checkpoints/last.pt (nor an export's "
                                 "config.json + model.safetensors); pass the checkpoint file")
        path = found[0]
    if path.name.endswith(".safetensors"):
        heads = heads_path(path)
        kind = path_kind(heads)
        if kind == "does not exist":
            return _load_slotmim_export(spec, path, img_size=img_size)  # backbone only: no prototypes
        if kind is not None:  # a folder, FIFO or /dev/zero link there is not "no heads": say so
            raise EvalInputError(f"heads file {heads} {kind}; remove it to evaluate the backbone alone, or write "
                                 "the export again with `slotmim-train export`")
    try:
        teacher = load_teacher(path, map_location="cpu")
    except NoPrototypesError:  # MAE / DINO / iBOT: the backbone alone
        return _load_method_checkpoint(spec, path, img_size=img_size)
    except SlotMIMError as exc:
        stated = identify_source(load_weights_object(path)) if "matches no known layout" in str(exc) else {}
        if stated.get("method"):  # a released DINO / iBOT / MAE file: the timm kind reads it
            raise EvalInputError(f"{path} holds a {stated['method']} checkpoint in its repository's own format, "
                                 f"which has no SlotMIM prototypes; evaluate it as timm:<arch>@{path}, or convert "
                                 f"it with `slotmim-eval convert {path} OUT`") from None
        raise  # a user error already: its one line passes through
    backbone = teacher.backbone
    digest = tensor_digest(backbone.state_dict())
    source = getattr(teacher, "source", {})
    info: dict = {"init": "slotmim-export" if path.name.endswith(".safetensors") else "slotmim-checkpoint",
                  **source_info(source)}
    if getattr(teacher, "pretrain_dataset", None):
        info["pretrain_dataset"] = teacher.pretrain_dataset
    trained_size = int(backbone.patch_embed.img_size[0])
    if trained_size != img_size:
        teacher.backbone = backbone = _rebuild_at_size(backbone, img_size, str(path))
        info["trained_img_size"] = trained_size
    return Encoder(
        backbone,
        spec=spec,
        kind="slotmim",
        arch=_backbone_arch(backbone),
        weights=str(path),
        img_size=img_size,
        prototype_head=_TeacherPrototypeHead(teacher),
        info=info,
        weights_digest=digest,
    )


def _load_method_checkpoint(spec: str, path: Path, *, img_size: int) -> Encoder:
    """A slotmim-train checkpoint of MAE, DINO or iBOT: its teacher backbone (MAE: its encoder)."""
    backbone, meta = load_backbone(path)
    digest = tensor_digest(backbone.state_dict())
    info: dict = {"init": "slotmim-checkpoint", "method": meta["method"], "step": meta["step"],
                  "source_format": CHECKPOINT_FORMAT, "run_config": meta["run_config"]}
    if meta.get("pretrain_dataset"):
        info["pretrain_dataset"] = meta["pretrain_dataset"]
    trained_size = int(backbone.patch_embed.img_size[0])
    if trained_size != img_size or getattr(backbone, "dynamic_img_size", False):
        backbone = _rebuild_at_size(backbone, img_size, str(path))
        if trained_size != img_size:
            info["trained_img_size"] = trained_size
    return Encoder(backbone, spec=spec, kind="slotmim", arch=_backbone_arch(backbone), weights=str(path),
                   img_size=img_size, info=info, weights_digest=digest)


def _load_slotmim_export(spec: str, path: Path, *, img_size: int) -> Encoder:
    """An export's backbone without its heads file, built at ``img_size`` from the export's own metadata
    (:func:`slotmim.export.safetensors_metadata`, :func:`slotmim.export.export_build_args`)."""
    metadata = safetensors_metadata(path, "weights file")
    if not metadata.get("timm_model"):
        raise EvalInputError(f"{path} carries no 'timm_model' metadata (not a slotmim-train export); "
                             f"load it as timm:<arch>@{path}")
    arch, kwargs = export_build_args(metadata, path)
    kwargs = {**kwargs, "img_size": img_size}
    try:
        model = timm.create_model(arch, pretrained=False, num_classes=0, **kwargs)
    except Exception as exc:  # an architecture that takes none of these arguments
        raise EvalInputError(f"{path}: its metadata (timm_model={arch!r}) does not build a timm model "
                             f"({type(exc).__name__}: {exc}); export it again") from None
    state, source = read_weights(path)
    info = {"init": "slotmim-export", **source_info(source), **load_timm_weights(model, state, path)}
    return Encoder(model, spec=spec, kind="slotmim", arch=arch, weights=str(path), img_size=img_size, info=info,
                   weights_digest=file_digest(model, state))
