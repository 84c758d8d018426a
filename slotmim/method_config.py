"""Config sections of the other pre-training methods (MAE, DINO, iBOT) and of the multi-crop loader.

They join the sections of `slotmim.config` (model, loss, mask, views, optim, train), which every
method shares: the backbone (`model.arch/img_size/patch_size/depth/drop_path_rate`), temperatures
(`loss.student_temp/teacher_temp/warmup_teacher_temp/warmup_teacher_temp_epochs/center_momentum`),
optimisation (`optim.*`; `optim.freeze_prototypes_epochs` freezes DINO/iBOT's last head layer, their
`freeze_last_layer`) and the run (`train.*`). The defaults here are main_dino.py's / main_ibot.py's /
MAE's, except `multicrop.local_crops` = 10 (iBOT's README ViT-S command; DINO's default is 8); the presets
restate every value with its source.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class MultiCropConfig:
    """DINO/iBOT multi-crop (and MAE's single crop): crop counts, sizes, scales, photometric ops.

    The photometric tuples are indexed (global crop 1, global crop 2, local crops), DINO's
    DataAugmentationDINO: blur p 1.0 / 0.1 / 0.5, solarisation p 0 / 0.2 / 0.
    """

    global_crops: int = 2
    local_crops: int = 10
    local_size: int = 96  # global crops use model.img_size
    global_scale: tuple[float, float] = (0.4, 1.0)  # DINO main_dino.py defaults
    local_scale: tuple[float, float] = (0.05, 0.4)
    crop_ratio: tuple[float, float] = (3 / 4, 4 / 3)
    flip_p: float = 0.5
    photometric: bool = True  # False: crop + flip only (MAE)
    jitter: tuple[float, float, float, float] = (0.4, 0.4, 0.2, 0.1)
    jitter_p: float = 0.8
    grayscale_p: float = 0.2
    blur_p: tuple[float, float, float] = (1.0, 0.1, 0.5)
    solarize_p: tuple[float, float, float] = (0.0, 0.2, 0.0)
    # position embeddings of crops off the img_size grid (DINO/iBOT's local crops): "dino" = DINO's and
    # iBOT's interpolate_pos_encoding (bicubic, scale factor (grid + 0.1) / old grid, no antialias);
    # "timm" = timm's resample_abs_pos_embed (bicubic to the size, antialias=True)
    pos_interp: str = "dino"


@dataclass
class HeadConfig:
    """DINO head (3-layer MLP, L2-normalised bottleneck, weight-normalised last layer); iBOT's too."""

    out_dim: int = 65536  # DINO: 65536; iBOT: 8192
    hidden_dim: int = 2048
    bottleneck_dim: int = 256
    layers: int = 3
    norm_last_layer: bool = True  # the last layer's weight-norm gain fixed at 1
    shared_head: bool = True  # iBOT: [CLS] and patch tokens through the same last layer
    patch_out_dim: int = 8192  # iBOT, when not shared_head


@dataclass
class IBOTConfig:
    """iBOT's masked patch self-distillation (main_ibot.py / loader.py)."""

    lambda1: float = 1.0  # [CLS] (DINO) loss weight
    lambda2: float = 1.0  # masked patch loss weight
    teacher_patch_temp: float = 0.07
    warmup_teacher_patch_temp: float = 0.04  # ramps over loss.warmup_teacher_temp_epochs like the [CLS] one
    center_momentum_patch: float = 0.9
    # per image crop: one of the ratios is chosen, then r ~ U(ratio - var, ratio + var); blockwise masks
    pred_ratio: tuple[float, ...] = (0.0, 0.3)
    pred_ratio_var: tuple[float, ...] = (0.0, 0.2)
    pred_aspect_min: float = 0.3  # block aspect log-uniform in (0.3, 1/0.3)


@dataclass
class MAEConfig:
    """MAE (models_mae.py, main_pretrain.py)."""

    mask_ratio: float = 0.75
    decoder_dim: int = 512
    decoder_depth: int = 8
    decoder_heads: int = 16
    norm_pix_loss: bool = True


METHOD_SECTIONS = {"multicrop": MultiCropConfig, "head": HeadConfig, "ibot": IBOTConfig, "mae": MAEConfig}

# Allowed values (slotmim.config's RANGES rules: (low, high, low_open, high_open), None unbounded);
# a tuple field's entries each obey the rule. Non-finite numbers never pass.
_AT_LEAST_1, _AT_LEAST_0, _ABOVE_0 = (1, None, False, False), (0, None, False, False), (0, None, True, False)
_UNIT, _UNIT_OPEN_TOP, _SCALE = (0, 1, False, False), (0, 1, False, True), (0, 1, True, False)
_DIM, _LAYERS = (1, 262_144, False, False), (1, 64, False, False)  # as slotmim.config's MAX_DIM and depth
METHOD_RANGES: dict[str, tuple] = {
    "multicrop.global_crops": (1, 16, False, False), "multicrop.local_crops": (0, 64, False, False),
    "multicrop.local_size": (1, 4096, False, False),
    "multicrop.global_scale": _SCALE, "multicrop.local_scale": _SCALE, "multicrop.crop_ratio": _ABOVE_0,
    "multicrop.flip_p": _UNIT, "multicrop.jitter": _AT_LEAST_0, "multicrop.jitter_p": _UNIT,
    "multicrop.grayscale_p": _UNIT, "multicrop.blur_p": _UNIT, "multicrop.solarize_p": _UNIT,
    "head.out_dim": _DIM, "head.hidden_dim": _DIM, "head.bottleneck_dim": _DIM,
    "head.layers": (1, 16, False, False), "head.patch_out_dim": _DIM,
    "ibot.lambda1": _AT_LEAST_0, "ibot.lambda2": _AT_LEAST_0, "ibot.teacher_patch_temp": _ABOVE_0,
    "ibot.warmup_teacher_patch_temp": _ABOVE_0, "ibot.center_momentum_patch": _UNIT,
    "ibot.pred_ratio": _UNIT_OPEN_TOP, "ibot.pred_ratio_var": _UNIT_OPEN_TOP, "ibot.pred_aspect_min": _SCALE,
    "mae.mask_ratio": (0, 1, True, True), "mae.decoder_dim": _DIM, "mae.decoder_depth": _LAYERS,
    "mae.decoder_heads": (1, 1024, False, False),
}
METHOD_PAIRS = ("multicrop.global_scale", "multicrop.local_scale", "multicrop.crop_ratio")  # (min, max)
