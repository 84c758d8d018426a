"""The behaviour-cloning policy: attentive pooling over all output tokens, then a small MLP.

Paper (Sec. 4, Fig. 3 and appendix): "an additional token is trained with cross-attention (trainable) to gather
information from all patch tokens from the backbone (frozen)" (multi-head attention pooling, Lee et al. 2019;
Voltron's MAP), followed by "a shallow 4-layer MLP with hidden sizes [512, 256, 128] and ReLU activations"
(Hu et al. 2023). No proprioception. The output is linear; rollouts clip it to the action space [-1, 1], the
range of the (clipped) expert actions it is trained on.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn


def default_num_heads(embed_dim: int, encoder_heads: int = 0) -> int:
    """The encoder's own head count when it divides the width (ViT-Ti 3, ViT-S 6, ViT-B 12), else 8, 4, 2 or 1."""
    for heads in (encoder_heads, 8, 4, 2, 1):
        if heads and embed_dim % heads == 0:
            return heads
    return 1


class AttentivePooling(nn.Module):
    """One learnable query attends over all tokens with multi-head attention; returns B x D.

    The parameters are those of ``nn.MultiheadAttention`` (query/key/value/output projections with biases) and
    the result is the same (the tests check it against ``nn.MultiheadAttention``), but with a single query the
    key and value projections can be moved off the tokens: per head h, ``q_h . (W_k,h x_i + b_k,h) =
    (W_k,h^T q_h) . x_i + const`` (the constant cancels in the softmax), and ``sum_i a_hi (W_v,h x_i + b_v,h) =
    W_v,h (sum_i a_hi x_i) + b_v,h`` since the weights sum to one. That costs O(T D H) per image instead of
    O(T D^2): for ViT-B tokens (197 x 768) about 60 times less, which is what makes 20,000 steps cheap.
    """

    def __init__(self, embed_dim: int, num_heads: int):
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
        self.embed_dim, self.num_heads, self.head_dim = embed_dim, num_heads, embed_dim // num_heads
        self.query = nn.Parameter(torch.zeros(1, 1, embed_dim))
        nn.init.trunc_normal_(self.query, std=0.02)
        # Same layout and initialisation as nn.MultiheadAttention.
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dim, embed_dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * embed_dim))
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, tokens: torch.Tensor, need_weights: bool = False):
        dim, heads, head_dim = self.embed_dim, self.num_heads, self.head_dim
        w_q, w_k, w_v = self.in_proj_weight.split(dim)
        b_q, _, b_v = self.in_proj_bias.split(dim)
        q = (self.query.reshape(dim) @ w_q.T + b_q).reshape(heads, head_dim)  # H x d
        u = torch.einsum("hd,hde->he", q, w_k.reshape(heads, head_dim, dim)) / head_dim ** 0.5  # H x D
        weights = torch.einsum("btd,hd->bht", tokens, u).softmax(dim=-1)  # B x H x T
        pooled = torch.einsum("bht,btd->bhd", weights, tokens)  # B x H x D
        values = torch.einsum("bhd,hed->bhe", pooled, w_v.reshape(heads, head_dim, dim)) + b_v.reshape(heads, head_dim)
        out = self.out_proj(values.reshape(tokens.shape[0], dim))
        return (out, weights) if need_weights else out


class AttentivePolicy(nn.Module):
    """tokens B x T x D (frozen encoder output) -> actions B x action_dim."""

    def __init__(self, embed_dim: int, action_dim: int = 4, num_heads: int = 8,
                 hidden: Sequence[int] = (512, 256, 128)):
        super().__init__()
        self.pool = AttentivePooling(embed_dim, num_heads)
        layers: list[nn.Module] = []
        width = embed_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        layers.append(nn.Linear(width, action_dim))
        self.mlp = nn.Sequential(*layers)
        self.embed_dim, self.action_dim, self.num_heads, self.hidden = embed_dim, action_dim, num_heads, tuple(hidden)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.pool(tokens.float()))

    def act(self, tokens: torch.Tensor) -> torch.Tensor:
        """Actions as executed: clipped to the action space."""
        return self.forward(tokens).clamp(-1.0, 1.0)
