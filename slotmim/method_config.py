"""Config sections of the pre-training methods (SlotMIM's `[slotmim]`, MAE, DINO, iBOT) and of the multi-crop
loader.

They join the sections of `slotmim.config` (model, loss, mask, views, optim, train), which every
method shares (mask and views: the two-view stream's): the backbone
(`model.arch/img_size/patch_size/depth/drop_path_rate`), temperatures
(`loss.student_temp/teacher_temp/warmup_teacher_temp/warmup_teacher_temp_epochs/center_momentum`),
optimisation (`optim.*`; `optim.freeze_prototypes_epochs` freezes DINO/iBOT's last head layer, their
`freeze_last_layer`) and the run (`train.*`). The defaults here are main_dino.py's / main_ibot.py's /
MAE's, except `multicrop.local_crops` = 10 (iBOT's README ViT-S command; DINO's default is 8); the presets
restate every value with its source.

Each method's settings checks are here too, beside its section (`METHOD_CHECKS`: run by
`slotmim.config.Config.validate`, which therefore needs no method code), and every numeric field carries
its allowed range (`ranged(default, Range(...))`, checked by `slotmim_core.tomlcfg.check_ranges`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from slotmim.errors import SlotMIMError
from slotmim_core.registry import Registry
from slotmim_core.tomlcfg import Range, ranged

# Allowed values, shared with slotmim.config. Sizes have an upper end too: far past any published model (ViT-22B
# has 48 blocks; DINOv2 heads 131,072 outputs), so a typo such as depth=100000 is one line, not 23 GB of
# allocations and the OOM killer. Within these, `slotmim.methods.check_fits` compares the parameter memory with
# what the machine has. A tuple field's entries each obey its range; non-finite numbers never pass.
MAX_DIM = 262_144
AT_LEAST_1 = Range(1)
AT_LEAST_0 = Range(0)
ABOVE_0 = Range(0, None, True)
UNIT = Range(0, 1)  # probabilities, momenta
UNIT_OPEN_TOP = Range(0, 1, False, True)
SCALE = Range(0, 1, True)  # crop scales: (0, 1]
DIM = Range(1, MAX_DIM)
LAYERS = Range(1, 64)
HEAD_LAYERS = Range(1, 16)

# position embeddings of crops off the img_size grid (`slotmim.layers.add_pos_embed`)
POS_INTERPS = ("dino", "timm")


@dataclass(slots=True)
class SlotMIMConfig:
    """SlotMIM's own loss settings (Sec. 4.2); before this section existed they sat in `[loss]`, and such
    presets, `--set loss.<key>` and checkpoints' stored configs still load (`slotmim.config.MOVED_KEYS`)."""

    use_within: bool = True  # L_patch^within (iBOT MIM loss)
    use_cross: bool = True  # L_patch^cross (ROI-aligned cross-view loss)
    use_slot: bool = True  # L_slot (slot InfoNCE)
    # weights of the symmetrised pairs (w1 + w2, c12 + c21, s12 + s21): the reference code's 0.25 each,
    # slot terms also x 2 tau (= 0.1 per slot term); Sec. 4.2's text gives 0.5 / 0.5 / 1 without 2 tau
    within_weight: float = ranged(0.25, AT_LEAST_0)
    cross_weight: float = ranged(0.25, AT_LEAST_0)
    slot_weight: float = ranged(0.25, AT_LEAST_0)
    slot_scale_2tau: bool = True  # multiply L_slot by 2*tau (MoCo-v3 habit of the reference code)
    within_mean: str = "batch"  # "batch": one mean over a view's masked patches (reference); "image": iBOT's
    slot_temp: float = ranged(0.2, ABOVE_0)
    teacher_assign: str = "center"  # "center" (default) or "sinkhorn"
    sinkhorn_iters: int = ranged(3, Range(1, 1000))
    roi_output_size: int | None = ranged(None, Range(1, 1024))  # None: the patch grid size
    # slot lists have a fixed length per image (no host sync): this many until a fresh run sizes them on its
    # first batch, then sized at log steps to what was seen; a step with more present slots than they hold is
    # skipped and redone with longer lists at the next log step (no key is ever left out)
    slot_capacity: int = ranged(32, DIM)


