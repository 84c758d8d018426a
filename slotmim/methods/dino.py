"""DINO (facebookresearch/dino, main_dino.py): self-distillation of the [CLS] token with multi-crop.

Student: ViT (drop-path) + DINOHead on the [CLS] token of every crop (2 global at img_size, 8 local
at 96 px; one backbone pass per crop size; the local crops' position table resampled as DINO's
interpolate_pos_encoding does, or timm's way: `multicrop.pos_interp`). Teacher: EMA copy (no
drop-path) on the 2 global crops.
Loss: `DINOClsLoss` over all (teacher global q, student crop v != q) pairs; centering + sharpening.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from slotmim.config import Config
from slotmim.layers import create_vit, vit_tokens
from slotmim.methods.base import METHODS, Method
from slotmim.methods.heads import DINOHead
from slotmim.methods.loss_dino import DINOClsLoss
from slotmim.multicrop import Crops, MultiCropStream, to_crops


def head_for(cfg: Config, embed_dim: int) -> DINOHead:
    h = cfg.head
    return DINOHead(embed_dim, h.out_dim, h.hidden_dim, h.bottleneck_dim, h.layers, h.norm_last_layer)


class DINONet(nn.Module):
    """Backbone + head: [CLS] logits of a list of same-size crop batches, concatenated in order."""

    def __init__(self, cfg: Config, drop_path_rate: float):
        super().__init__()
        self.backbone = create_vit(cfg.model, drop_path_rate)
        self.head = head_for(cfg, self.backbone.embed_dim)
        self.pos_interp = cfg.multicrop.pos_interp

    def forward(self, globals_: torch.Tensor, locals_: torch.Tensor | None = None) -> torch.Tensor:
        cls = [vit_tokens(self.backbone, globals_, pos_interp=self.pos_interp)[:, 0]]
        if locals_ is not None:
            cls.append(vit_tokens(self.backbone, locals_, pos_interp=self.pos_interp)[:, 0])
        return self.head(torch.cat(cls))


@METHODS.register("dino", description="DINO: [CLS] self-distillation with multi-crop")
class DINO(Method):
    name = "dino"
    stream = MultiCropStream
    metrics = ("teacher_entropy",)

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        self.student = DINONet(cfg, cfg.model.drop_path_rate)
        self.teacher = DINONet(cfg, 0.0)
        self.teacher.load_state_dict(self.student.state_dict())
        self.teacher.requires_grad_(False)
        self.cls_loss = DINOClsLoss(cfg.head.out_dim, cfg.loss.student_temp, cfg.loss.center_momentum)

    def inputs(self, batch, device) -> Crops:
        return to_crops(batch, device)

    def compute_losses(self, crops: Crops, step: int, schedules, student: nn.Module | None = None):
        self.apply_pending()
        student = student if student is not None else self.student
        teacher_temp = schedules.teacher_temp_at(step)
        with torch.no_grad():
            t_logits = self.teacher(crops.globals_)
        s_logits = student(crops.globals_, crops.locals_)
        loss = self.cls_loss(s_logits, t_logits, crops.num_globals + crops.num_locals, crops.num_globals, teacher_temp)
        with torch.no_grad():
            probs = self.cls_loss.targets(t_logits, teacher_temp)
            entropy = -(probs * probs.clamp(min=1e-12).log()).sum(dim=-1).mean()
        return {"loss": loss, "teacher_entropy": entropy, "cls_center": self.cls_loss.batch_center(t_logits)}

    def frozen_parameters(self) -> list[nn.Parameter]:
        return self.student.head.last_layers()

    @torch.no_grad()
    def after_step(self, out, momentum: float, skip: torch.Tensor) -> None:
        super().after_step(out, momentum, skip)
        self.cls_loss.queue_center(out["cls_center"], skip == 0)

    def apply_pending(self) -> None:
        self.cls_loss.apply_pending_center()

    def export_backbone(self) -> nn.Module:
        return self.teacher.backbone
