"""Building blocks shared by the pre-training methods (DINOv2's `layers/`): apart from any one method, so
SlotMIM, MAE, DINO and iBOT import them and none imports another method's module.

- The ViT: `timm_kwargs`, `create_vit` (the one builder), `vit_tokens` (the one token forward, with a mask
  token and DINO's position-table resampling), `dino_pos_embed` / `add_pos_embed`.
- Init and position codes: `sincos_grid` / `sincos_pos_embed` (MAE's fixed 2-d sin-cos), `xavier_init_`,
  `mae_init_`.
- Heads and teachers: `mlp` (Linear-GELU stack), `ema_update`, `QueuedCenter` (an EMA center reduced over
  the ranks asynchronously), `full_precision` (autocast off for the numerically sensitive parts).
- Inputs: `IMAGENET_MEAN` / `IMAGENET_STD` and `normalisation(device)` (made once per device).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import timm
import torch
import torch.nn as nn
import torch.nn.functional as F

from slotmim import distributed
from slotmim.config import ModelConfig
from slotmim.errors import SlotMIMError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@functools.cache
def normalisation(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """ImageNet mean/std [1, 3, 1, 1] on the device, made once (a per-step host-to-device copy would wait on
    the stream)."""
    return (torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1),
            torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1))


def full_precision(device: torch.device) -> torch.autocast:
    """Autocast switched off for `device`'s type: inside, every op runs in its inputs' dtype, so the
    numerically sensitive parts (cosine scores against prototypes / head weights, their softmax and
    centering, the cross-entropies, Sinkhorn) run in fp32 whatever the surrounding autocast dtype,
    once their inputs are cast with `.float()`. Outside autocast it changes nothing."""
    return torch.autocast(device_type=torch.device(device).type, enabled=False)


# ------------------------------------------------------------------------------------------------ the ViT

def timm_kwargs(cfg: ModelConfig) -> dict:
    """The keyword arguments (besides the name) that rebuild the backbone with timm.create_model."""
    kwargs: dict = {"img_size": cfg.img_size}
    if cfg.patch_size is not None:
        kwargs["patch_size"] = cfg.patch_size
    if cfg.depth is not None:
        kwargs["depth"] = cfg.depth
    return kwargs


def create_vit(cfg: ModelConfig, drop_path_rate: float = 0.0, dynamic_img_size: bool = True) -> nn.Module:
    """A timm VisionTransformer without classifier. `dynamic_img_size` lets it take crops off the model's
    grid (DINO/iBOT's 96 px local crops, position embeddings resampled, see `add_pos_embed`); the state dict
    is the same either way, so exports load into the plain `timm.create_model(arch, **timm_kwargs)`."""
    try:
        model = timm.create_model(cfg.arch, pretrained=False, num_classes=0, drop_path_rate=drop_path_rate,
                                  **({"dynamic_img_size": True} if dynamic_img_size else {}), **timm_kwargs(cfg))
    except Exception as exc:  # an unknown name, or a family that takes no img_size/patch_size/depth
        raise SlotMIMError(f"model.arch {cfg.arch!r} does not build with {timm_kwargs(cfg)} "
                           f"({type(exc).__name__}: {exc}); use a timm VisionTransformer, "
                           "e.g. vit_small_patch16_224") from None
    if not hasattr(model, "patch_embed") or not hasattr(model, "blocks"):
        raise SlotMIMError(f"model.arch {cfg.arch!r} is not a timm VisionTransformer (no patch_embed/blocks); "
                           "use e.g. vit_small_patch16_224")
    return model


def dino_pos_embed(pos_embed: torch.Tensor, grid_h: int, grid_w: int, num_prefix: int = 1) -> torch.Tensor:
    """DINO's (and iBOT's) `interpolate_pos_encoding` for a grid_h x grid_w patch grid: the patch table
    resized bicubically by the scale factor (grid + 0.1) / old grid (the +0.1 keeps the floor of the
    output size at `grid`), align_corners False, no antialias; the prefix rows as they are. The table
    itself when the grid is the square one it was made for."""
    num_patches = pos_embed.shape[1] - num_prefix
    side = math.sqrt(num_patches)
    if grid_h * grid_w == num_patches and grid_h == grid_w:
        return pos_embed
    dim = pos_embed.shape[-1]
    table = pos_embed[:, num_prefix:].reshape(1, int(side), int(side), dim).permute(0, 3, 1, 2)
    table = F.interpolate(table, scale_factor=((grid_h + 0.1) / side, (grid_w + 0.1) / side), mode="bicubic")
    return torch.cat([pos_embed[:, :num_prefix], table.permute(0, 2, 3, 1).reshape(1, -1, dim)], dim=1)


def add_pos_embed(backbone: nn.Module, x: torch.Tensor, pos_interp: str = "dino") -> torch.Tensor:
    """Prefix tokens and position embeddings of patch embeddings x ([B, gh, gw, E] from a dynamic-size
    timm ViT, or [B, N, E]): timm's `_pos_embed`, except that with `pos_interp="dino"` a grid other than
    the model's gets `dino_pos_embed`'s table (for the [CLS]-embedded tables of DINO's and iBOT's ViTs)."""
    plain = (pos_interp == "timm" or x.ndim != 4 or backbone.pos_embed is None or backbone.no_embed_class
             or backbone.reg_token is not None or backbone.cls_token is None)
    if plain:
        return backbone._pos_embed(x)
    batch, grid_h, grid_w, dim = x.shape
    pos = dino_pos_embed(backbone.pos_embed, grid_h, grid_w, backbone.num_prefix_tokens)
    x = torch.cat([backbone.cls_token.expand(batch, -1, -1), x.reshape(batch, grid_h * grid_w, dim)], dim=1)
    return backbone.pos_drop(x + pos)


def vit_tokens(backbone: nn.Module, images: torch.Tensor, mask: torch.Tensor | None = None,
               mask_token: torch.Tensor | None = None, pos_interp: str = "dino") -> torch.Tensor:
    """All output tokens [B, prefix + N, E] after the final norm; patches where `mask` [B, gh, gw] is
    True get `mask_token` [1, E] instead of their embedding (masked image modelling). Crops off the
    model's grid get position embeddings resampled as `pos_interp` says (`add_pos_embed`). The patch
    tokens alone: `vit_tokens(...)[:, backbone.num_prefix_tokens:]`."""
    x = backbone.patch_embed(images)  # B x gh x gw x E (dynamic size) or B x N x E
    if mask is not None:
        m = mask.view(*x.shape[:-1], 1) if x.ndim == 4 else mask.flatten(1).unsqueeze(-1)
        x = torch.where(m, mask_token.to(x.dtype), x)
    x = add_pos_embed(backbone, x, pos_interp)
    x = backbone.patch_drop(x)
    x = backbone.norm_pre(x)
    x = backbone.blocks(x)
    return backbone.norm(x)


# ------------------------------------------------------------------------------- init and position codes

def sincos_grid(dim: int, grid_h: int, grid_w: int) -> torch.Tensor:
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


def sincos_pos_embed(dim: int, grid: int, cls_token: bool = True) -> torch.Tensor:
    """MAE's fixed 2-d sin-cos embedding [1, (1) + grid^2, dim] (`sincos_grid` of a square grid) with a
    zero row for [CLS]."""
    codes = sincos_grid(dim, grid, grid)
    if cls_token:
        codes = torch.cat([codes.new_zeros(1, dim), codes])
    return codes.unsqueeze(0)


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
        codes = sincos_grid(pos_embed.shape[-1], grid_h, grid_w)
        with torch.no_grad():
            pos_embed.zero_()
            pos_embed[0, pos_embed.shape[1] - grid_h * grid_w:] = codes


# ---------------------------------------------------------------------------------- heads and teachers

def mlp(in_dim: int, hidden_dim: int, out_dim: int, num_layers: int) -> nn.Sequential:
    """Linear-GELU stack without normalisation (SlotMIM's projector; the DINO/iBOT head's MLP part)."""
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
