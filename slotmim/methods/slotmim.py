"""SlotMIM (Sec. 4.2, Fig. 5) as a `Method`: student, teacher, the centering state and the symmetrised loss.

- `SlotMIMStudent`: timm ViT with a learnable mask token and drop-path, projector g, prototypes,
  and (when the slot loss is on) the predictor h applied to the student's slots. Initialised as the
  reference code does: MAE's xavier linears, a 2-D sin-cos `pos_embed` (then learnt), a zero mask token.
- `SlotMIMTeacher`: the EMA copy of backbone, projector and prototypes; no masking, no drop-path.
  It is also what evaluation loads (`slotmim.teacher.load_teacher`).
- `SlotMIM`: holds both plus the centering state (state dict student.*, teacher.*, center) and the
  fixed-capacity slot lists' state (`train_state`: slot_capacity, slot_keys_max, slot_overflow_steps),
  which the loop handles through the `Method` hooks only.
The losses are in `loss_slotmim.py`, the cross-view alignment in `alignment.py`; the two-view loader
stream is `slotmim.loader.TwoViewStream` (views: `slotmim.views`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from slotmim import distributed, photometric
from slotmim.config import Config
from slotmim.layers import (
    QueuedCenter,
    create_vit,
    ema_update,
    full_precision,
    mae_init_,
    mlp,
    normalisation,
    vit_tokens,
)
from slotmim.loader import TwoViewStream
from slotmim.methods.alignment import align_to_overlap
from slotmim.methods.base import METHODS, Method
from slotmim.methods.loss_slotmim import (
    attentive_pool,
    compact_indices,
    cross_view_loss,
    present_prototypes,
    sinkhorn_knopp,
    slot_contrastive_loss,
    slot_pairs,
    teacher_assignments,
    within_view_loss,
)


class Prototypes(nn.Module):
    """C learnable vectors; `forward` gives cosine scores of features against them."""

    def __init__(self, num_prototypes: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(num_prototypes, dim))

    def normalized(self) -> torch.Tensor:
        return F.normalize(self.weight, dim=-1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Cosine scores in fp32 whatever the autocast dtype (they are divided by tau_t = 0.04 and argmaxed)."""
        with full_precision(features.device):
            return F.normalize(features.float(), dim=-1) @ self.normalized().t()


def patch_tokens(backbone: nn.Module, images: torch.Tensor, mask: torch.Tensor | None = None,
                 mask_token: torch.Tensor | None = None) -> torch.Tensor:
    """The normed patch tokens of `layers.vit_tokens` (masked patch embeddings replaced), prefix tokens dropped."""
    return vit_tokens(backbone, images, mask, mask_token)[:, backbone.num_prefix_tokens:]


