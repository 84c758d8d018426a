"""iBOT's masked patch self-distillation loss (main_ibot.iBOTLoss, the `v == q` term).

For each global crop the student sees a blockwise-masked version and predicts, at every masked patch,
the teacher's centred and sharpened distribution of the same patch of the unmasked crop. Per image:
the mean cross-entropy over its masked patches (0 for an image without masked patches); then the mean
over images and global crops. As the reference, on every patch weighted by the mask (static shapes:
nothing waits for the device). The patch center is its own EMA of the teacher's patch outputs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from slotmim.layers import QueuedCenter, full_precision


def masked_patch_loss(student_logits: torch.Tensor, teacher_probs: torch.Tensor, masks: torch.Tensor,
                      student_temp: float) -> torch.Tensor:
    """student_logits and teacher_probs [I, N, K] at every patch of the I = crops x images, masks [I, N]
    bool. Returns the mean over the I of each one's mean over its masked patches."""
    with full_precision(student_logits.device):
        log_p = F.log_softmax(student_logits.float() / student_temp, dim=-1)
        ce = -(teacher_probs.float() * log_p).sum(dim=-1)  # I x N
        weights = masks.float()
        return ((ce * weights).sum(dim=1) / weights.sum(dim=1).clamp(min=1.0)).mean()


class IBOTPatchLoss(QueuedCenter):
    def __init__(self, patch_out_dim: int, student_temp: float = 0.1, center_momentum: float = 0.9):
        super().__init__()
        self.student_temp = student_temp
        self.center_momentum = center_momentum
        self.register_buffer("center", torch.zeros(1, 1, patch_out_dim))

    def forward(self, student_patch_logits: torch.Tensor, teacher_patch_logits: torch.Tensor, masks: torch.Tensor,
                teacher_temp: float) -> torch.Tensor:
        """student_patch_logits and teacher_patch_logits [I, N, K]; masks [I, N] bool."""
        with full_precision(teacher_patch_logits.device):
            probs = F.softmax((teacher_patch_logits.float() - self.center) / teacher_temp, dim=-1).detach()
        return masked_patch_loss(student_patch_logits, probs, masks, self.student_temp)

    @torch.no_grad()
    def batch_center(self, teacher_patch_logits: torch.Tensor) -> torch.Tensor:
        """Mean over this rank's images and patches: [1, 1, K] (`queue_center` averages it over the ranks)."""
        return teacher_patch_logits.mean(dim=(0, 1), dtype=torch.float32).view(1, 1, -1)
