"""iBOT (bytedance/ibot, main_ibot.py): DINO's [CLS] self-distillation plus masked patch
self-distillation, with multi-crop.

Student: ViT (drop-path, a learned mask token replacing masked patch embeddings) + IBOTHead. The 2
global crops go in masked (blockwise, `slotmim.multicrop.IBOTMasking`); their [CLS] logits and the
logits of all their patches come out (the loss reads the masked ones, mask-weighted as the
reference); the 10 local crops go in unmasked, [CLS] only. Teacher (EMA,
unmasked, no drop-path) on the 2 global crops: [CLS] and all patch logits.
Loss: lambda1 * DINO's [CLS] loss (teacher global q vs student crop v != q) + lambda2 * the masked
patch loss (v == q). [CLS] and patch centers are separate EMAs; the patch temperature ramps from
`ibot.warmup_teacher_patch_temp` to `ibot.teacher_patch_temp` on the [CLS] schedule's epochs.

The teacher's head shares its last layer between [CLS] and patches exactly when the student's does
(`head.shared_head`); the reference builds the teacher head shared by default (`shared_head_teacher`),
which is the same for the official shared-head recipe.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn

from slotmim.config import Config
from slotmim.layers import create_vit, vit_tokens
from slotmim.methods.base import METHODS, Method
from slotmim.methods.heads import IBOTHead
from slotmim.methods.loss_dino import DINOClsLoss
from slotmim.methods.loss_ibot import IBOTPatchLoss
from slotmim.multicrop import Crops, MaskedMultiCropStream, to_crops


def patch_dim(cfg: Config) -> int:
    return cfg.head.out_dim if cfg.head.shared_head else cfg.head.patch_out_dim


class IBOTNet(nn.Module):
    def __init__(self, cfg: Config, drop_path_rate: float, mask_token: bool):
        super().__init__()
        h = cfg.head
        self.backbone = create_vit(cfg.model, drop_path_rate)
        self.head = IBOTHead(self.backbone.embed_dim, h.out_dim, patch_dim(cfg), h.shared_head,
                             hidden_dim=h.hidden_dim, bottleneck_dim=h.bottleneck_dim, num_layers=h.layers,
                             norm_last_layer=h.norm_last_layer)
        # iBOT's `masked_embed`, zero-initialised
        self.mask_token = nn.Parameter(torch.zeros(1, self.backbone.embed_dim)) if mask_token else None
        self.pos_interp = cfg.multicrop.pos_interp

    def forward(self, globals_: torch.Tensor, masks: torch.Tensor, locals_: torch.Tensor | None = None):
        """Student: ([CLS] logits of globals then locals [(G+L)B, K], patch logits of the masked
        globals [GB, N, K']; the loss reads the masked ones, as the reference's)."""
        tokens = vit_tokens(self.backbone, globals_, masks, self.mask_token, self.pos_interp)
        cls = [tokens[:, 0]]
        if locals_ is not None:
            cls.append(vit_tokens(self.backbone, locals_, pos_interp=self.pos_interp)[:, 0])
        return self.head(torch.cat(cls)), self.head.forward_patches(tokens[:, self.backbone.num_prefix_tokens:])

    def teacher_forward(self, globals_: torch.Tensor):
        """Teacher: ([CLS] logits [GB, K], patch logits [GB, N, K'])."""
        tokens = vit_tokens(self.backbone, globals_, pos_interp=self.pos_interp)
        return self.head(tokens[:, 0]), self.head.forward_patches(tokens[:, self.backbone.num_prefix_tokens:])


@METHODS.register("ibot", description="iBOT: [CLS] and masked-patch self-distillation")
class IBOT(Method):
    name = "ibot"
    stream = MaskedMultiCropStream
    metrics = ("loss_cls", "loss_patch", "masked_fraction")

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        self.student = IBOTNet(cfg, cfg.model.drop_path_rate, mask_token=True)
        self.teacher = IBOTNet(cfg, 0.0, mask_token=False)
        student_state = self.student.state_dict()
        self.teacher.load_state_dict({k: student_state[k] for k in self.teacher.state_dict()})
        self.teacher.requires_grad_(False)
        self.cls_loss = DINOClsLoss(cfg.head.out_dim, cfg.loss.student_temp, cfg.loss.center_momentum)
        self.patch_loss = IBOTPatchLoss(patch_dim(cfg), cfg.loss.student_temp, cfg.ibot.center_momentum_patch)

    def inputs(self, batch, device) -> Crops:
        return to_crops(batch, device)

    def compute_losses(self, crops: Crops, step: int, schedules, student: nn.Module | None = None):
        self.apply_pending()
        student = student if student is not None else self.student
        i = self.cfg.ibot
        teacher_temp = schedules.teacher_temp_at(step)
        patch_temp = dataclasses.replace(schedules, teacher_temp_start=i.warmup_teacher_patch_temp,
                                         teacher_temp=i.teacher_patch_temp).teacher_temp_at(step)
        with torch.no_grad():
            t_cls, t_patch = self.teacher.teacher_forward(crops.globals_)
        s_cls, s_patch = student(crops.globals_, crops.masks, crops.locals_)
        masks = crops.masks.flatten(1)
        loss_cls = self.cls_loss(s_cls, t_cls, crops.num_globals + crops.num_locals, crops.num_globals, teacher_temp)
        loss_patch = self.patch_loss(s_patch, t_patch, masks, patch_temp)
        loss = i.lambda1 * loss_cls + i.lambda2 * loss_patch
        return {"loss": loss, "loss_cls": loss_cls.detach(), "loss_patch": loss_patch.detach(),
                "masked_fraction": masks.float().mean(),
                "cls_center": self.cls_loss.batch_center(t_cls), "patch_center": self.patch_loss.batch_center(t_patch)}

    def frozen_parameters(self) -> list[nn.Parameter]:
        return self.student.head.last_layers()

    @torch.no_grad()
    def after_step(self, out, momentum: float, skip: torch.Tensor) -> None:
        super().after_step(out, momentum, skip)
        self.cls_loss.queue_center(out["cls_center"], skip == 0)
        self.patch_loss.queue_center(out["patch_center"], skip == 0)

    def apply_pending(self) -> None:
        self.cls_loss.apply_pending_center()
        self.patch_loss.apply_pending_center()

    def compile_(self) -> None:
        self.student.forward = torch.compile(self.student.forward)
        self.teacher.teacher_forward = torch.compile(self.teacher.teacher_forward)

    def export_backbone(self) -> nn.Module:
        return self.teacher.backbone
