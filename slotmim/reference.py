"""The CVMI-Lab SlotMIM reference's checkpoints (ckpt_epoch_*.pth, current.pth): recognising one, and its EMA
teacher (encoder_k, projector_k and grouping_k prototypes) with the plain timm ViT its tensors describe."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path
from typing import Any

import timm
import torch

from slotmim.errors import SlotMIMError
from slotmim.layers import mlp
from slotmim.methods.slotmim import Prototypes, SlotMIMTeacher
from slotmim.safeload import first_line, key_prefixes, load_strict

REFERENCE_FORMAT = "cvmi-lab-slotmim"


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
        raise SlotMIMError(f"{where}: its projector tensors do not form one MLP ({first_line(exc)}); "
                           "the file is damaged or was edited") from None
    return head


def _create_vit(name: str, kwargs: dict, where: str) -> torch.nn.Module:
    try:
        return timm.create_model(name, pretrained=False, num_classes=0, **kwargs)
    except Exception as exc:  # an unknown name or arguments the family does not take
        raise SlotMIMError(f"{where}: timm cannot build {name} with {kwargs} ({type(exc).__name__}: "
                           f"{first_line(exc)})") from None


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
    load_strict(backbone, backbone_state, Path(where))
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
