"""The interface every pre-training method implements (see `slotmim.methods`)."""

from __future__ import annotations

from typing import Any, ClassVar

import torch
import torch.nn as nn

from slotmim.config import Config
from slotmim.errors import SlotMIMError
from slotmim.model import ema_update


class Method(nn.Module):
    name: ClassVar[str] = ""
    stream: ClassVar[type]  # a slotmim.loader.TwoViewStream subclass
    # scalar tensors of `compute_losses` logged (averaged over ranks at log steps); a missing one logs 0
    metrics: ClassVar[tuple[str, ...]] = ()
    kbar_metric: ClassVar[str | None] = None  # a metric whose running epoch mean is logged as K-bar
    slot_lists: ClassVar[bool] = False  # SlotMIM's fixed-capacity slot lists (sized at log steps)
    slot_capacity: int = 0
    student: nn.Module
    teacher: nn.Module | None

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg

    @classmethod
    def validate(cls, cfg: Config, where: str) -> None:
        """Raise SlotMIMError for settings the method cannot run with."""

    def train(self, mode: bool = True):
        super().train(mode)
        if self.teacher is not None:
            self.teacher.eval()
        return self

    def inputs(self, batch: dict[str, torch.Tensor], device: torch.device) -> Any:
        raise NotImplementedError

    def compute_losses(self, inputs: Any, step: int, schedules,
                       student: nn.Module | None = None) -> dict[str, torch.Tensor]:
        """{"loss": the scalar to minimise, **{name: detached scalar for name in metrics}}; `student` is
        the (DDP-wrapped) module to run the student through. Nothing here may wait for the device
        (no .item(), no data-dependent shapes): the loop is sync-free (see slotmim.train)."""
        raise NotImplementedError

    def frozen_parameters(self) -> list[nn.Parameter]:
        """Parameters whose gradients are dropped while `schedules.prototypes_frozen(step)`."""
        return []

    @torch.no_grad()
    def after_step(self, out: dict[str, torch.Tensor], momentum: float, skip: torch.Tensor) -> None:
        """After the optimiser step: the EMA teacher update and any centering state, decided on the
        device; `skip` (0-d, 1 for a skipped step) leaves them as they are."""
        if self.teacher is not None:
            ema_update(self.teacher, self.student, momentum, skip)

    def apply_pending(self) -> None:
        """Apply state queued by the last `after_step` (centers being reduced over the ranks)."""

    def compile_(self) -> None:
        """torch.compile the student's and the teacher's forward."""
        self.student.forward = torch.compile(self.student.forward)
        if self.teacher is not None:
            self.teacher.forward = torch.compile(self.teacher.forward)

    def adapt_slot_capacity(self, most_keys: float) -> bool:
        return False

    def export_backbone(self) -> nn.Module:
        """The timm VisionTransformer evaluated and exported (teacher, or MAE's encoder)."""
        raise NotImplementedError

    def export_heads(self) -> dict[str, torch.Tensor] | None:
        """Extra tensors written beside the export (SlotMIM's projector and prototypes), or None."""
        return None


def check_vit_grid(cfg: Config, where: str, size: int, name: str) -> None:
    from slotmim.loader import _arch_patch_size

    patch = cfg.model.patch_size or _arch_patch_size(cfg.model.arch)
    if size % patch:
        raise SlotMIMError(f"{where}: {name} {size} is not a multiple of the patch size {patch}")
