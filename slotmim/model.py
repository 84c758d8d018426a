"""Student, teacher and the SlotMIM wiring (Sec. 4.2, Fig. 5).

- `SlotMIMStudent`: timm ViT with a learnable mask token and drop-path, projector g, prototypes,
  and (when the slot loss is on) the predictor h applied to the student's slots. Initialised as the
  reference code does: MAE's xavier linears, a 2-D sin-cos `pos_embed` (then learnt), a zero mask token.
- `SlotMIMTeacher`: the EMA copy of backbone, projector and prototypes; no masking, no drop-path.
  It is also what evaluation loads (`slotmim.teacher.load_teacher`).
- `SlotMIM`: holds both plus the centering state and computes the symmetrised loss of a batch.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import timm
import torch
import torch.nn as nn
import torch.nn.functional as F

from slotmim import distributed
from slotmim.alignment import align_to_overlap
from slotmim.config import Config, ModelConfig
from slotmim.errors import SlotMIMError
from slotmim.losses import (
    attentive_pool,
    compact_indices,
    cross_view_loss,
    full_precision,
    present_prototypes,
    sinkhorn_knopp,
    slot_contrastive_loss,
    slot_pairs,
    teacher_assignments,
    within_view_loss,
)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def timm_kwargs(cfg: ModelConfig) -> dict:
    """The keyword arguments (besides the name) that rebuild the backbone with timm.create_model."""
    kwargs: dict = {"img_size": cfg.img_size}
    if cfg.patch_size is not None:
        kwargs["patch_size"] = cfg.patch_size
    if cfg.depth is not None:
        kwargs["depth"] = cfg.depth
    return kwargs


def create_backbone(cfg: ModelConfig, drop_path_rate: float = 0.0) -> nn.Module:
    try:
        model = timm.create_model(cfg.arch, pretrained=False, num_classes=0, drop_path_rate=drop_path_rate,
                                  **timm_kwargs(cfg))
    except Exception as exc:  # an unknown name, or a family that takes no img_size/patch_size/depth
        raise SlotMIMError(f"model.arch {cfg.arch!r} does not build with {timm_kwargs(cfg)} "
                           f"({type(exc).__name__}: {exc}); use a timm VisionTransformer, "
                           "e.g. vit_small_patch16_224") from None
    if not hasattr(model, "patch_embed") or not hasattr(model, "blocks"):
        raise SlotMIMError(f"model.arch {cfg.arch!r} is not a timm VisionTransformer (no patch_embed/blocks); "
                           "use e.g. vit_small_patch16_224")
    return model


def sincos_pos_embed(dim: int, grid_h: int, grid_w: int) -> torch.Tensor:
    """[grid_h * grid_w, dim] fixed 2-D sine-cosine position codes (MAE / MoCo v3), row-major over the grid.

    The first half of the channels encodes the column index, the second half the row index; each
    half is [sin(pos * w_k), cos(pos * w_k)] with w_k = 10000^(-k / (dim / 4)), k < dim / 4.
    """
    if dim % 4:
        raise ValueError(f"a 2-D sin-cos position embedding needs a width divisible by 4, got {dim}")
    quarter = dim // 4
    omega = 1.0 / 10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter)
    rows, cols = torch.meshgrid(torch.arange(grid_h, dtype=torch.float64), torch.arange(grid_w, dtype=torch.float64),
                                indexing="ij")

    def encode(pos: torch.Tensor) -> torch.Tensor:
        angles = pos.reshape(-1, 1) * omega
        return torch.cat([angles.sin(), angles.cos()], dim=1)

    return torch.cat([encode(cols), encode(rows)], dim=1).float()


def xavier_init_(net: nn.Module) -> None:
    """MAE's init of linears and norms: xavier-uniform weights, zero biases, LayerNorms at (1, 0)."""
    for module in net.modules():
        if isinstance(module, nn.Linear):
            nn.init.xavier_uniform_(module.weight)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)


def mae_init_(backbone: nn.Module) -> None:
    """MAE-style init (the reference code's): xavier-uniform linears, patch embedding as a linear,
    2-D sin-cos `pos_embed` (zeros for the prefix tokens; it stays learnable)."""
    xavier_init_(backbone)
    weight = backbone.patch_embed.proj.weight
    nn.init.xavier_uniform_(weight.view(weight.shape[0], -1))
    if getattr(backbone, "cls_token", None) is not None:
        nn.init.normal_(backbone.cls_token, std=0.02)
    pos_embed = getattr(backbone, "pos_embed", None)
    if pos_embed is not None:
        grid_h, grid_w = backbone.patch_embed.grid_size
        codes = sincos_pos_embed(pos_embed.shape[-1], grid_h, grid_w)
        with torch.no_grad():
            pos_embed.zero_()
            pos_embed[0, pos_embed.shape[1] - grid_h * grid_w:] = codes


