"""DINO's [CLS] self-distillation loss (also iBOT's [CLS] term), with the teacher's centering state.

Teacher targets: softmax((t - center) / tau_t) of each global crop; student: log_softmax(s / tau_s)
of every crop. The loss is the mean, over all (teacher global crop q, student crop v) pairs with
v != q, of the batch mean of -sum_k q_k log p_k (DINO main_dino.DINOLoss). The center is an EMA
(momentum 0.9) of the teacher outputs' mean over the global batch, updated after each step (queued:
`slotmim.layers.QueuedCenter`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from slotmim.layers import QueuedCenter, full_precision


def cross_crop_loss(student_logits: torch.Tensor, teacher_probs: torch.Tensor, num_student_crops: int,
                    num_teacher_crops: int, student_temp: float) -> torch.Tensor:
    """student_logits [V*B, K] and teacher_probs [G*B, K], crop-major (crop 0's B rows first).

    The teacher's crop q is the student's crop q for q < G; those same-crop pairs are skipped.
    """
    with full_precision(student_logits.device):  # the reduction in fp32 too (autocast would run the einsum in bf16)
        log_p = F.log_softmax(student_logits.float() / student_temp, dim=-1).unflatten(0, (num_student_crops, -1))
        q = teacher_probs.float().unflatten(0, (num_teacher_crops, -1))
        batch = q.shape[1]
        # ce[g, v] = mean over the batch of -sum_k q[g] log p[v]
        ce = -torch.einsum("gbk,vbk->gv", q, log_p) / batch
        same = min(num_teacher_crops, num_student_crops)  # the (q, q) pairs, left out (static count: no sync)
        return (ce.sum() - ce.diagonal()[:same].sum()) / (ce.numel() - same)


class DINOClsLoss(QueuedCenter):
    def __init__(self, out_dim: int, student_temp: float = 0.1, center_momentum: float = 0.9):
        super().__init__()
        self.student_temp = student_temp
        self.center_momentum = center_momentum
        self.register_buffer("center", torch.zeros(1, out_dim))

    def targets(self, teacher_logits: torch.Tensor, teacher_temp: float) -> torch.Tensor:
        with full_precision(teacher_logits.device):
            return F.softmax((teacher_logits.float() - self.center) / teacher_temp, dim=-1)

    def forward(self, student_logits: torch.Tensor, teacher_logits: torch.Tensor, num_student_crops: int,
                num_teacher_crops: int, teacher_temp: float) -> torch.Tensor:
        probs = self.targets(teacher_logits, teacher_temp).detach()
        return cross_crop_loss(student_logits, probs, num_student_crops, num_teacher_crops, self.student_temp)

    @torch.no_grad()
    def batch_center(self, teacher_logits: torch.Tensor) -> torch.Tensor:
        """Mean teacher output over this rank's batch: [1, K] (`queue_center` averages it over the ranks)."""
        return teacher_logits.mean(dim=0, keepdim=True, dtype=torch.float32)