@dataclass(slots=True)
class MultiCropConfig:
    """DINO/iBOT multi-crop (and MAE's single crop): crop counts, sizes, scales, photometric ops.

    The photometric tuples are indexed (global crop 1, global crop 2, local crops), DINO's
    DataAugmentationDINO: blur p 1.0 / 0.1 / 0.5, solarisation p 0 / 0.2 / 0.
    """

    global_crops: int = ranged(2, Range(1, 16))
    local_crops: int = ranged(10, Range(0, 64))
    local_size: int = ranged(96, Range(1, 4096))  # global crops use model.img_size
    global_scale: tuple[float, float] = ranged((0.4, 1.0), SCALE)  # DINO main_dino.py defaults
    local_scale: tuple[float, float] = ranged((0.05, 0.4), SCALE)
    crop_ratio: tuple[float, float] = ranged((3 / 4, 4 / 3), ABOVE_0)
    flip_p: float = ranged(0.5, UNIT)
    photometric: bool = True  # False: crop + flip only (MAE)
    jitter: tuple[float, float, float, float] = ranged((0.4, 0.4, 0.2, 0.1), AT_LEAST_0)
    jitter_p: float = ranged(0.8, UNIT)
    grayscale_p: float = ranged(0.2, UNIT)
    blur_p: tuple[float, float, float] = ranged((1.0, 0.1, 0.5), UNIT)
    solarize_p: tuple[float, float, float] = ranged((0.0, 0.2, 0.0), UNIT)
    # position embeddings of crops off the img_size grid (DINO/iBOT's local crops): "dino" = DINO's and
    # iBOT's interpolate_pos_encoding (bicubic, scale factor (grid + 0.1) / old grid, no antialias);
    # "timm" = timm's resample_abs_pos_embed (bicubic to the size, antialias=True)
    pos_interp: str = "dino"


@dataclass(slots=True)
class HeadConfig:
    """DINO head (3-layer MLP, L2-normalised bottleneck, weight-normalised last layer); iBOT's too."""

    out_dim: int = ranged(65536, DIM)  # DINO: 65536; iBOT: 8192
    hidden_dim: int = ranged(2048, DIM)
    bottleneck_dim: int = ranged(256, DIM)
    layers: int = ranged(3, HEAD_LAYERS)
    norm_last_layer: bool = True  # the last layer's weight-norm gain fixed at 1
    shared_head: bool = True  # iBOT: [CLS] and patch tokens through the same last layer
    patch_out_dim: int = ranged(8192, DIM)  # iBOT, when not shared_head


@dataclass(slots=True)
class IBOTConfig:
    """iBOT's masked patch self-distillation (main_ibot.py / loader.py)."""

    lambda1: float = ranged(1.0, AT_LEAST_0)  # [CLS] (DINO) loss weight
    lambda2: float = ranged(1.0, AT_LEAST_0)  # masked patch loss weight
    teacher_patch_temp: float = ranged(0.07, ABOVE_0)
    # ramps over loss.warmup_teacher_temp_epochs like the [CLS] one
    warmup_teacher_patch_temp: float = ranged(0.04, ABOVE_0)
    center_momentum_patch: float = ranged(0.9, UNIT)
    # per image crop: one of the ratios is chosen, then r ~ U(ratio - var, ratio + var); blockwise masks
    pred_ratio: tuple[float, ...] = ranged((0.0, 0.3), UNIT_OPEN_TOP)
    pred_ratio_var: tuple[float, ...] = ranged((0.0, 0.2), UNIT_OPEN_TOP)
    pred_aspect_min: float = ranged(0.3, SCALE)  # block aspect log-uniform in (0.3, 1/0.3)


@dataclass(slots=True)
class MAEConfig:
    """MAE (models_mae.py, main_pretrain.py)."""

    mask_ratio: float = ranged(0.75, Range(0, 1, True, True))
    decoder_dim: int = ranged(512, DIM)
    decoder_depth: int = ranged(8, LAYERS)
    decoder_heads: int = ranged(16, Range(1, 1024))
    norm_pix_loss: bool = True


METHOD_SECTIONS = {"slotmim": SlotMIMConfig, "multicrop": MultiCropConfig, "head": HeadConfig, "ibot": IBOTConfig,
                   "mae": MAEConfig}
