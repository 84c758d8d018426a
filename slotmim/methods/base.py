"""The interface every pre-training method implements (see `slotmim.methods`), and the registry the methods
register themselves in (`METHODS`, the core's `Registry`)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any, ClassVar

import torch
import torch.nn as nn

from slotmim.config import Config
from slotmim.errors import SlotMIMError
from slotmim.layers import ema_update
from slotmim_core.registry import Registry


class Method(nn.Module):
    """A method's student, teacher and loss state, and its hooks into the (method-agnostic) training loop.

    Loop hooks (all optional): `first_batch` before a fresh run's first step; `redo_metric` / `redo_steps`
    for steps skipped on the device and redone at the next log step on their own batches; `peak_metric` /
    `log_step` / `log_fields` at every flush of the logged steps; `train_state` / `load_train_state` for
    state beside the weights that a checkpoint carries (top-level entries) and `--resume` restores.
    """

    name: ClassVar[str] = ""
    stream: ClassVar[type]  # a slotmim.loader.TwoViewStream subclass
    # scalar tensors of `compute_losses` logged (averaged over ranks at log steps); a missing one logs 0
    metrics: ClassVar[tuple[str, ...]] = ()
    kbar_metric: ClassVar[str | None] = None  # a metric whose running epoch mean is logged as K-bar
    # a scalar of `compute_losses` whose maximum over the window's steps and the ranks `log_step` gets
    peak_metric: ClassVar[str | None] = None
    student: nn.Module
    teacher: nn.Module | None

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg

    @property
    def redo_metric(self) -> str | None:
        """A 0/1 metric: 1 where the step was skipped on the device (on every rank) and is to be redone, on
        its own batch (kept until then), after `redo_steps`. None: no step is ever redone."""
        return None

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

    # -- loop hooks
    def first_batch(self, batch: dict[str, torch.Tensor], device: torch.device,
                    autocast: Callable[[], contextlib.AbstractContextManager]) -> None:
        """Called with a fresh run's first batch before its first step (`autocast()`: the step's context)."""

    def redo_steps(self, peak: float, count: int, before_step: int) -> str:
        """Prepare to redo `count` steps flagged by `redo_metric` (`peak`: the window's `peak_metric`); return
        the log line saying so."""
        return f"{count} step(s) before step {before_step} redone"

    def log_step(self, peak: float, at_log_step: bool) -> None:
        """After each flush of logged steps: `peak` is the window's `peak_metric` (0 without one);
        `at_log_step` whether the flush fell on a multiple of train.log_every."""

    def log_fields(self) -> dict[str, Any]:
        """Fields added to every logged record (after the metrics)."""
        return {}

    def hidden_metrics(self) -> tuple[str, ...]:
        """Metrics left out of the logged records (those of a switched-off loss)."""
        return ()

    def train_state(self) -> dict[str, Any]:
        """State beside the weights (host numbers), written as top-level checkpoint entries."""
        return {}

    def load_train_state(self, ckpt: dict[str, Any]) -> None:
        """Restore `train_state` from a checkpoint (entries it lacks keep their defaults)."""

    # -- export
    def export_backbone(self) -> nn.Module:
        """The timm VisionTransformer evaluated and exported (teacher, or MAE's encoder)."""
        raise NotImplementedError

    def export_heads(self) -> dict[str, torch.Tensor] | None:
        """Extra tensors written beside the export (SlotMIM's projector and prototypes), or None."""
        return None


# Every method registers its class here (`@METHODS.register(name)`); `slotmim.methods` imports them all.
METHODS: Registry[type[Method]] = Registry("method", error=SlotMIMError)

