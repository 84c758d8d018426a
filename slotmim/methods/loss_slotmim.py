"""SlotMIM losses (Sec. 4.2) as small, separately tested functions.

Notation: B images, N patches per image, C prototypes, D feature dim. "Scores" are cosine
similarities between projected patch features and prototypes, before any temperature.

- `teacher_assignments` / `sinkhorn_knopp`: the teacher's soft targets q (centering or SK).
- `within_view_loss`: iBOT's MIM loss, masked student patches predict the teacher's q of the same patch.
- `cross_view_loss`: cross-entropy between ROI-aligned teacher q of one view and student p of the other.
- `attentive_pool`: slots = prototype-weighted averages of patch features (prototypes as queries).
- `slot_contrastive_loss`: InfoNCE on slots, the same prototype in the other view as positive.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F

from slotmim.layers import full_precision


def _dist_on() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def teacher_assignments(scores: torch.Tensor, center: torch.Tensor, temp: float) -> torch.Tensor:
    """DINO centering + sharpening: softmax((scores - center) / temp) over the last (prototype) axis."""
    with full_precision(scores.device):
        return F.softmax((scores.float() - center) / temp, dim=-1)


@torch.no_grad()
def sinkhorn_knopp(scores: torch.Tensor, temp: float, n_iters: int = 3,
                   weights: torch.Tensor | None = None) -> torch.Tensor:
    """Sinkhorn-Knopp targets (SwAV; DINOv2's form) for scores [M, C], balanced over all ranks' samples.

    `weights` [M] (0/1) restricts the balancing to a subset of the rows (e.g. a view's masked patches)
    without indexing them out, so the shapes stay static; rows of weight 0 come back as zeros.
    Returns [M, C]; rows of weight 1 sum to 1. With cosine scores (<= 1) exp(scores / temp) cannot
    overflow in fp32 for temp >= 0.012, so no max-subtraction (which would need a cross-rank max) is needed.
    """
    with full_precision(scores.device):
        return _sinkhorn_knopp(scores.float(), temp, n_iters, weights)


def _sinkhorn_knopp(scores: torch.Tensor, temp: float, n_iters: int, weights: torch.Tensor | None) -> torch.Tensor:
    q = torch.exp(scores / temp).t()  # C x M
    if weights is not None:
        q = q * weights.float().unsqueeze(0)
        num_samples = weights.float().sum()
    else:
        num_samples = q.new_full((), q.shape[1])  # no host-to-device copy
    num_prototypes = q.shape[0]
    total = q.sum()
    if _dist_on():
        dist.all_reduce(num_samples)
        dist.all_reduce(total)
    q /= total
    for _ in range(n_iters):
        row_sums = q.sum(dim=1, keepdim=True)
        if _dist_on():
            dist.all_reduce(row_sums)
        q /= row_sums
        q /= num_prototypes
        q /= q.sum(dim=0, keepdim=True).clamp(min=torch.finfo(torch.float32).tiny)
        q /= num_samples
    q *= num_samples
    return q.t()


def within_view_loss(
    student_scores: torch.Tensor, teacher_probs: torch.Tensor, mask: torch.Tensor, student_temp: float,
    mean: str = "batch",
) -> torch.Tensor:
    """The masked-patch loss of one view: cross-entropy of the student's masked patches against the teacher's q.

    student_scores, teacher_probs: [B, N, C]; mask: [B, N] bool (True = masked for the student).
    mean="batch" (the reference code): one mean over all masked patches of the view's batch;
    mean="image" (iBOT): per image over its masked patches, then over images. Either way no
    data-dependent indexing, so nothing waits for the device.
    """
    with full_precision(student_scores.device):
        log_p = F.log_softmax(student_scores.float() / student_temp, dim=-1)
        ce = -(teacher_probs.float() * log_p).sum(dim=-1)  # B x N
        mask = mask.float()
        if mean == "image":
            per_image = (ce * mask).sum(dim=1) / mask.sum(dim=1).clamp(min=1.0)
            return per_image.mean()
        return (ce * mask).sum() / mask.sum().clamp(min=1.0)


def cross_view_loss(student_scores: torch.Tensor, teacher_probs: torch.Tensor, student_temp: float) -> torch.Tensor:
    """Eq. (1): mean over matched (ROI-aligned) cells of -sum_c q_teacher log p_student.

    student_scores, teacher_probs: [..., C] for the same matched cells.
    """
    with full_precision(student_scores.device):
        log_p = F.log_softmax(student_scores.float() / student_temp, dim=-1)
        return -(teacher_probs.float() * log_p).sum(dim=-1).mean()


def attentive_pool(features: torch.Tensor, scores: torch.Tensor, temp: float, eps: float = 1e-6) -> torch.Tensor:
    """Slots [B, C, D]: for each prototype, the attention-weighted mean of patch features.

    The attention is a softmax over *prototypes* (slot-attention style, so prototypes compete for
    patches) at temperature `temp`, then normalised over patches (SlotCon's grouping).
    features: [B, N, D]; scores: [B, N, C].
    """
    with full_precision(scores.device):
        attn = F.softmax(scores.float() / temp, dim=-1) + eps  # B x N x C
        attn = attn / attn.sum(dim=1, keepdim=True)
        return torch.einsum("bnc,bnd->bcd", attn, features.float())


def present_prototypes(scores: torch.Tensor) -> torch.Tensor:
    """[B, C] bool: prototype c is the argmax of at least one patch of the image (Sec. 4.2)."""
    batch, _, num_prototypes = scores.shape
    winners = scores.argmax(dim=-1)  # B x N
    present = torch.zeros(batch, num_prototypes, dtype=torch.bool, device=scores.device)
    present.scatter_(1, winners, True)
    return present


def compact_indices(mask: torch.Tensor, capacity: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The positions of a bool mask's True entries (flattened, in order) in a tensor of fixed length.

    Returns (index [capacity] long, valid [capacity] bool, count [] long). Slots past the count (and
    True entries past the capacity, when there are more) are not valid and point at position 0.
    The shapes do not depend on the data, so nothing waits for the device (unlike `nonzero`).
    """
    flat = mask.flatten()
    rank = torch.cumsum(flat.long(), dim=0) - 1
    target = torch.where(flat & (rank < capacity), rank, torch.full_like(rank, capacity))  # the rest: a spare slot
    index = torch.zeros(capacity + 1, dtype=torch.long, device=flat.device)
    index.scatter_(0, target, torch.arange(flat.numel(), device=flat.device))
    count = flat.sum()
    valid = torch.arange(capacity, device=flat.device) < count
    return torch.where(valid, index[:capacity], 0), valid, count


def slot_pairs(query_present: torch.Tensor, key_present: torch.Tensor, capacity: int):
    """Index the slot pairs of one direction, in static shapes.

    Keys are every present slot of the key view, flattened in (image, prototype) order; queries are
    the slots present in both views. Returns (query_index [capacity] into B*C, valid [capacity],
    positive [capacity]: each query's key among this rank's present keys). A query whose key lies
    past `capacity` (the key list's length) is not valid.
    """
    query_index, valid, _ = compact_indices(query_present & key_present, capacity)
    key_rank = torch.cumsum(key_present.flatten().long(), dim=0) - 1  # position among present keys
    positive = key_rank[query_index]
    return query_index, valid & (positive < capacity), positive


def slot_contrastive_loss(
    queries: torch.Tensor, keys: torch.Tensor, positive: torch.Tensor, temp: float, scale_2tau: bool = False,
    query_valid: torch.Tensor | None = None, key_valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. (2): InfoNCE of predicted student slots against (gathered) teacher slots.

    queries: [Q, D] student slots after the predictor; keys: [K, D] every present teacher slot of the
    other view in the global batch; positive: [Q] index of each query's own slot in `keys`.
    `query_valid` / `key_valid` mark the real rows of padded (fixed-length) lists: invalid keys get a
    logit of the dtype's lowest value (exp() = 0 exactly), invalid queries weight 0. Both sides are
    L2-normalised (cosine logits), in fp32 whatever the autocast dtype. Mean over the valid positive
    pairs (1/K in Eq. 2).
    """
    with full_precision(queries.device):
        logits = F.normalize(queries.float(), dim=-1) @ F.normalize(keys.float(), dim=-1).t() / temp
        if key_valid is not None:
            logits = logits.masked_fill(~key_valid.unsqueeze(0), torch.finfo(logits.dtype).min)
        if query_valid is None:
            query_valid = torch.ones(queries.shape[0], dtype=torch.bool, device=queries.device)
        ce = F.cross_entropy(logits, torch.where(query_valid, positive, 0), reduction="none")
        loss = (ce * query_valid).sum() / query_valid.sum().clamp(min=1)
    return loss * (2 * temp) if scale_2tau else loss
