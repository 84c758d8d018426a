"""timm ViT helpers shared by the methods: building the backbone, token forward with a mask token,
MAE's random masking and its fixed 2-d sin-cos position embedding."""

from __future__ import annotations

import math

import timm
import torch
import torch.nn as nn
import torch.nn.functional as F

from slotmim.config import ModelConfig
from slotmim.model import sincos_pos_embed as model_sincos
from slotmim.model import timm_kwargs


def create_vit(cfg: ModelConfig, drop_path_rate: float = 0.0, dynamic_img_size: bool = True) -> nn.Module:
    """A timm VisionTransformer without classifier. `dynamic_img_size` lets it take 96 px local crops
    (position embeddings resampled, see `add_pos_embed`); the state dict is the same either way, so exports
    load into the plain `timm.create_model(arch, **timm_kwargs)`."""
    model = timm.create_model(cfg.arch, pretrained=False, num_classes=0, drop_path_rate=drop_path_rate,
                              dynamic_img_size=dynamic_img_size, **timm_kwargs(cfg))
    if not hasattr(model, "patch_embed") or not hasattr(model, "blocks"):
        raise ValueError(f"{cfg.arch} is not a timm VisionTransformer")
    return model


POS_INTERPS = ("dino", "timm")


def dino_pos_embed(pos_embed: torch.Tensor, grid_h: int, grid_w: int, num_prefix: int = 1) -> torch.Tensor:
    """DINO's (and iBOT's) `interpolate_pos_encoding` for a grid_h x grid_w patch grid: the patch table
    resized bicubically by the scale factor (grid + 0.1) / old grid (the +0.1 keeps the floor of the
    output size at `grid`), align_corners False, no antialias; the prefix rows as they are. The table
    itself when the grid is the square one it was made for."""
    num_patches = pos_embed.shape[1] - num_prefix
    side = math.sqrt(num_patches)
    if grid_h * grid_w == num_patches and grid_h == grid_w:
        return pos_embed
    dim = pos_embed.shape[-1]
    table = pos_embed[:, num_prefix:].reshape(1, int(side), int(side), dim).permute(0, 3, 1, 2)
    table = F.interpolate(table, scale_factor=((grid_h + 0.1) / side, (grid_w + 0.1) / side), mode="bicubic")
    if table.shape[-2:] != (grid_h, grid_w):
        raise ValueError(f"position table resized to {tuple(table.shape[-2:])}, not {(grid_h, grid_w)}")
    return torch.cat([pos_embed[:, :num_prefix], table.permute(0, 2, 3, 1).reshape(1, -1, dim)], dim=1)


def add_pos_embed(backbone: nn.Module, x: torch.Tensor, pos_interp: str = "dino") -> torch.Tensor:
    """Prefix tokens and position embeddings of patch embeddings x ([B, gh, gw, E] from a dynamic-size
    timm ViT, or [B, N, E]): timm's `_pos_embed`, except that with `pos_interp="dino"` a grid other than
    the model's gets `dino_pos_embed`'s table (for the [CLS]-embedded tables of DINO's and iBOT's ViTs)."""
    plain = (pos_interp == "timm" or x.ndim != 4 or backbone.pos_embed is None or backbone.no_embed_class
             or backbone.reg_token is not None or backbone.cls_token is None)
    if plain:
        return backbone._pos_embed(x)
    batch, grid_h, grid_w, dim = x.shape
    pos = dino_pos_embed(backbone.pos_embed, grid_h, grid_w, backbone.num_prefix_tokens)
    x = torch.cat([backbone.cls_token.expand(batch, -1, -1), x.reshape(batch, grid_h * grid_w, dim)], dim=1)
    return backbone.pos_drop(x + pos)


def vit_tokens(backbone: nn.Module, images: torch.Tensor, mask: torch.Tensor | None = None,
               mask_token: torch.Tensor | None = None, pos_interp: str = "dino") -> torch.Tensor:
    """All output tokens [B, prefix + N, E] after the final norm; patches where `mask` [B, gh, gw] is
    True get `mask_token` [1, E] instead of their embedding (iBOT's masked image modelling). Crops off
    the model's grid get position embeddings resampled as `pos_interp` says (`add_pos_embed`)."""
    x = backbone.patch_embed(images)  # B x gh x gw x E (dynamic size) or B x N x E
    if mask is not None:
        m = mask.view(*x.shape[:-1], 1) if x.ndim == 4 else mask.flatten(1).unsqueeze(-1)
        x = torch.where(m, mask_token.to(x.dtype), x)
    x = add_pos_embed(backbone, x, pos_interp)
    x = backbone.patch_drop(x)
    x = backbone.norm_pre(x)
    x = backbone.blocks(x)
    return backbone.norm(x)


def sincos_pos_embed(dim: int, grid: int, cls_token: bool = True) -> torch.Tensor:
    """MAE's fixed 2-d sin-cos embedding [1, (1) + grid^2, dim] (`slotmim.model.sincos_pos_embed`, the
    column in the first half of the channels, the row in the second) with a zero row for [CLS]."""
    codes = model_sincos(dim, grid, grid)
    if cls_token:
        codes = torch.cat([codes.new_zeros(1, dim), codes])
    return codes.unsqueeze(0)


def random_masking(batch: int, num_patches: int, mask_ratio: float, device: torch.device,
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """MAE's per-sample random masking by sorting uniform noise.

    Returns (ids_keep [B, n_keep], ids_restore [B, N], mask [B, N] float with 1 = removed), where
    n_keep = int(N * (1 - mask_ratio)).
    """
    keep = int(num_patches * (1 - mask_ratio))
    noise = torch.rand(batch, num_patches, device=device, generator=generator)
    ids_shuffle = torch.argsort(noise, dim=1)
    ids_restore = torch.argsort(ids_shuffle, dim=1)
    mask = torch.ones(batch, num_patches, device=device)
    mask[:, :keep] = 0
    mask = torch.gather(mask, 1, ids_restore)
    return ids_shuffle[:, :keep], ids_restore, mask
