"""Weight files in the released formats of the original repositories, built with their save dictionaries' keys and
shapes (read from the public code; nothing of it is vendored): the CVMI-Lab SlotMIM reference, DINO, iBOT, MAE.

* CVMI-Lab SlotMIM ``main_pretrain_mim.py`` ``save_checkpoint``: ``{"args": argparse.Namespace, "model":
  SlotMIM.state_dict() with "module."/"_orig_mod." stripped, "optimizer", "epoch"[, "scaler"]}`` as
  ``ckpt_epoch_<E>.pth``. ``SlotMIM`` holds ``encoder_q``/``encoder_k`` (``models/vision_transformer.py``: a timm
  VisionTransformer with ``mask_token`` (1, D) and its ``head`` deleted), ``projector_q``/``projector_k``
  (``DINOHead``: ``mlp`` = Linear(D, hidden), GELU, Linear(hidden, hidden), GELU, Linear(hidden, 256)),
  ``grouping_q``/``grouping_k`` (``SemanticGrouping.prototypes_patch`` = nn.Embedding(C, 256)),
  ``predictor_slot`` (DINOHead, 2 layers) and the ``center`` buffer (1, C).
* DINO / iBOT ``main_dino.py`` / ``main_ibot.py``: ``{"student", "teacher", "optimizer", "epoch", "args",
  "dino_loss" | "ibot_loss"}``, backbone keys under ``backbone.``, heads under ``head.``.
* MAE ``util/misc.py`` ``save_model``: ``{"model", "optimizer", "epoch", "scaler", "args"}`` with the encoder's
  timm keys beside ``decoder_*`` / ``mask_token``; ``args.model = "mae_vit_base_patch16"``.
"""

from __future__ import annotations

import argparse
import pathlib

import timm
import torch
import torch.nn as nn


def _dino_head_mlp(in_dim: int, hidden: int, out: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = [nn.Linear(in_dim, hidden), nn.GELU()]
    for _ in range(layers - 2):
        mods += [nn.Linear(hidden, hidden), nn.GELU()]
    mods.append(nn.Linear(hidden, out))
    return nn.Sequential(*mods)


def vit(arch: str = "vit_tiny_patch16_224", seed: int = 0, **kwargs) -> nn.Module:
    torch.manual_seed(seed)
    return timm.create_model(arch, pretrained=False, num_classes=0, **kwargs)


def cvmi_slotmim(path: pathlib.Path, *, arch: str = "vit_tiny_patch16", img_size: int = 64, depth: int = 2,
                 hidden: int = 64, out_dim: int = 32, num_prototypes: int = 16, epoch: int = 800,
                 seed: int = 0) -> pathlib.Path:
    """A ckpt_epoch_*.pth of the CVMI-Lab reference (student and teacher differ, as after training)."""
    timm_name = arch + "_224"
    q, k = vit(timm_name, seed, img_size=img_size, depth=depth), vit(timm_name, seed + 1, img_size=img_size,
                                                                      depth=depth)
    dim = q.embed_dim
    torch.manual_seed(seed + 2)
    model: dict[str, torch.Tensor] = {}
    for name, net in (("encoder_q", q), ("encoder_k", k)):
        model.update({f"{name}.{key}": v for key, v in net.state_dict().items()})
        model[f"{name}.mask_token"] = torch.zeros(1, dim)
    for name in ("projector_q", "projector_k"):
        head = _dino_head_mlp(dim, hidden, out_dim, 3)
        model.update({f"{name}.mlp.{key}": v for key, v in head.state_dict().items()})
    for name in ("grouping_q", "grouping_k"):
        model[f"{name}.prototypes_patch.weight"] = torch.randn(num_prototypes, out_dim)
    model.update({f"predictor_slot.mlp.{key}": v for key, v in
                  _dino_head_mlp(out_dim, hidden, out_dim, 2).state_dict().items()})
    model["center"] = torch.zeros(1, num_prototypes)
    args = argparse.Namespace(arch=arch, dataset="ImgList", data_dir="datasets/imglists/cocoplus.txt",
                              image_size=img_size, dim_hidden=hidden, dim_out=out_dim, num_prototypes=num_prototypes,
                              epochs=epoch, output_dir=pathlib.PosixPath("output/slotmim_cocoplus"))
    torch.save({"args": args, "model": model, "optimizer": {"state": {}, "param_groups": []}, "epoch": epoch}, path)
    return path


def dino_like(path: pathlib.Path, backbone: nn.Module, method: str = "dino", epoch: int = 100) -> pathlib.Path:
    head = {"head.mlp.0.weight": torch.zeros(8, backbone.embed_dim), "head.last_layer.weight_g": torch.ones(16, 1)}
    teacher = {**{f"backbone.{key}": v for key, v in backbone.state_dict().items()}, **head}
    student = {f"module.{key}": v + 1 for key, v in teacher.items()}
    fields = dict(arch="vit_tiny", patch_size=16, local_crops_number=8)
    if method == "ibot":
        fields.update(pred_ratio=[0.0, 0.3], pred_shape="block", lambda1=1.0)
    payload = {"student": student, "teacher": teacher, "optimizer": {}, "epoch": epoch,
               "args": argparse.Namespace(**fields), f"{method}_loss": {"center": torch.zeros(1, 16)}}
    torch.save(payload, path)
    return path


def mae_like(path: pathlib.Path, backbone: nn.Module, epoch: int = 799) -> pathlib.Path:
    model = {**backbone.state_dict(), "mask_token": torch.zeros(1, 1, 32), "decoder_embed.weight": torch.zeros(32, 192)}
    torch.save({"model": model, "optimizer": {}, "epoch": epoch, "scaler": {},
                "args": argparse.Namespace(model="mae_vit_tiny_patch16", mask_ratio=0.75, norm_pix_loss=True)}, path)
    return path
