"""The behaviour-cloning policy: a pooling head over all output tokens of the frozen encoder, then an MLP.

Paper (Sec. 4, Fig. 3 and appendix): "an additional token is trained with cross-attention (trainable) to gather
information from all patch tokens from the backbone (frozen)" (multi-head attention pooling, Lee et al. 2019,
as in Voltron), followed by "a shallow 4-layer MLP with hidden sizes [512, 256, 128] and ReLU activations"
(hu2023pre). No proprioception.

Pooling heads (``pool_head``):

* ``map`` (default): Voltron's MAP block (siddk/voltron-robotics, ``voltron/models/util/extraction.py``
  ``MAPBlock`` with one latent): a linear token projection; one learned latent (normal, std 0.02) as the query;
  multi-head attention with twice the encoder's head count, bias-free query and key/value projections and a
  biased output projection; residual + RMSNorm; a SwishGLU MLP (ratio 4) with an output linear; residual +
  RMSNorm.
* ``mha``: one learnable query and ``nn.MultiheadAttention``'s projections (this project's first head).

Both use the same identity to stay cheap: with one query, the attention logits are linear in the tokens and
the attention weights sum to one, so every linear map on the tokens (the MAP projection, the key and value
projections) can be moved off the T tokens onto the H per-head weighted means. That costs O(T D H) per image
instead of O(T D^2) (ViT-B: 197 tokens, 768 wide, 24 heads: about 25 times fewer flops for MAP). The tests
check both against direct implementations.

MLPs (``mlp``):

* ``hu`` (default): hu2023pre's ``Actor`` (``agent/bc.py``): LayerNorm(D) -> 512 -> 256 -> 128 -> actions,
  ReLU between, tanh on the output; orthogonal weights, zero biases (``utils.weight_init``).
* ``plain``: the same widths without the input LayerNorm and the tanh, PyTorch's default initialisation; the
  output is clipped to [-1, 1] when executed.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

POOL_HEADS = ("map", "mha")
MLPS = ("hu", "plain")


def default_num_heads(embed_dim: int, encoder_heads: int = 0) -> int:
    """The encoder's own head count when it divides the width (ViT-Ti 3, ViT-S 6, ViT-B 12), else 8, 4, 2 or 1."""
    for heads in (encoder_heads, 8, 4, 2):
        if heads and embed_dim % heads == 0:
            return heads
    return 1


