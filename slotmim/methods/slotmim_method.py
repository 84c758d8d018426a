"""SlotMIM (slotmim.model.SlotMIM) behind the common method interface; its state dict is unchanged
(student.*, teacher.*, center), so its checkpoints and `load_teacher` stay as they are."""

from __future__ import annotations

import torch
import torch.nn as nn

from slotmim.loader import TwoViewStream
from slotmim.model import SlotMIM, ema_update


class SlotMIMMethod(SlotMIM):
    name = "slotmim"
    stream = TwoViewStream
    metrics = ("loss_within", "loss_cross", "loss_slot", "slots_per_image",
               "slot_keys_local", "slot_keys_global", "slot_overflow")  # the slot ones: with loss.use_slot
    kbar_metric = "slots_per_image"  # K-bar: its running mean over the epoch

    @property
    def slot_lists(self) -> bool:
        return self.cfg.loss.use_slot

    @classmethod
    def validate(cls, cfg, where: str) -> None:
        """slotmim.config.Config.validate checks the SlotMIM settings itself."""

    def inputs(self, batch, device):
        from slotmim.train import to_views  # the loop module; imported late (it imports the registry)

        return to_views(batch, device)

    def compute_losses(self, views, step: int, schedules, student: nn.Module | None = None):
        return self.losses(views, schedules.teacher_temp_at(step), student=student)

    def frozen_parameters(self) -> list[nn.Parameter]:
        return list(self.student.prototype_layer.parameters())

    @torch.no_grad()
    def after_step(self, out, momentum: float, skip: torch.Tensor) -> None:
        ema_update(self.teacher, self.student, momentum, skip)
        if self.cfg.loss.teacher_assign == "center":
            self.queue_center(out["batch_center"], skip == 0)

    def apply_pending(self) -> None:
        self.apply_pending_center()

    def export_backbone(self) -> nn.Module:
        return self.teacher.backbone

    def export_heads(self) -> dict[str, torch.Tensor]:
        heads = {f"projector.{k}": v for k, v in self.teacher.projector.state_dict().items()}
        heads["prototype_layer.weight"] = self.teacher.prototype_layer.weight.detach()
        return heads


METHOD = SlotMIMMethod
