"""One registry of frozen encoders under evaluation: spec string -> :class:`Encoder`.

Every evaluation (objectness, k-NN, K̄, pictures, Meta-World behaviour cloning) takes an *encoder spec* and
calls :func:`load_encoder`. Nothing is ever downloaded: timm models are built with ``pretrained=False`` and
weights only come from local files.

Spec grammar (``slotmim-eval encoders`` prints this list)::

    timm:<arch>                      any timm architecture, random init (seeded, default seed 0)
    timm:<arch>@<weights file>       local weights in timm form (.safetensors, .pth, .pt, .bin):
                                     DINO, iBOT, MAE, DINOv2, our exported teacher backbone, ...
    slotmim:<run dir | .pt | ckpt_epoch_*.pth | export folder | .safetensors>
                                     our SlotMIM teacher via ``slotmim.teacher.load_teacher``: a run folder
                                     (its checkpoints/last.pt), a training checkpoint, a CVMI-Lab SlotMIM
                                     checkpoint (encoder_k + projector_k + grouping_k), or an export folder /
                                     ``slotmim-train export`` file with its ``.heads.safetensors`` beside it
                                     (backbone + projector + prototypes: prototype maps and K̄ work); an
                                     export without the heads file loads as a plain backbone. A teacher
                                     trained at another size is rebuilt at ``img_size`` (position
                                     embeddings resampled).

Weight files may wrap the state dict (``model`` / ``state_dict`` / ``teacher`` / ``target_encoder`` keys, as
MAE, iBOT and DINO save them) and may prefix keys with ``module.``, ``backbone.`` or ``encoder.``; both are
unwrapped. timm's own checkpoint filter then converts the original DINOv2/MAE layouts and resamples position
embeddings to ``img_size``. Missing backbone weights are an error (one line naming the file and a key), never
a silently random layer.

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

import argparse
import contextlib
import difflib
import hashlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Optional

import timm
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import load_file

from evals.errors import EvalInputError
from slotmim.checkpoint import CHECKPOINT_FORMAT, load_backbone
from slotmim.errors import SlotMIMError
from slotmim.export import (
    EXPORT_FORMAT,
    export_build_args,
    export_int,
    export_weights_file,
    heads_path,
    is_export_folder,
)
from slotmim.reference import REFERENCE_FORMAT, is_reference_checkpoint
from slotmim.safeload import SAFE_PICKLE_GLOBALS, key_prefixes, load_weights_only
from slotmim.teacher import KNOWN_LAYOUTS, NoPrototypesError, load_teacher
from slotmim_data.errors import path_kind, require_file

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Keys under which training scripts nest the backbone state dict, tried in this order (DINO saves both
# "student" and "teacher": the teacher is the one evaluated, as in DINO's own eval scripts).
_WRAPPER_KEYS = ("teacher", "target_encoder", "model_ema", "state_dict", "model", "module", "backbone", "encoder")
_KEY_PREFIXES = ("module.", "backbone.", "encoder.", "_orig_mod.")
# Momentum-encoder prefixes (MoCo naming, kept by the CVMI-Lab SlotMIM reference: encoder_q = student,
# encoder_k = EMA teacher): where a state dict holds one, its tensors are the backbone evaluated.
_TEACHER_PREFIXES = ("encoder_k.",)
TIMM_LAYOUTS = ("a timm / DINO / iBOT / MAE / DINOv2 backbone state dict, optionally under "
                + "/".join(_WRAPPER_KEYS) + " and prefixed " + ", ".join(_KEY_PREFIXES + _TEACHER_PREFIXES))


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


# ---------------------------------------------------------------------- weight files
def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Load a local weight file and unwrap it to a flat ``name -> tensor`` dict."""
    return read_weights(path)[0]


