"""MAE (facebookresearch/mae, models_mae.py + main_pretrain.py): masked autoencoding of pixels.

Encoder: a timm ViT (no drop-path) with MAE's fixed 2-d sin-cos position embedding, run on the
25% of patches that random masking keeps (per-sample shuffle of uniform noise) plus [CLS].
Decoder: a linear to 512-d, mask tokens in the removed places, its own fixed sin-cos embedding,
8 Transformer blocks (16 heads), LayerNorm and a linear to p*p*3 pixels per patch.
Loss: MSE on the removed patches against per-patch normalised pixels (`norm_pix_loss`).
Initialisation as MAE: xavier-uniform linears (patch embedding as a linear), LayerNorm 1/0, [CLS]
and mask token N(0, 0.02). The export is the encoder alone. Views: one RandomResizedCrop
(scale 0.2-1, bicubic) and a flip, no photometric ops.
"""

from __future__ import annotations

from functools import partial

import torch
import torch.nn as nn
from timm.models.vision_transformer import Block

from slotmim.config import Config
from slotmim.layers import create_vit, mae_init_, sincos_pos_embed, xavier_init_
from slotmim.methods.base import METHODS, Method
from slotmim.methods.loss_mae import mae_loss, patchify
from slotmim.multicrop import Crops, MultiCropStream, to_crops


class MaskedAutoencoder(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        m = cfg.mae
        self.encoder = create_vit(cfg.model, 0.0, dynamic_img_size=False)
        mae_init_(self.encoder)
        embed_dim = self.encoder.embed_dim
        self.patch_size = int(self.encoder.patch_embed.patch_size[0])
        grid = int(self.encoder.patch_embed.grid_size[0])
        self.encoder.pos_embed.data.copy_(sincos_pos_embed(embed_dim, grid))
        self.encoder.pos_embed.requires_grad_(False)
        self.decoder_embed = nn.Linear(embed_dim, m.decoder_dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, m.decoder_dim))
        self.decoder_pos_embed = nn.Parameter(sincos_pos_embed(m.decoder_dim, grid), requires_grad=False)
        norm = partial(nn.LayerNorm, eps=1e-6)
        self.decoder_blocks = nn.Sequential(*[
            Block(m.decoder_dim, m.decoder_heads, mlp_ratio=4.0, qkv_bias=True, norm_layer=norm)
            for _ in range(m.decoder_depth)])
        self.decoder_norm = norm(m.decoder_dim)
        self.decoder_pred = nn.Linear(m.decoder_dim, self.patch_size ** 2 * 3)
        for part in (self.decoder_embed, self.decoder_blocks, self.decoder_norm, self.decoder_pred):
            xavier_init_(part)
        nn.init.normal_(self.mask_token, std=0.02)

    def encode(self, images: torch.Tensor, ids_keep: torch.Tensor) -> torch.Tensor:
        enc = self.encoder
        x = enc.patch_embed(images) + enc.pos_embed[:, 1:].to(images.dtype)
        x = torch.gather(x, 1, ids_keep.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
        cls = (enc.cls_token + enc.pos_embed[:, :1]).expand(x.shape[0], -1, -1)
        x = enc.norm_pre(torch.cat([cls.to(x.dtype), x], dim=1))
        return enc.norm(enc.blocks(x))

    def decode(self, latent: torch.Tensor, ids_restore: torch.Tensor) -> torch.Tensor:
        x = self.decoder_embed(latent)
        num_patches = ids_restore.shape[1]
        fill = self.mask_token.to(x.dtype).expand(x.shape[0], num_patches + 1 - x.shape[1], -1)
        patches = torch.cat([x[:, 1:], fill], dim=1)
        patches = torch.gather(patches, 1, ids_restore.unsqueeze(-1).expand(-1, -1, x.shape[-1]))  # unshuffle
        x = torch.cat([x[:, :1], patches], dim=1) + self.decoder_pos_embed.to(x.dtype)
        x = self.decoder_norm(self.decoder_blocks(x))
        return self.decoder_pred(x)[:, 1:]

    def forward(self, images: torch.Tensor, ids_keep: torch.Tensor, ids_restore: torch.Tensor) -> torch.Tensor:
        """Predicted pixels [B, N, p*p*3] of every patch."""
        return self.decode(self.encode(images, ids_keep), ids_restore)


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


@METHODS.register("mae", description="MAE: masked autoencoder (pixel reconstruction)")
class MAE(Method):
    name = "mae"
    stream = MultiCropStream
    metrics = ()

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        self.student = MaskedAutoencoder(cfg)
        self.teacher = None

    def inputs(self, batch, device) -> Crops:
        return to_crops(batch, device)

    def compute_losses(self, crops: Crops, step: int, schedules, student: nn.Module | None = None):
        student = student if student is not None else self.student
        images = crops.globals_
        num_patches = (images.shape[-1] // self.student.patch_size) ** 2
        ids_keep, ids_restore, mask = random_masking(images.shape[0], num_patches, self.cfg.mae.mask_ratio,
                                                     images.device)
        pred = student(images, ids_keep, ids_restore)
        target = patchify(images, self.student.patch_size)
        return {"loss": mae_loss(pred, target, mask, self.cfg.mae.norm_pix_loss)}

    def export_backbone(self) -> nn.Module:
        return self.student.encoder