METHOD_PAIRS = ("multicrop.global_scale", "multicrop.local_scale", "multicrop.crop_ratio")  # (min, max)


# ------------------------------------------------------------------------------------------ settings checks

def arch_patch_size(arch: str) -> int:
    """The patch size a timm ViT name spells (`vit_small_patch16_224` -> 16)."""
    match = re.search(r"patch(\d+)", arch)
    if not match:
        raise SlotMIMError(f"cannot tell the patch size of {arch!r}; set model.patch_size in the preset")
    return int(match.group(1))


def model_patch_size(model: Any) -> int:
    """The patch size of a `slotmim.config.ModelConfig`: its own, else the arch's."""
    return model.patch_size or arch_patch_size(model.arch)


def check_vit_grid(cfg: Any, where: str, size: int, name: str) -> None:
    patch = model_patch_size(cfg.model)
    if size % patch:
        raise SlotMIMError(f"{where}: {name} {size} is not a multiple of the patch size {patch}")


# Settings checks per method, beyond the ranges (each runs after `check_ranges`): (cfg: Config, where) -> None.
# A method registered in `slotmim.methods` has its entry here (a test holds the two registries equal).
METHOD_CHECKS: Registry[Callable[[Any, str], None]] = Registry("method", error=SlotMIMError)


@METHOD_CHECKS.register("slotmim", description="in slotmim.config.Config.validate (loss, mask, views)")
def check_slotmim(cfg: Any, where: str) -> None:
    """SlotMIM's own settings are checked by `slotmim.config.Config.validate` itself."""


@METHOD_CHECKS.register("dino")
def check_multicrop(cfg: Any, where: str) -> None:
    # runs after check_ranges: the counts are already integers in range (local_crops >= 0)
    mc = cfg.multicrop
    if mc.global_crops < 2:
        raise SlotMIMError(f"{where}: multicrop.global_crops must be >= 2 for {cfg.method} (the teacher's views)")
    check_vit_grid(cfg, where, cfg.model.img_size, "model.img_size")
    if mc.local_crops:
        check_vit_grid(cfg, where, mc.local_size, "multicrop.local_size")
    for name in ("blur_p", "solarize_p"):
        if len(getattr(mc, name)) != 3:
            raise SlotMIMError(f"{where}: multicrop.{name} needs 3 values (global crop 1, global crop 2, local crops), "
                               f"got {list(getattr(mc, name))}")
    if mc.pos_interp not in POS_INTERPS:
        raise SlotMIMError(f"{where}: multicrop.pos_interp must be one of {', '.join(POS_INTERPS)}, "
                           f"got {mc.pos_interp!r}")
    if not mc.photometric:
        raise SlotMIMError(f"{where}: {cfg.method} needs multicrop.photometric = true (its augmentations)")


@METHOD_CHECKS.register("ibot")
def check_ibot(cfg: Any, where: str) -> None:
    check_multicrop(cfg, where)
    i = cfg.ibot
    if len(i.pred_ratio) != len(i.pred_ratio_var) or not i.pred_ratio:
        raise SlotMIMError(f"{where}: ibot.pred_ratio and ibot.pred_ratio_var need the same, non-zero length")
    if any(not 0 <= v <= r or r + v >= 1 for r, v in zip(i.pred_ratio, i.pred_ratio_var)):
        raise SlotMIMError(f"{where}: each ibot.pred_ratio r needs 0 <= var <= r and r + var < 1")


@METHOD_CHECKS.register("mae")
def check_mae(cfg: Any, where: str) -> None:
    # runs after check_ranges: mae.mask_ratio is already in (0, 1)
    mc = cfg.multicrop
    if mc.global_crops != 1 or mc.local_crops != 0:
        raise SlotMIMError(f"{where}: mae trains on one crop per image: set multicrop.global_crops = 1 and "
                           f"multicrop.local_crops = 0")
    if cfg.mae.decoder_dim % cfg.mae.decoder_heads:
        raise SlotMIMError(f"{where}: mae.decoder_dim {cfg.mae.decoder_dim} is not a multiple of "
                           f"mae.decoder_heads {cfg.mae.decoder_heads}")
    check_vit_grid(cfg, where, cfg.model.img_size, "model.img_size")
