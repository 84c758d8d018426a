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

Weight files: :mod:`evals.weights`; the SlotMIM kind: :mod:`evals.slotmim_encoder`. The kinds live in one
:class:`slotmim_core.registry.Registry` (``ENCODER_KINDS``); :func:`register_encoder_kind` adds one.

The Encoder API: :mod:`evals.encoder`.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Optional

import timm
import torch
import torch.nn as nn

from evals.encoder import Encoder
from evals.errors import EvalInputError
from evals.slotmim_encoder import SLOTMIM_KIND, load_slotmim
from evals.weights import file_digest, load_timm_weights, read_weights, source_info
from slotmim.export import export_weights_file, is_export_folder
from slotmim_core.errors import require_file
from slotmim_core.registry import Registry

# ---------------------------------------------------------------------- registry
LoaderFn = Callable[..., Encoder]
# kind -> loader(spec, rest, *, img_size, seed) -> Encoder, in registration order (the order `slotmim-eval encoders`
# lists them in)
ENCODER_KINDS: Registry[LoaderFn] = Registry("encoder kind", error=EvalInputError)


def register_encoder_kind(name: str, description: str) -> Callable[[LoaderFn], LoaderFn]:
    """Decorator: the loader becomes the encoder kind ``name`` (specs ``name:...``)."""
    return ENCODER_KINDS.register(name, description)


def list_encoder_kinds() -> dict[str, str]:
    return {name: ENCODER_KINDS.describe(name) for name in ENCODER_KINDS}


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
    loader = ENCODER_KINDS.get(kind)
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
        info = {"init": "weights", **source_info(source), **load_timm_weights(model, state, weights)}
        digest = file_digest(model, {k: v for k, v in state.items() if not k.startswith("head.")})
    return Encoder(model, spec=spec, kind="timm", arch=arch, weights=weights or None, img_size=img_size, info=info,
                   weights_digest=digest)


ENCODER_KINDS.add("slotmim", load_slotmim, SLOTMIM_KIND)  # after timm: the order of `slotmim-eval encoders`


__all__ = ["ENCODER_KINDS", "Encoder", "list_encoder_kinds", "load_encoder", "register_encoder_kind"]