def mlp(in_dim: int, hidden_dim: int, out_dim: int, num_layers: int) -> nn.Sequential:
    """Linear-GELU stack without normalisation (the DINO/iBOT head's MLP part)."""
    layers: list[nn.Module] = []
    dim = in_dim
    for _ in range(num_layers - 1):
        layers += [nn.Linear(dim, hidden_dim), nn.GELU()]
        dim = hidden_dim
    layers.append(nn.Linear(dim, out_dim))
    head = nn.Sequential(*layers)
    for module in head.modules():
        if isinstance(module, nn.Linear):
            nn.init.trunc_normal_(module.weight, std=0.02)
            nn.init.zeros_(module.bias)
    return head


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
    """timm ViT forward_features with masked patch embeddings replaced; returns the normed patch tokens."""
    x = backbone.patch_embed(images)  # B x N x E
    if mask is not None:
        x = torch.where(mask.flatten(1).unsqueeze(-1), mask_token.to(x.dtype), x)
    x = backbone._pos_embed(x)
    x = backbone.patch_drop(x)
    x = backbone.norm_pre(x)
    x = backbone.blocks(x)
    x = backbone.norm(x)
    return x[:, backbone.num_prefix_tokens:]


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
        self.backbone = create_backbone(m, drop_path_rate=m.drop_path_rate)
        mae_init_(self.backbone)
        embed_dim = self.backbone.embed_dim
        # zeros, as the reference
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim)) if cfg.mask.enabled else None
        self.projector = mlp(embed_dim, m.projector_hidden_dim, m.out_dim, m.projector_layers)
        self.prototype_layer = Prototypes(m.num_prototypes, m.out_dim)
        self.predictor = mlp(m.out_dim, m.predictor_hidden_dim, m.out_dim, 2) if cfg.loss.use_slot else None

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
    backbone = create_backbone(m, 0.0)
    return SlotMIMTeacher(backbone, mlp(backbone.embed_dim, m.projector_hidden_dim, m.out_dim, m.projector_layers),
                          Prototypes(m.num_prototypes, m.out_dim))


# Debugging (and the torchrun test): SLOTMIM_DUMP_SLOT_KEYS=<folder> makes every rank save, at every step,
# its own slot keys and the gathered ones of both views (a host copy per step: not for real runs).
DUMP_SLOT_KEYS = "SLOTMIM_DUMP_SLOT_KEYS"
_dumped_steps: dict[str, int] = {}


def dump_slot_keys(folder: str, local: list, gathered: list) -> None:
    """<folder>/rank<r>-call<n>.pt: {"local": [(keys, valid)] per view, "gathered": [(keys, valid)] per view}."""
    n = _dumped_steps[folder] = _dumped_steps.get(folder, 0) + 1
    Path(folder).mkdir(parents=True, exist_ok=True)
    torch.save({"local": [(k.cpu(), v.cpu()) for k, v in local],
                "gathered": [(k.cpu(), v.cpu()) for k, v, _ in gathered]},
               Path(folder) / f"rank{distributed.rank()}-call{n}.pt")


@torch.no_grad()
def ema_update(teacher: nn.Module, student: nn.Module, momentum: float, skip: torch.Tensor | None = None) -> None:
    """teacher <- momentum * teacher + (1 - momentum) * student, for every teacher parameter.

    `skip` (a 0/1 tensor on the parameters' device): 1 leaves the teacher as it is, decided on the
    device (momentum 1), so that a skipped step needs no host round trip.
    """
    student_params = dict(student.named_parameters())
    t_params = [p for _, p in teacher.named_parameters()]
    s_params = [student_params[name].detach() for name, _ in teacher.named_parameters()]
    if skip is None:
        torch._foreach_mul_(t_params, momentum)
        torch._foreach_add_(t_params, s_params, alpha=1.0 - momentum)
        return
    m = torch.where(skip > 0, 1.0, momentum).to(t_params[0].dtype)
    torch._foreach_mul_(t_params, m)
    torch._foreach_add_(t_params, torch._foreach_mul(s_params, 1.0 - m))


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


class QueuedCenter(nn.Module):
    """An EMA center (a `center` buffer, `center_momentum`), shared by SlotMIM and the DINO/iBOT losses."""

    center: torch.Tensor
    center_momentum: float
    _pending_center: tuple[torch.Tensor, torch.Tensor, Any] | None = None

    @torch.no_grad()
    def queue_center(self, batch_center: torch.Tensor, apply: torch.Tensor) -> None:
        """Start reducing this step's centering statistics over the ranks (asynchronously, as DINOv2's
        iBOT patch loss does); they are applied when the next step starts (`apply_pending_center`, or
        before a checkpoint), which gives the same center as updating at the end of this step. `apply`:
        a bool tensor, False for a skipped step (no center update)."""
        self.apply_pending_center()
        batch_center = batch_center.detach().float().clone()
        work = None
        if distributed.is_on() and distributed.world_size() > 1:
            work = torch.distributed.all_reduce(batch_center, async_op=True)
        self._pending_center = (batch_center, apply, work)

    @torch.no_grad()
    def apply_pending_center(self) -> None:
        """center <- m * center + (1 - m) * (the queued statistics, averaged over ranks), if that step counted."""
        if self._pending_center is None:
            return
        batch_center, apply, work = self._pending_center
        self._pending_center = None
        if work is not None:
            work.wait()  # on NCCL: the stream waits, not the host
            batch_center /= distributed.world_size()
        m = self.center_momentum
        self.center.copy_(torch.where(apply, self.center * m + batch_center * (1 - m), self.center))


class SlotMIM(QueuedCenter):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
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
        self.slot_capacity = max(1, min(cfg.loss.slot_capacity, self.slot_capacity_limit))
        self._pending_center: tuple[torch.Tensor, torch.Tensor, Any] | None = None
        self._dump_slot_keys = os.environ.get(DUMP_SLOT_KEYS)  # read once, not every step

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
        cfg = self.cfg.loss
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
                if self._dump_slot_keys:
                    dump_slot_keys(self._dump_slot_keys, local, keys)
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
            parts["within"] = sum(within_view_loss(s_scores[v], q, masks[v], cfg.student_temp, cfg.within_mean)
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
            parts["cross"] = cross_view_loss(s_aligned[:batch], t_2, cfg.student_temp) + cross_view_loss(
                s_aligned[batch:], t_1, cfg.student_temp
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
        if self.cfg.loss.teacher_assign == "sinkhorn":
            return sinkhorn_knopp(scores, teacher_temp, self.cfg.loss.sinkhorn_iters, weights)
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