def pooled_by_heads(tokens: torch.Tensor, query_keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-head attention of one query over the tokens: (weights B x H x T, weighted token means B x H x D).

    ``query_keys`` is H x D: each head's query already multiplied into its key projection and scaled."""
    weights = torch.einsum("btd,hd->bht", tokens, query_keys).softmax(dim=-1)
    return weights, torch.einsum("bht,btd->bhd", weights, tokens)


class AttentivePooling(nn.Module):
    """``mha``: one learnable query attends over all tokens with multi-head attention; returns B x D.

    The parameters are those of ``nn.MultiheadAttention`` (query/key/value/output projections with biases) and
    the result is the same (tested), computed as the module docstring says: per head h,
    ``q_h . (W_k,h x_i + b_k,h) = (W_k,h^T q_h) . x_i + const`` (the constant cancels in the softmax) and
    ``sum_i a_hi (W_v,h x_i + b_v,h) = W_v,h (sum_i a_hi x_i) + b_v,h``.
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
        weights, pooled = pooled_by_heads(tokens, u)
        values = torch.einsum("bhd,hed->bhe", pooled, w_v.reshape(heads, head_dim, dim)) + b_v.reshape(heads, head_dim)
        out = self.out_proj(values.reshape(tokens.shape[0], dim))
        return (out, weights) if need_weights else out


class RMSNorm(nn.Module):
    """Voltron's RMSNorm: x / max(||x|| / sqrt(D), eps) * g."""

    def __init__(self, dim: int, eps: float = 1e-8):
        super().__init__()
        self.scale, self.eps = dim ** -0.5, eps
        self.g = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x / (torch.linalg.vector_norm(x, dim=-1, keepdim=True) * self.scale).clamp(min=self.eps) * self.g


class SwishGLU(nn.Module):
    """Linear to 2 x hidden, split into (value, gate), value * SiLU(gate)."""

    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        self.project = nn.Linear(in_dim, 2 * hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        value, gate = self.project(x).tensor_split(2, dim=-1)
        return value * F.silu(gate)


class MAPPooling(nn.Module):
    """``map``: Voltron's MAP block with one latent (see the module docstring); tokens B x T x D -> B x D.

    ``num_heads`` is the encoder's head count; the attention uses twice as many, as ``MAPBlock`` does."""

    def __init__(self, embed_dim: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        heads = 2 * num_heads
        if embed_dim % heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by 2 x num_heads = {heads}")
        self.embed_dim, self.num_heads, self.head_dim = embed_dim, heads, embed_dim // heads
        self.projection = nn.Linear(embed_dim, embed_dim)
        self.latent = nn.Parameter(torch.zeros(1, embed_dim))
        nn.init.normal_(self.latent, std=0.02)
        self.q = nn.Linear(embed_dim, embed_dim, bias=False)
        self.kv = nn.Linear(embed_dim, 2 * embed_dim, bias=False)
        self.proj = nn.Linear(embed_dim, embed_dim)
        self.attn_norm = RMSNorm(embed_dim)
        hidden = int(mlp_ratio * embed_dim)
        self.mlp = nn.Sequential(SwishGLU(embed_dim, hidden), nn.Linear(hidden, embed_dim))
        self.mlp_norm = RMSNorm(embed_dim)

    def forward(self, tokens: torch.Tensor, need_weights: bool = False):
        dim, heads, head_dim = self.embed_dim, self.num_heads, self.head_dim
        w_p, b_p = self.projection.weight, self.projection.bias
        w_k, w_v = self.kv.weight.split(dim)
        q = self.q(self.latent).reshape(heads, head_dim)  # H x d
        # logits_hi = q_h . W_k,h (W_p x_i + b_p) / sqrt(d) = (W_p^T W_k,h^T q_h) . x_i / sqrt(d) + const
        qk = torch.einsum("hd,hde->he", q, w_k.reshape(heads, head_dim, dim)) * head_dim ** -0.5  # H x D
        weights, pooled = pooled_by_heads(tokens, qk @ w_p)
        # sum_i a_hi W_v,h (W_p x_i + b_p) = (W_v,h W_p) pooled_h + W_v,h b_p: one D x D product per batch
        w_vp, b_vp = w_v @ w_p, w_v @ b_p
        values = (torch.einsum("bhd,hed->bhe", pooled, w_vp.reshape(heads, head_dim, dim))
                  + b_vp.reshape(heads, head_dim))
        latent = self.attn_norm(self.latent + self.proj(values.reshape(tokens.shape[0], dim)))
        out = self.mlp_norm(latent + self.mlp(latent))
        return (out, weights) if need_weights else out


def orthogonal_init(module: nn.Module) -> None:
    """hu2023pre's ``utils.weight_init`` for linear layers: orthogonal weights, zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def action_mlp(in_dim: int, action_dim: int, hidden: Sequence[int], mlp: str) -> nn.Sequential:
    """hu2023pre's ``Actor`` (``hu``: LayerNorm -> hidden ReLU layers -> action, tanh, orthogonal init) or the
    ``plain`` MLP (no LayerNorm, no tanh, default init)."""
    if mlp not in MLPS:
        raise ValueError(f"mlp {mlp!r}: expected one of {', '.join(MLPS)}")
    layers: list[nn.Module] = [nn.LayerNorm(in_dim)] if mlp == "hu" else []
    width = in_dim
    for size in hidden:
        layers += [nn.Linear(width, size), nn.ReLU()]
        width = size
    layers.append(nn.Linear(width, action_dim))
    if mlp == "hu":
        layers.append(nn.Tanh())
    out = nn.Sequential(*layers)
    if mlp == "hu":
        out.apply(orthogonal_init)
    return out


class StatePolicy(nn.Module):
    """The state-based oracle: low-dimensional simulator states B x D (standardised by the demos' mean and
    standard deviation, kept as buffers) -> the same action MLP as :class:`AttentivePolicy`, no pooling."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, action_dim: int,
                 hidden: Sequence[int] = (512, 256, 128), mlp: str = "hu"):
        super().__init__()
        self.register_buffer("mean", mean.float().clone())
        self.register_buffer("std", std.float().clamp_min(1e-6).clone())
        self.mlp = action_mlp(mean.numel(), action_dim, hidden, mlp)
        self.state_dim, self.action_dim, self.hidden, self.mlp_kind = mean.numel(), action_dim, tuple(hidden), mlp

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.mlp((states.float() - self.mean) / self.std)

    def act(self, states: torch.Tensor) -> torch.Tensor:
        """Actions as executed: clipped to the action space."""
        return self.forward(states).clamp(-1.0, 1.0)


class AttentivePolicy(nn.Module):
    """tokens B x T x D (frozen encoder output) -> actions B x action_dim."""

    def __init__(self, embed_dim: int, action_dim: int = 4, num_heads: int = 8,
                 hidden: Sequence[int] = (512, 256, 128), pool_head: str = "map", mlp: str = "hu"):
        super().__init__()
        if pool_head not in POOL_HEADS:
            raise ValueError(f"pool_head {pool_head!r}: expected one of {', '.join(POOL_HEADS)}")
        if mlp not in MLPS:
            raise ValueError(f"mlp {mlp!r}: expected one of {', '.join(MLPS)}")
        self.pool = MAPPooling(embed_dim, num_heads) if pool_head == "map" else AttentivePooling(embed_dim, num_heads)
        self.mlp = action_mlp(embed_dim, action_dim, hidden, mlp)
        self.embed_dim, self.action_dim, self.num_heads, self.hidden = embed_dim, action_dim, num_heads, tuple(hidden)
        self.pool_head, self.mlp_kind = pool_head, mlp

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.pool(tokens.float()))

    def act(self, tokens: torch.Tensor) -> torch.Tensor:
        """Actions as executed: clipped to the action space."""
        return self.forward(tokens).clamp(-1.0, 1.0)