def load_weights_object(path: Path) -> Any:
    """The object a local weights file holds (safetensors: its tensors), read weights-only."""
    path = Path(path)
    require_file(path, "weights file", "pass an existing local file (nothing is downloaded)", EvalInputError)
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        try:
            return load_file(str(path), device="cpu")
        except Exception as exc:  # corrupt / not safetensors
            raise EvalInputError(f"weights file {path} is not a readable safetensors file ({exc})") from None
    if suffix in (".pth", ".pt", ".bin", ".ckpt"):
        return torch_load_weights_only(path)
    raise EvalInputError(
        f"weights file {path} has suffix {suffix or '(none)'}; expected .safetensors, .pth, .pt, .bin or .ckpt"
    )


def read_weights(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(flat ``name -> tensor`` backbone state, what the file says about itself: :func:`identify_source`)."""
    path = Path(path)
    obj = load_weights_object(path)
    source = identify_source(obj)
    if path.suffix.lower() == ".safetensors":
        source.update(_export_source(path))
    return unwrap_state_dict(obj, path), source


def identify_source(obj: Any) -> dict:
    """Which released format a loaded file is, from its own entries (never from its name): ``source_format``,
    ``method`` and ``step`` where the file says so. DINO and iBOT save ``{student, teacher, optimizer, epoch, args,
    dino_loss | ibot_loss}``, MAE ``{model, optimizer, epoch, scaler, args}`` (args.model ``mae_vit_*``), the
    CVMI-Lab SlotMIM reference ``{args, model: encoder_q/encoder_k/..., optimizer, epoch}``."""
    if not isinstance(obj, dict):
        return {}
    args = obj.get("args")
    fields = vars(args) if isinstance(args, argparse.Namespace) else (args if isinstance(args, dict) else {})
    epoch = obj.get("epoch")
    step = {"step": epoch} if isinstance(epoch, int) and not isinstance(epoch, bool) else {}
    if obj.get("format") == CHECKPOINT_FORMAT:
        config = obj.get("config") if isinstance(obj.get("config"), dict) else {}
        method = config.get("method", "slotmim")
        return {"source_format": CHECKPOINT_FORMAT, "method": str(method)}
    if is_reference_checkpoint(obj):
        return {"source_format": REFERENCE_FORMAT, "method": "slotmim", **step}
    if "teacher" in obj and "student" in obj:
        if "ibot_loss" in obj or any(k in fields for k in ("pred_ratio", "pred_shape", "lambda1")):
            return {"source_format": "ibot", "method": "ibot", **step}
        if "dino_loss" in obj or "local_crops_number" in fields:
            return {"source_format": "dino", "method": "dino", **step}
    if isinstance(obj.get("model"), dict) and (str(fields.get("model", "")).startswith("mae_")
                                               or "mask_ratio" in fields):
        return {"source_format": "mae", "method": "mae", **step}
    return {}


def _export_source(path: Path) -> dict:
    """What a slotmim export's metadata says (method, step, pretrain_dataset, run_config); {} for other files."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = handle.metadata() or {}
    except Exception:  # read_weights has already said what is wrong with the file
        return {}
    if meta.get("format") != EXPORT_FORMAT:
        return {}
    out: dict = {"source_format": meta.get("source_format") or EXPORT_FORMAT}
    for key in ("method", "pretrain_dataset", "run_config"):
        if meta.get(key):
            out[key] = str(meta[key])
    try:
        step = export_int(meta, "step", path)
    except SlotMIMError as exc:
        raise EvalInputError(str(exc)) from None
    if step is not None:
        out["step"] = step
    return out


def tensor_digest(state: dict[str, torch.Tensor]) -> str:
    """sha256 (first 16 hex digits) over every tensor's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().to("cpu").contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}\n".encode())
        if tensor.numel():
            digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:16]


def torch_load_weights_only(path: Path):
    """`torch.load(weights_only=True)`: a file that needs full unpickling is refused (one line), never loaded."""
    try:
        return load_weights_only(path, "cpu", "weights file", allowed_globals=SAFE_PICKLE_GLOBALS)
    except SlotMIMError as exc:
        raise EvalInputError(str(exc)) from None


def unwrap_state_dict(state, path: Path | str = "<memory>") -> dict[str, torch.Tensor]:
    original = state
    for _ in range(3):  # nested wrappers, e.g. {"teacher": {"backbone.x": ...}} or {"model": {"module.x": ...}}
        if not isinstance(state, dict):
            break
        if any(isinstance(v, torch.Tensor) for v in state.values()) and not any(
            k in state and isinstance(state[k], dict) for k in _WRAPPER_KEYS
        ):
            break
        for key in _WRAPPER_KEYS:
            if key in state and isinstance(state[key], dict):
                state = state[key]
                break
        else:
            break
    if not isinstance(state, dict) or not any(isinstance(v, torch.Tensor) for v in state.values()):
        raise EvalInputError(f"weights file {path} holds no tensor state dict (looked under "
                             f"{', '.join(_WRAPPER_KEYS)}): it holds {key_prefixes(original)}; known layouts: "
                             f"{TIMM_LAYOUTS}; " + "; ".join(KNOWN_LAYOUTS))
    state = {k: v for k, v in state.items() if isinstance(v, torch.Tensor)}
    for prefix in _TEACHER_PREFIXES:
        if any(k.replace("module.", "").startswith(prefix) for k in state):
            state = {k.replace("module.", "")[len(prefix):]: v for k, v in state.items()
                     if k.replace("module.", "").startswith(prefix)}
            state.pop("mask_token", None)  # the reference's masked-image token: a training-time input, no layer
    changed = True
    while changed:
        changed = False
        for prefix in _KEY_PREFIXES:
            matching = [k for k in state if k.startswith(prefix)]
            if matching and len(matching) >= 0.5 * len(state):
                # keep only the prefixed part: e.g. iBOT's "backbone." next to its "head." entries
                state = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
                changed = True
    return state


def load_timm_weights(model: nn.Module, state: dict[str, torch.Tensor], path: Path | str) -> dict:
    """Load ``state`` into a timm model; error on missing backbone weights, report what was unused."""
    state = {k: v for k, v in state.items() if not k.startswith("head.")}  # classifier heads are not evaluated
    try:
        from timm.models.vision_transformer import VisionTransformer, checkpoint_filter_fn

        if isinstance(model, VisionTransformer):
            state = checkpoint_filter_fn(state, model)  # DINOv2/original-layout conversion, pos-embed resampling
    except Exception as exc:
        raise EvalInputError(f"weights file {path} does not fit {type(model).__name__}: {exc}") from None
    own = model.state_dict()
    mismatched = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
    if mismatched:
        k = mismatched[0]
        raise EvalInputError(
            f"weights file {path} does not match the architecture: {k} has shape {tuple(state[k].shape)}, the model "
            f"expects {tuple(own[k].shape)} ({len(mismatched)} mismatched tensors); check the arch in the spec"
        )
    result = model.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(("head.", "fc_norm.", "head_drop"))]
    if missing:
        raise EvalInputError(
            f"weights file {path} lacks {len(missing)} backbone tensors of the architecture (first: {missing[0]}): "
            f"its tensors have the key prefixes {key_prefixes(state)}; known layouts: {TIMM_LAYOUTS}; "
            + "; ".join(KNOWN_LAYOUTS) + " (check the arch in the spec, or the file's format)"
        )
    return {"unexpected_keys": len(result.unexpected_keys), "loaded_tensors": len(state) - len(result.unexpected_keys)}


# ---------------------------------------------------------------------- registry
LoaderFn = Callable[..., Encoder]
ENCODER_KINDS: dict[str, tuple[LoaderFn, str]] = {}


def register_encoder_kind(name: str, description: str) -> Callable[[LoaderFn], LoaderFn]:
    def wrap(fn: LoaderFn) -> LoaderFn:
        ENCODER_KINDS[name] = (fn, description)
        return fn

    return wrap


def list_encoder_kinds() -> dict[str, str]:
    return {name: desc for name, (_, desc) in ENCODER_KINDS.items()}


def load_encoder(
    spec: str,
    device: str | torch.device = "cpu",
    img_size: int = 224,
    *,
    seed: int = 0,
    mean: Optional[Sequence[float]] = None,
    std: Optional[Sequence[float]] = None,
) -> Encoder:
    """Resolve an encoder spec (see module docstring) to a frozen :class:`Encoder` on ``device``."""
    if not isinstance(spec, str) or ":" not in spec:
        raise EvalInputError(
            f"bad encoder spec {spec!r}; expected one of {', '.join(k + ':...' for k in ENCODER_KINDS)} "
            "(e.g. timm:vit_small_patch16_224 or slotmim:runs/x/checkpoints/last.pt)"
        )
    if isinstance(img_size, bool) or not isinstance(img_size, int) or img_size < 1:
        raise EvalInputError(f"img_size must be a positive number of pixels, got {img_size!r}")
    kind, _, rest = spec.partition(":")
    if kind not in ENCODER_KINDS:
        raise EvalInputError(
            f"bad encoder spec {spec!r}: unknown kind {kind!r}; known kinds: {', '.join(sorted(ENCODER_KINDS))}"
        )
    if not rest:
        raise EvalInputError(f"bad encoder spec {spec!r}: nothing after '{kind}:'")
    loader, _ = ENCODER_KINDS[kind]
    enc = loader(spec, rest, img_size=img_size, seed=seed)
    if mean is not None or std is not None:
        enc.mean = tuple(mean or enc.mean)
        enc.std = tuple(std or enc.std)
        enc._mean.copy_(torch.tensor(enc.mean).view(1, 3, 1, 1))
        enc._std.copy_(torch.tensor(enc.std).view(1, 3, 1, 1))
    return enc.to(device)


def _create_timm(arch: str, img_size: int, seed: int, spec: str) -> nn.Module:
    if not timm.is_model(arch):
        # The closest names of the same family (vit_nosuch -> vit_*, not convit_*), else of all of timm.
        names = timm.list_models()
        family = [n for n in names if n.startswith(arch.split("_")[0] + "_")] or names
        close = difflib.get_close_matches(arch, family, n=5, cutoff=0.0 if family is not names else 0.6)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise EvalInputError(f"bad encoder spec {spec!r}: timm has no architecture {arch!r}{hint}")
    kwargs = {"pretrained": False, "num_classes": 0}
    # Random init must be reproducible: fork the global RNG so callers' streams are untouched.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        try:
            model = timm.create_model(arch, img_size=img_size, **kwargs)
        except TypeError:  # families without an img_size argument (CNNs)
            model = timm.create_model(arch, **kwargs)
    return model


def _file_digest(model: nn.Module, state: dict[str, torch.Tensor]) -> str:
    """Digest of the tensors a file gave the model, as stored (position embeddings before any resampling), so
    the same weights digest alike whatever size they are evaluated at and whichever wrapper held them; a file
    in another layout (timm's filter renamed its keys) digests the loaded model."""
    own = model.state_dict()
    used = {k: v for k, v in state.items() if k in own}
    return tensor_digest(used) if len(used) >= 0.9 * len(own) else tensor_digest(own)


def _source_info(source: dict) -> dict:
    return {k: source[k] for k in ("method", "pretrain_dataset", "step", "source_format", "run_config")
            if source.get(k) not in (None, "")}


@register_encoder_kind("timm", "timm:<arch> random init, "
                               "or timm:<arch>@<local weights> (DINO/iBOT/MAE/DINOv2 in timm form)")
def _load_timm(spec: str, rest: str, *, img_size: int, seed: int) -> Encoder:
    arch, sep, weights = rest.partition("@")
    if sep and not weights:
        raise EvalInputError(f"bad encoder spec {spec!r}: nothing after '@' (expected a local weights file)")
    if weights and is_export_folder(weights):
        weights = str(export_weights_file(weights))
    if weights:
        require_file(weights, "weights file", "pass an existing local file (nothing is downloaded)", EvalInputError)
    model = _create_timm(arch, img_size, seed, spec)
    info: dict = {"init": "random", "seed": seed}
    digest = None
    if weights:
        state, source = read_weights(Path(weights))
        info = {"init": "weights", **_source_info(source), **load_timm_weights(model, state, weights)}
        digest = _file_digest(model, {k: v for k, v in state.items() if not k.startswith("head.")})
    return Encoder(model, spec=spec, kind="timm", arch=arch, weights=weights or None, img_size=img_size, info=info,
                   weights_digest=digest)


class _TeacherPrototypeHead(nn.Module):
    """Adapter around a SlotMIM teacher: normalised images -> B×C×h×w prototype cosine scores."""

    def __init__(self, teacher: nn.Module) -> None:
        super().__init__()
        self.teacher = teacher
        self.num_prototypes = int(teacher.num_prototypes)

    def forward(self, normalized_images: torch.Tensor) -> torch.Tensor:
        return self.teacher.prototype_scores(normalized_images)

    def features_and_scores(self, normalized_images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features, scores = self.teacher.heads(normalized_images)  # B×N×D projected tokens, B×N×C cosines
        batch, _, height, width = normalized_images.shape
        patch = self.teacher.patch_size
        scores = scores.transpose(1, 2).reshape(batch, -1, height // patch, width // patch)
        return F.normalize(features.float(), dim=-1), scores

    def prototypes(self) -> torch.Tensor:
        return F.normalize(self.teacher.prototypes.float(), dim=-1)


def _backbone_arch(backbone: nn.Module) -> str:
    cfg = getattr(backbone, "pretrained_cfg", None) or getattr(backbone, "default_cfg", None) or {}
    return str(cfg.get("architecture") or type(backbone).__name__)


def _rebuild_at_size(backbone: nn.Module, img_size: int, spec: str) -> nn.Module:
    """Same ViT at another input size: position embeddings resampled by timm's checkpoint filter."""
    import timm

    kwargs = {"img_size": img_size, "patch_size": int(backbone.patch_embed.patch_size[0]),
              "depth": len(backbone.blocks)}
    model = timm.create_model(_backbone_arch(backbone), pretrained=False, num_classes=0, **kwargs)
    load_timm_weights(model, backbone.state_dict(), spec)
    return model.eval()


@register_encoder_kind(
    "slotmim", "slotmim:<run dir | checkpoint .pt | CVMI-Lab ckpt_epoch_*.pth | export folder or .safetensors> "
               "(prototypes where the file has them)"
)
def _load_slotmim(spec: str, rest: str, *, img_size: int, seed: int) -> Encoder:
    path = Path(rest)
    if not path.exists():
        raise EvalInputError(f"SlotMIM checkpoint {path} does not exist; "
                             "pass a run folder, checkpoint or export of slotmim-train, or a CVMI-Lab checkpoint")
    if path.is_dir() and is_export_folder(path):
        path = export_weights_file(path)
    elif path.is_dir():
        candidates = [path / "checkpoints" / "last.pt", path / "last.pt"]
        found = [c for c in candidates if c.is_file()] or sorted(path.glob("checkpoints/*.pt"))
        if not found:
            raise EvalInputError(f"SlotMIM run folder {path} holds no checkpoints/last.pt (nor an export's "
                                 "config.json + model.safetensors); pass the checkpoint file")
        path = found[0]
    if path.name.endswith(".safetensors"):
        heads = heads_path(path)
        kind = path_kind(heads)
        if kind == "does not exist":
            return _load_slotmim_export(spec, path, img_size=img_size)  # backbone only: no prototypes
        if kind is not None:  # a folder, FIFO or /dev/zero link there is not "no heads": say so
            raise EvalInputError(f"heads file {heads} {kind}; remove it to evaluate the backbone alone, or write "
                                 "the export again with `slotmim-train export`")
    try:
        teacher = load_teacher(path, map_location="cpu")
    except NoPrototypesError:  # MAE / DINO / iBOT: the backbone alone
        return _load_method_checkpoint(spec, path, img_size=img_size)
    except SlotMIMError as exc:
        stated = identify_source(load_weights_object(path)) if "matches no known layout" in str(exc) else {}
        if stated.get("method"):  # a released DINO / iBOT / MAE file: the timm kind reads it
            raise EvalInputError(f"{path} holds a {stated['method']} checkpoint in its repository's own format, "
                                 f"which has no SlotMIM prototypes; evaluate it as timm:<arch>@{path}, or convert "
                                 f"it with `slotmim-eval convert {path} OUT`") from None
        raise EvalInputError(str(exc)) from None
    backbone = teacher.backbone
    digest = tensor_digest(backbone.state_dict())
    source = getattr(teacher, "source", {})
    info: dict = {"init": "slotmim-export" if path.name.endswith(".safetensors") else "slotmim-checkpoint",
                  **_source_info(source)}
    if getattr(teacher, "pretrain_dataset", None):
        info["pretrain_dataset"] = teacher.pretrain_dataset
    trained_size = int(backbone.patch_embed.img_size[0])
    if trained_size != img_size:
        teacher.backbone = backbone = _rebuild_at_size(backbone, img_size, str(path))
        info["trained_img_size"] = trained_size
    return Encoder(
        backbone,
        spec=spec,
        kind="slotmim",
        arch=_backbone_arch(backbone),
        weights=str(path),
        img_size=img_size,
        prototype_head=_TeacherPrototypeHead(teacher),
        info=info,
        weights_digest=digest,
    )


def _load_method_checkpoint(spec: str, path: Path, *, img_size: int) -> Encoder:
    """A slotmim-train checkpoint of MAE, DINO or iBOT: its teacher backbone (MAE: its encoder)."""
    try:
        backbone, meta = load_backbone(path)
    except SlotMIMError as exc:
        raise EvalInputError(str(exc)) from None
    digest = tensor_digest(backbone.state_dict())
    info: dict = {"init": "slotmim-checkpoint", "method": meta["method"], "step": meta["step"],
                  "source_format": CHECKPOINT_FORMAT, "run_config": meta["run_config"]}
    if meta.get("pretrain_dataset"):
        info["pretrain_dataset"] = meta["pretrain_dataset"]
    trained_size = int(backbone.patch_embed.img_size[0])
    if trained_size != img_size or getattr(backbone, "dynamic_img_size", False):
        backbone = _rebuild_at_size(backbone, img_size, str(path))
        if trained_size != img_size:
            info["trained_img_size"] = trained_size
    return Encoder(backbone, spec=spec, kind="slotmim", arch=_backbone_arch(backbone), weights=str(path),
                   img_size=img_size, info=info, weights_digest=digest)


def _load_slotmim_export(spec: str, path: Path, *, img_size: int) -> Encoder:
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
    except Exception as exc:  # not safetensors, a truncated header, ...
        raise EvalInputError(f"weights file {path} is not a readable safetensors file ({exc})") from None
    if not metadata.get("timm_model"):
        raise EvalInputError(f"{path} carries no 'timm_model' metadata (not a slotmim-train export); "
                             f"load it as timm:<arch>@{path}")
    try:
        arch, kwargs = export_build_args(metadata, path)
    except SlotMIMError as exc:
        raise EvalInputError(str(exc)) from None
    kwargs = {**kwargs, "img_size": img_size}
    try:
        model = timm.create_model(arch, pretrained=False, num_classes=0, **kwargs)
    except Exception as exc:  # an architecture that takes none of these arguments
        raise EvalInputError(f"{path}: its metadata (timm_model={arch!r}) does not build a timm model "
                             f"({type(exc).__name__}: {exc}); export it again") from None
    state, source = read_weights(path)
    info = {"init": "slotmim-export", **_source_info(source), **load_timm_weights(model, state, path)}
    return Encoder(model, spec=spec, kind="slotmim", arch=arch, weights=str(path), img_size=img_size, info=info,
                   weights_digest=_file_digest(model, state))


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


__all__ = [
    "Encoder",
    "ENCODER_KINDS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "list_encoder_kinds",
    "load_encoder",
    "read_state_dict",
    "register_encoder_kind",
    "torch_threads",
    "unwrap_state_dict",
]