class SlotMIMTeacher(nn.Module):
    """EMA teacher: backbone + projector + prototypes. Inputs are ImageNet-normalised float images."""

    def __init__(self, backbone: nn.Module, projector: nn.Module, prototype_layer: Prototypes):
        super().__init__()
        self.backbone = backbone
        self.projector = projector
        self.prototype_layer = prototype_layer

    @property
    def patch_size(self) -> int:
        return int(self.backbone.patch_embed.patch_size[0])

    @property
    def embed_dim(self) -> int:
        return int(self.backbone.embed_dim)

    @property
    def num_prototypes(self) -> int:
        return int(self.prototype_layer.weight.shape[0])

    @property
    def prototypes(self) -> torch.Tensor:
        """[C, out_dim] L2-normalised prototypes."""
        return self.prototype_layer.normalized()

    def heads(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected patch features [B, N, D] and their prototype scores [B, N, C]."""
        features = self.projector(patch_tokens(self.backbone, images))
        return features, self.prototype_layer(features)

    def prototype_scores(self, images: torch.Tensor) -> torch.Tensor:
        """Cosine scores [B, C, H/ps, W/ps] of projected patch tokens vs prototypes (no temperature)."""
        _, scores = self.heads(images)
        batch, _, height, width = images.shape
        grid_h, grid_w = height // self.patch_size, width // self.patch_size
        return scores.transpose(1, 2).reshape(batch, -1, grid_h, grid_w)


class SlotMIMStudent(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        m = cfg.model
        self.backbone = create_vit(m, m.drop_path_rate, dynamic_img_size=False)
        mae_init_(self.backbone)
        embed_dim = self.backbone.embed_dim
        # zeros, as the reference
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim)) if cfg.mask.enabled else None
        self.projector = mlp(embed_dim, m.projector_hidden_dim, m.out_dim, m.projector_layers)
        self.prototype_layer = Prototypes(m.num_prototypes, m.out_dim)
        self.predictor = mlp(m.out_dim, m.predictor_hidden_dim, m.out_dim, 2) if cfg.slotmim.use_slot else None

    def encode(self, images: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected patch features [B, N, D] and prototype scores [B, N, C] of (masked) images."""
        tokens = patch_tokens(self.backbone, images, mask if self.mask_token is not None else None, self.mask_token)
        features = self.projector(tokens)
        return features, self.prototype_layer(features)

    def forward(self, images: torch.Tensor, mask: torch.Tensor | None = None,
                key_present: torch.Tensor | None = None, pool_temp: float = 0.07,
                capacity: int = 0) -> dict[str, torch.Tensor]:
        """Scores [2B, N, C] of both views (view 1 then view 2).

        With `key_present` ([2B, C]: for each view, the teacher's present prototypes of the *other*
        view) also the slot pairs and the predicted slots: a query slot exists where the student's
        own masked-view argmax picks the prototype (p_theta, Eq. 2) and the other view has its key.
        Per view, `capacity` query rows (static shapes, see `losses.slot_pairs`): `query_index_1/2`
        index the B*C slots of view 1/2, `query_valid_1/2` mark the real ones, `positive_1/2` their
        keys among the other view's present keys on this rank.
        """
        features, scores = self.encode(images, mask)
        out = {"scores": scores}
        if self.predictor is not None and key_present is not None:
            batch = images.shape[0] // 2
            with torch.no_grad():
                query_present = present_prototypes(scores.detach())
                for name, v in (("1", slice(0, batch)), ("2", slice(batch, 2 * batch))):
                    index, valid, positive = slot_pairs(query_present[v], key_present[v], capacity)
                    out[f"query_index_{name}"], out[f"query_valid_{name}"] = index, valid
                    out[f"positive_{name}"] = positive
            slots = attentive_pool(features, scores, pool_temp)  # 2B x C x D
            picked = torch.cat([slots[:batch].flatten(0, 1)[out["query_index_1"]],
                                slots[batch:].flatten(0, 1)[out["query_index_2"]]])
            out["slots"] = self.predictor(picked.to(features.dtype))
        return out


def build_teacher(cfg: Config) -> SlotMIMTeacher:
    """An untrained teacher of the configured shape (to load weights into)."""
    m = cfg.model
    backbone = create_vit(m, 0.0, dynamic_img_size=False)
    return SlotMIMTeacher(backbone, mlp(backbone.embed_dim, m.projector_hidden_dim, m.out_dim, m.projector_layers),
                          Prototypes(m.num_prototypes, m.out_dim))


# Debugging (and the torchrun test): SLOTMIM_DUMP_SLOT_KEYS=<folder> makes every rank save, at every step,
# its own slot keys and the gathered ones of both views (a host copy per step: not for real runs).
DUMP_SLOT_KEYS = "SLOTMIM_DUMP_SLOT_KEYS"


class SlotKeyDump:
    """<folder>/rank<r>-call<n>.pt per call: {"local": [(keys, valid)] per view, "gathered": [(keys, valid)]
    per view}; `n` counts this object's calls (one object per model, made from the environment once)."""

    def __init__(self, folder: str):
        self.folder = Path(folder)
        self.calls = 0

    def __call__(self, local: list, gathered: list) -> None:
        self.calls += 1
        self.folder.mkdir(parents=True, exist_ok=True)
        torch.save({"local": [(k.cpu(), v.cpu()) for k, v in local],
                    "gathered": [(k.cpu(), v.cpu()) for k, v, _ in gathered]},
                   self.folder / f"rank{distributed.rank()}-call{self.calls}.pt")


@dataclass
class Views:
    """One batch of two views as the loader gives it (uint8 images are normalised on the device)."""

    images: torch.Tensor  # 2B x 3 x S x S float, normalised; view 1 then view 2
    masks: torch.Tensor | None  # 2B x gh x gw bool
    crops: torch.Tensor  # 2B x 4 normalised crop boxes in the source image
    flips: torch.Tensor  # 2B bool

    @property
    def batch(self) -> int:
        return self.images.shape[0] // 2


def to_views(batch: dict[str, torch.Tensor], device: torch.device) -> Views:
    """Loader batch -> device tensors: photometric augmentation, then ImageNet normalisation.

    Each (pinned, on CUDA) loader tensor is copied to the device as it is and joined there: a
    host-side join would make a pageable copy, which waits for the device.
    """

    def both(name: str) -> torch.Tensor:
        return torch.cat([batch[f"{name}{view}"].to(device, non_blocking=True) for view in (1, 2)])

    images = both("view").float() / 255
    images = photometric.apply(images, both("photometric"))
    mean, std = normalisation(device)
    images = (images - mean) / std
    masks = both("mask") if "mask1" in batch else None
    return Views(images=images, masks=masks, crops=both("crop"), flips=both("flip"))


@METHODS.register("slotmim", description="SlotMIM: within-view, cross-view and slot losses (the paper's)")
class SlotMIM(QueuedCenter, Method):
    name = "slotmim"
    stream = TwoViewStream
    metrics = ("loss_within", "loss_cross", "loss_slot", "slots_per_image",
               "slot_keys_local", "slot_keys_global", "slot_overflow")  # the slot ones: with slotmim.use_slot
    kbar_metric = "slots_per_image"  # K-bar: its running mean over the epoch
    peak_metric = "slot_keys_max"  # the most keys of one view on one rank: what the slot lists must hold

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        self.student = SlotMIMStudent(cfg)
        self.teacher = build_teacher(cfg)
        student_state = self.student.state_dict()
        self.teacher.load_state_dict({k: student_state[k] for k in self.teacher.state_dict()})
        self.teacher.requires_grad_(False)
        self.register_buffer("center", torch.zeros(cfg.model.num_prototypes))
        grid = cfg.model.img_size // self.teacher.patch_size
        # present prototypes per image can be at most min(C, patches); the slot lists hold `slot_capacity`
        # per image (static shapes), adapted to what was seen at log steps (`adapt_slot_capacity`)
        self.slot_capacity_limit = min(cfg.model.num_prototypes, grid * grid)
        self.slot_capacity = max(1, min(cfg.slotmim.slot_capacity, self.slot_capacity_limit))
        self.slot_keys_max = 0.0  # the most keys of one view on one rank since the last log step
        self.slot_overflow_steps = 0  # steps redone with a larger slot capacity (their first try was skipped)
        self._pending_center: tuple[torch.Tensor, torch.Tensor, Any] | None = None
        folder = os.environ.get(DUMP_SLOT_KEYS)  # read once, not every step
        self._dump_slot_keys = SlotKeyDump(folder) if folder else None

    # -- the Method interface
    @property
    def redo_metric(self) -> str | None:
        """With the slot loss: a step whose present keys overflow the slot lists is skipped and redone."""
        return "slot_overflow" if self.cfg.slotmim.use_slot else None

    def hidden_metrics(self) -> tuple[str, ...]:
        return () if self.cfg.slotmim.use_slot else ("slot_keys_local", "slot_keys_global", "slot_overflow")

    def inputs(self, batch, device) -> Views:
        return to_views(batch, device)

    def compute_losses(self, views: Views, step: int, schedules, student: nn.Module | None = None):
        return self.losses(views, schedules.teacher_temp_at(step), student=student)

    def frozen_parameters(self) -> list[nn.Parameter]:
        return list(self.student.prototype_layer.parameters())

    @torch.no_grad()
    def after_step(self, out, momentum: float, skip: torch.Tensor) -> None:
        ema_update(self.teacher, self.student, momentum, skip)
        if self.cfg.slotmim.teacher_assign == "center":
            self.queue_center(out["batch_center"], skip == 0)

    def apply_pending(self) -> None:
        self.apply_pending_center()

    def export_backbone(self) -> nn.Module:
        return self.teacher.backbone

    def export_heads(self) -> dict[str, torch.Tensor]:
        heads = {f"projector.{k}": v for k, v in self.teacher.projector.state_dict().items()}
        heads["prototype_layer.weight"] = self.teacher.prototype_layer.weight.detach()
        return heads

    @torch.no_grad()
    def first_batch(self, batch: dict[str, torch.Tensor], device: torch.device, autocast) -> None:
        """A fresh run's slot lists, sized for its first batch's observed key count (the teacher's present
        prototypes of each view, the most over the ranks): one host read, once per run."""
        if not self.cfg.slotmim.use_slot:
            return
        views = self.inputs(batch, device)
        with autocast():
            _, scores = self.teacher.heads(views.images)
        present = present_prototypes(scores.float())
        most = torch.stack([present[:views.batch].sum(), present[views.batch:].sum()]).max().float()
        self.adapt_slot_capacity(float(distributed.all_reduce_max(most)))

    def redo_steps(self, peak: float, count: int, before_step: int) -> str:
        """Lists long enough for the window's most keys, before its overflowed steps are redone."""
        self.adapt_slot_capacity(peak)
        self.slot_overflow_steps += count
        return (f"{count} step(s) before step {before_step} had more present slots than the slot lists held; "
                f"redone with {self.slot_capacity} per image")

    def log_fields(self) -> dict[str, Any]:
        return {"slot_capacity": self.slot_capacity} if self.cfg.slotmim.use_slot else {}

    def log_step(self, peak: float, at_log_step: bool) -> None:
        """Slot lists adapted at log steps only (the same on resume) to the most keys seen since the last."""
        if not self.cfg.slotmim.use_slot:
            return
        self.slot_keys_max = max(self.slot_keys_max, peak)
        if at_log_step:
            self.adapt_slot_capacity(self.slot_keys_max)
            self.slot_keys_max = 0.0

    def train_state(self) -> dict[str, Any]:
        return {"slot_capacity": self.slot_capacity, "slot_keys_max": self.slot_keys_max,
                "slot_overflow_steps": self.slot_overflow_steps}

    def load_train_state(self, ckpt: dict[str, Any]) -> None:
        self.slot_capacity = int(ckpt.get("slot_capacity", self.slot_capacity))
        self.slot_keys_max = float(ckpt.get("slot_keys_max", 0.0))
        self.slot_overflow_steps = int(ckpt.get("slot_overflow_steps", 0))

    # -- SlotMIM itself
    def train(self, mode: bool = True):
        super().train(mode)
        self.teacher.eval()
        return self

    def compile_(self) -> None:
        """torch.compile the student's and the teacher's forward (backbone, projector, prototype scores)."""
        self.student.encode = torch.compile(self.student.encode)
        self.teacher.heads = torch.compile(self.teacher.heads)

    def losses(self, views: Views, teacher_temp: float, student: nn.Module | None = None) -> dict[str, torch.Tensor]:
        """The symmetrised loss L(v1~, v2) + L(v2~, v1) of Sec. 4.2 and its parts.

        `student` is the callable to run the student through (its DDP wrapper during training).
        Nothing here waits for the device: shapes are static (the slot lists have fixed capacity) and
        the centering statistics of the previous step are applied first (`queue_center`).
        """
        self.apply_pending_center()
        cfg, student_temp = self.cfg.slotmim, self.cfg.loss.student_temp
        student = student if student is not None else self.student
        batch = views.batch
        grid = views.images.shape[-1] // self.teacher.patch_size
        num_prototypes = self.cfg.model.num_prototypes
        halves = (slice(0, batch), slice(batch, 2 * batch))

        with torch.no_grad():
            t_features, t_scores = self.teacher.heads(views.images)  # 2B x N x D, 2B x N x C
            t_scores = t_scores.float()
            present = present_prototypes(t_scores)  # 2B x C: the keys' side

        key_present, keys, capacity = None, [], batch * self.slot_capacity
        if cfg.use_slot:
            with torch.no_grad():
                t_slots = attentive_pool(t_features, t_scores, teacher_temp)  # 2B x C x D
                local = []
                for v in halves:  # this rank's present keys of each view, padded to `capacity`, then all ranks'
                    index, valid, count = compact_indices(present[v], capacity)
                    local.append((t_slots[v].flatten(0, 1)[index], valid))
                    keys.append((distributed.gather_fixed(local[-1][0]), distributed.gather_fixed(valid), count))
                if self._dump_slot_keys is not None:
                    self._dump_slot_keys(local, keys)
                key_present = torch.cat([present[batch:], present[:batch]])  # view 1's queries meet view 2's keys

        out = student(views.images, views.masks, key_present, teacher_temp, capacity)
        s_scores = out["scores"]
        zero = s_scores.new_zeros((), dtype=torch.float32)
        parts = {"within": zero, "cross": zero, "slot": zero}

        if cfg.use_within:
            masks = views.masks.flatten(1)
            with torch.no_grad():  # targets per view (Sinkhorn-Knopp over that view's masked patches)
                targets = [self._assign(t_scores[v].flatten(0, 1), teacher_temp, masks[v].flatten())
                           .view_as(t_scores[v]) for v in halves]
            parts["within"] = sum(within_view_loss(s_scores[v], q, masks[v], student_temp, cfg.within_mean)
                                  for v, q in zip(halves, targets))
        if cfg.use_cross:
            out_size = cfg.roi_output_size or grid
            s_map = s_scores.float().transpose(1, 2).reshape(2 * batch, num_prototypes, grid, grid)
            t_map = t_scores.transpose(1, 2).reshape(2 * batch, num_prototypes, grid, grid)
            other = torch.cat([views.crops[batch:], views.crops[:batch]])
            s_aligned = align_to_overlap(s_map, views.crops, views.flips, other, out_size).permute(0, 2, 3, 1)
            with torch.no_grad():  # targets per view (Sinkhorn-Knopp over that view's aligned cells)
                t_aligned = align_to_overlap(t_map, views.crops, views.flips, other, out_size).permute(0, 2, 3, 1)
                t_1, t_2 = (self._assign(t_aligned[v].reshape(-1, num_prototypes), teacher_temp).view_as(t_aligned[v])
                            for v in halves)
            # student view 1 against teacher view 2, and the other way round
            parts["cross"] = cross_view_loss(s_aligned[:batch], t_2, student_temp) + cross_view_loss(
                s_aligned[batch:], t_1, student_temp
            )
        stats: dict[str, torch.Tensor] = {}
        if cfg.use_slot:
            queries = out["slots"]
            offset = distributed.rank() * capacity  # this rank's block in the gathered (padded) key lists
            (keys_1, valid_1, count_1), (keys_2, valid_2, count_2) = keys
            parts["slot"] = slot_contrastive_loss(
                queries[:capacity], keys_2, out["positive_1"] + offset, cfg.slot_temp, cfg.slot_scale_2tau,
                out["query_valid_1"], valid_2,
            ) + slot_contrastive_loss(
                queries[capacity:], keys_1, out["positive_2"] + offset, cfg.slot_temp, cfg.slot_scale_2tau,
                out["query_valid_2"], valid_1,
            )
            most = torch.maximum(count_1, count_2)
            stats = {  # how many teacher slots served as keys, here and over all ranks (device tensors)
                "slot_keys_local": present.sum().float(),
                "slot_keys_global": (valid_1.sum() + valid_2.sum()).float(),
                "slot_keys_max": most.float(),  # the most keys of one view on this rank: what the capacity must hold
                "slot_overflow": (most > capacity).float(),  # keys left out of this step's slot loss
            }
        total = (cfg.within_weight * parts["within"] + cfg.cross_weight * parts["cross"]
                 + cfg.slot_weight * parts["slot"])
        return {
            "loss": total,
            "loss_within": parts["within"].detach(),
            "loss_cross": parts["cross"].detach(),
            "loss_slot": parts["slot"].detach(),
            "slots_per_image": present.sum(dim=1).float().mean(),
            "batch_center": t_scores.mean(dim=(0, 1)),  # this rank's; `queue_center` reduces it over ranks
            **stats,
        }

    def _assign(self, scores: torch.Tensor, teacher_temp: float, weights: torch.Tensor | None = None) -> torch.Tensor:
        """Teacher targets for [M, C] scores: centering, or Sinkhorn-Knopp balanced over the rows of weight 1."""
        if self.cfg.slotmim.teacher_assign == "sinkhorn":
            return sinkhorn_knopp(scores, teacher_temp, self.cfg.slotmim.sinkhorn_iters, weights)
        return teacher_assignments(scores, self.center, teacher_temp)

    @property
    def center_momentum(self) -> float:  # QueuedCenter's momentum: the preset's
        return self.cfg.loss.center_momentum

    def adapt_slot_capacity(self, most_keys: float) -> bool:
        """Size the per-image slot capacity for the most keys one view held on one rank since the last
        adaptation (with a margin); grow when needed, shrink when it is over twice the need.
        Returns whether it changed. Called with the same value on every rank (the maximum over ranks)."""
        batch = max(1, self.cfg.train.batch_size // max(1, distributed.world_size()))
        need = min(self.slot_capacity_limit, max(1, math.ceil(1.25 * most_keys / batch) + 1))
        if need > self.slot_capacity or 2 * need < self.slot_capacity:
            self.slot_capacity = need
            return True
        return False
