"""The frozen-encoder API every evaluation uses (:class:`Encoder`; the spec grammar that makes one is in
:mod:`evals.encoders`).

Encoder API (an ``nn.Module`` in eval mode with ``requires_grad`` off everywhere)::

    enc = load_encoder("timm:vit_small_patch16_224", device="cpu", img_size=224)
    enc.embed_dim, enc.patch_size, enc.num_prefix_tokens, enc.num_heads, enc.img_size, enc.grid_size
    enc.mean, enc.std                      # normalisation the encoder applies itself (tuples of 3 floats)
    enc.forward_tokens(images)             # images: float B×3×H×W in [0, 1], H = W = img_size
                                           # -> B×(prefix+N)×D, all output tokens after the final norm
    enc.last_attention(images)             # -> B×heads×N: CLS -> patch attention of the last block
    enc.tokens_and_attention(images)       # both from one forward pass
    enc.pooled(images, pool="cls"|"mean")  # -> B×D image features (see :meth:`Encoder.pooled`)
    enc.has_prototypes                     # True for SlotMIM checkpoints
    enc.prototype_scores(images)           # -> B×C×h×w cosine scores, projected patch tokens vs prototypes
    enc.prototype_features(images)         # -> (B×N×D normalised projected tokens, scores, C×D prototypes)
    enc.describe()                         # dict for result files: spec, kind, arch, weights, encoder_id, ...
    enc.encoder_id                         # architecture + digest of the backbone tensors as trained

All methods run under ``torch.inference_mode``; call ``enc.to(device)`` freely. Images are normalised
inside (``mean``/``std``), so callers hand over plain [0, 1] RGB.

Mean/std are ImageNet's for every kind: the pre-training methods this project compares (DINO, iBOT, MAE,
DINOv2, SlotMIM) all train with them, whereas timm's ``pretrained_cfg`` describes timm's hub weights (e.g.
0.5/0.5 for augreg ViTs), which are never used here. Pass ``mean=``/``std=`` to override.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Optional

import torch
import torch.nn as nn

from evals.errors import EvalInputError
from evals.weights import tensor_digest

IMAGENET_MEAN = (0.485, 0.456, 0.406)


IMAGENET_STD = (0.229, 0.224, 0.225)


class Encoder(nn.Module):
    """A frozen image encoder with the uniform API described in the module docstring."""

    def __init__(
        self,
        backbone: nn.Module,
        *,
        spec: str,
        kind: str,
        arch: str,
        weights: Optional[str],
        img_size: int,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        prototype_head: Optional[nn.Module] = None,
        info: Optional[dict] = None,
        weights_digest: Optional[str] = None,
    ) -> None:
        super().__init__()
        self.backbone = backbone
        self.prototype_head = prototype_head
        self.spec = spec
        self.kind = kind
        self.arch = arch
        self.weights = weights
        self.img_size = int(img_size)
        self.mean = tuple(float(v) for v in mean)
        self.std = tuple(float(v) for v in std)
        self.info = dict(info or {})
        self.register_buffer("_mean", torch.tensor(self.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(self.std).view(1, 3, 1, 1), persistent=False)

        self.is_vit = hasattr(backbone, "blocks") and hasattr(backbone, "patch_embed")
        if self.is_vit:
            ps = backbone.patch_embed.patch_size
            self.patch_size = int(ps[0] if isinstance(ps, (tuple, list)) else ps)
            self.num_prefix_tokens = int(getattr(backbone, "num_prefix_tokens", 1))
            self.embed_dim = int(backbone.embed_dim)
            attn = getattr(backbone.blocks[-1], "attn", None)
            self.num_heads = int(getattr(attn, "num_heads", 0))
            self.has_cls_token = getattr(backbone, "cls_token", None) is not None
        else:  # CNNs and other timm families: tokens are the flattened last feature map
            self.patch_size = int(backbone.feature_info[-1]["reduction"]) if hasattr(backbone, "feature_info") else 32
            self.num_prefix_tokens = 0
            self.embed_dim = int(getattr(backbone, "num_features"))
            self.num_heads = 0
            self.has_cls_token = False
        self.grid_size = (self.img_size // self.patch_size, self.img_size // self.patch_size)
        # Identity of the encoder evaluated: its architecture and a digest of the backbone tensors as trained
        # (before any resampling to img_size), so a run, its export and a backbone-only copy are one encoder.
        digest = weights_digest or tensor_digest(backbone.state_dict())
        self.info.setdefault("encoder_id", f"{self._signature()}:{digest}")
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)

    # ------------------------------------------------------------------ helpers
    def _signature(self) -> str:
        if self.is_vit:
            return (f"vit-w{self.embed_dim}-d{len(self.backbone.blocks)}-h{self.num_heads}-p{self.patch_size}"
                    f"-x{self.num_prefix_tokens}")
        return f"{type(self.backbone).__name__.lower()}-w{self.embed_dim}"

    @property
    def encoder_id(self) -> str:
        return str(self.info["encoder_id"])

    @property
    def has_prototypes(self) -> bool:
        return self.prototype_head is not None

    @property
    def num_prototypes(self) -> int:
        return int(getattr(self.prototype_head, "num_prototypes", 0)) if self.prototype_head is not None else 0

    @property
    def device(self) -> torch.device:
        return self._mean.device

    def train(self, mode: bool = True) -> "Encoder":
        # Frozen: dropout / drop-path stay off whatever a caller does.
        return super().train(False)

    def describe(self) -> dict:
        out = {
            "spec": self.spec,
            "kind": self.kind,
            "arch": self.arch,
            "weights": self.weights,
            "img_size": self.img_size,
            "patch_size": self.patch_size,
            "embed_dim": self.embed_dim,
            "num_heads": self.num_heads,
            "num_prefix_tokens": self.num_prefix_tokens,
            "num_prototypes": self.num_prototypes,
        }
        out.update(self.info)
        return out

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images B×3×H×W, got {tuple(images.shape)}")
        if images.shape[-2:] != (self.img_size, self.img_size):
            raise ValueError(
                f"encoder {self.spec} was built for {self.img_size}×{self.img_size} inputs, got "
                f"{images.shape[-2]}×{images.shape[-1]}; resize first or load it with img_size="
                f"{images.shape[-1]}"
            )
        images = images.to(self.device, torch.float32)
        return (images - self._mean) / self._std

    # ------------------------------------------------------------------ API
    @torch.inference_mode()
    def forward_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """All output tokens (prefix tokens first), after the backbone's final norm."""
        return self._tokens(self.normalize(images))

    def forward(self, images: torch.Tensor) -> torch.Tensor:  # nn.Module convention
        return self.forward_tokens(images)

    @torch.inference_mode()
    def last_attention(self, images: torch.Tensor) -> torch.Tensor:
        """CLS -> patch attention of the last block, B×heads×N (rows sum to <= 1: prefix columns dropped).

        The forward stops at the last block's attention input, so its MLP and the final norm are not computed.
        """
        return self._attention_pass(images, want_tokens=False)[1]

    @torch.inference_mode()
    def tokens_and_attention(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(tokens, attention) from a single forward pass."""
        return self._attention_pass(images, want_tokens=True)

    def _attention_pass(self, images: torch.Tensor, want_tokens: bool):
        self.require_attention()
        x = self.normalize(images)
        last_attn_module = self.backbone.blocks[-1].attn
        captured: dict[str, torch.Tensor] = {}

        def grab_input(_module, args):
            captured["x"] = args[0]
            if not want_tokens:
                raise _StopForward

        handle = last_attn_module.register_forward_pre_hook(grab_input)
        tokens = None
        try:
            tokens = self._tokens(x)
        except _StopForward:
            pass
        finally:
            handle.remove()
        attention = _cls_attention(last_attn_module, captured["x"], self.num_prefix_tokens)
        return tokens, attention

    @torch.inference_mode()
    def pooled(self, images: torch.Tensor, pool: str = "cls") -> torch.Tensor:
        """Image features B×D.

        ``cls``: the normed CLS token (DINO's k-NN). ``mean``: the backbone's final norm applied to the mean
        of the last block's patch tokens (global pooling as in MAE's and the SlotMIM reference's k-NN, which
        load the final norm into ``fc_norm``). Non-ViT backbones: ``mean`` is global average pooling.
        """
        x = self.normalize(images)
        if not self.is_vit:
            feats = self.backbone.forward_features(x)
            return feats.mean(dim=(-2, -1)) if feats.dim() == 4 else feats.mean(1)
        if pool == "cls":
            if not self.has_cls_token:
                raise EvalInputError(f"encoder {self.spec} has no CLS token; use pool 'mean'")
            return self._tokens(x)[:, 0]
        if pool == "mean":
            pre_norm = self._tokens(x, final_norm=False)
            fc_norm = getattr(self.backbone, "fc_norm", None)
            final = fc_norm if fc_norm is not None and not isinstance(fc_norm, nn.Identity) else self.backbone.norm
            return final(pre_norm[:, self.num_prefix_tokens :].mean(1))
        raise EvalInputError(f"unknown pooling {pool!r}; expected 'cls' or 'mean'")

    @torch.inference_mode()
    def prototype_scores(self, images: torch.Tensor) -> torch.Tensor:
        """B×C×h×w cosine similarities between projected patch tokens and the prototypes (SlotMIM only)."""
        if self.prototype_head is None:
            raise EvalInputError(
                f"encoder {self.spec} has no prototypes; prototype maps and K̄ need a SlotMIM checkpoint "
                "(slotmim:<checkpoint>)"
            )
        return self.prototype_head(self.normalize(images))

    @torch.inference_mode()
    def prototype_features(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(projected patch features B×N×D L2-normalised, scores B×C×h×w, prototypes C×D) for slot pooling."""
        if self.prototype_head is None:
            self.prototype_scores(images)  # raises the one-line error
        features, scores = self.prototype_head.features_and_scores(self.normalize(images))
        return features, scores, self.prototype_head.prototypes()

    # ------------------------------------------------------------------ internals
    def _tokens(self, x: torch.Tensor, final_norm: bool = True) -> torch.Tensor:
        bb = self.backbone
        if not self.is_vit:
            feats = bb.forward_features(x)
            return feats.flatten(2).transpose(1, 2) if feats.dim() == 4 else feats
        if final_norm:
            return bb.forward_features(x)
        norm = bb.norm
        bb.norm = nn.Identity()
        try:
            return bb.forward_features(x)
        finally:
            bb.norm = norm

    def require_attention(self) -> None:
        attn = getattr(self.backbone.blocks[-1], "attn", None) if self.is_vit else None
        if attn is None or not hasattr(attn, "qkv") or not self.has_cls_token:
            raise EvalInputError(
                f"encoder {self.spec} ({self.arch}) has no CLS self-attention in its last block; attention maps "
                "need a timm VisionTransformer with a CLS token"
            )


class _StopForward(Exception):
    """Raised by a hook to end a forward pass early (the rest of the network is not needed)."""


def _cls_attention(attn: nn.Module, x: torch.Tensor, num_prefix_tokens: int) -> torch.Tensor:
    """Recompute the last block's softmax attention for the CLS query only (DINO's get_last_selfattention)."""
    batch, num_tokens, _ = x.shape
    num_heads, head_dim = attn.num_heads, attn.head_dim
    qkv = attn.qkv(x).reshape(batch, num_tokens, 3, num_heads, head_dim).permute(2, 0, 3, 1, 4)
    q, k = qkv[0], qkv[1]
    q, k = attn.q_norm(q), attn.k_norm(k)
    logits = (q[:, :, :1] * attn.scale) @ k.transpose(-2, -1)  # B×heads×1×tokens
    weights = logits.softmax(dim=-1)[:, :, 0]
    return weights[:, :, num_prefix_tokens:]


@contextlib.contextmanager
def torch_threads(num_threads: Optional[int]):
    """Temporarily set torch's intra-op threads (None: leave as is)."""
    if not num_threads:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(int(num_threads))
    try:
        yield
    finally:
        torch.set_num_threads(previous)
