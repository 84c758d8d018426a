"""Projection heads of DINO and iBOT.

`DINOHead` (DINO's vision_transformer.DINOHead; iBOT's models/head.py with norm=None, act=gelu):
a Linear-GELU MLP (3 layers, hidden 2048, bottleneck 256, trunc-normal(0.02) weights, zero biases),
L2 normalisation of the bottleneck, then a bias-free weight-normalised linear layer to `out_dim`
whose gain is 1 and, with `norm_last_layer`, fixed. The last layer keeps nn.Linear's default
initialisation (both references build it after the MLP init). `IBOTHead` runs the same MLP on every
token and gives the [CLS] token and the patch tokens their own last layer unless the head is shared.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from slotmim.layers import full_precision
from slotmim.layers import mlp as head_mlp  # the Linear-GELU stack SlotMIM's projector uses too


class WeightNormLinear(nn.Module):
    """y = x W^T with W = g * V / ||V||_row (bias-free); g starts at 1 and is fixed when `fixed_gain`."""

    def __init__(self, in_dim: int, out_dim: int, fixed_gain: bool):
        super().__init__()
        self.weight_v = nn.Parameter(torch.empty(out_dim, in_dim))
        nn.init.kaiming_uniform_(self.weight_v, a=math.sqrt(5))  # nn.Linear's default
        self.weight_g = nn.Parameter(torch.ones(out_dim, 1), requires_grad=not fixed_gain)

    def weight(self) -> torch.Tensor:
        return self.weight_g * self.weight_v / self.weight_v.norm(dim=1, keepdim=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """In fp32 whatever the autocast dtype: x is the L2-normalised bottleneck, so these are the
        (gain-scaled) cosine scores that the temperatures sharpen."""
        with full_precision(x.device):
            return x.float() @ self.weight().t()


class DINOHead(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, hidden_dim: int = 2048, bottleneck_dim: int = 256,
                 num_layers: int = 3, norm_last_layer: bool = True):
        super().__init__()
        self.mlp = head_mlp(in_dim, hidden_dim, bottleneck_dim, num_layers)
        self.last_layer = WeightNormLinear(bottleneck_dim, out_dim, fixed_gain=norm_last_layer)

    def bottleneck(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.mlp(x), dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.last_layer(self.bottleneck(x))

    def last_layers(self) -> list[nn.Parameter]:
        """The parameters DINO/iBOT freeze for the first epochs (every parameter named `last_layer*`)."""
        return [p for name, p in self.named_parameters() if name.startswith("last_layer")]


class IBOTHead(DINOHead):
    """DINOHead plus a patch-token last layer (`last_layer2`), or the same one when `shared`."""

    def __init__(self, in_dim: int, out_dim: int, patch_out_dim: int, shared: bool, **kwargs):
        super().__init__(in_dim, out_dim, **kwargs)
        self.last_layer2 = None if shared else WeightNormLinear(
            self.last_layer.weight_v.shape[1], patch_out_dim, fixed_gain=not self.last_layer.weight_g.requires_grad)

    @property
    def patch_layer(self) -> WeightNormLinear:
        return self.last_layer if self.last_layer2 is None else self.last_layer2

    def forward_patches(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.patch_layer(self.bottleneck(tokens))
