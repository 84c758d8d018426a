"""The multi-crop loader's `[multicrop]` section (`slotmim.multicrop`): DINO's and iBOT's crops, and MAE's one
crop. Its defaults are main_dino.py's, except `local_crops` = 10 (iBOT's README ViT-S command; DINO's default
is 8); the presets restate every value with its source."""

from __future__ import annotations

from dataclasses import dataclass

from slotmim.method_config.base import ABOVE_0, AT_LEAST_0, SCALE, UNIT, register_section
from slotmim_core.tomlcfg import Range, ranged

# position embeddings of crops off the img_size grid (`slotmim.layers.add_pos_embed`)
POS_INTERPS = ("dino", "timm")


@dataclass(slots=True)
class MultiCropConfig:
    """DINO/iBOT multi-crop (and MAE's single crop): crop counts, sizes, scales, photometric ops.

    The photometric tuples are indexed (global crop 1, global crop 2, local crops), DINO's
    DataAugmentationDINO: blur p 1.0 / 0.1 / 0.5, solarisation p 0 / 0.2 / 0.
    """

    global_crops: int = ranged(2, Range(1, 16))
    local_crops: int = ranged(10, Range(0, 64))
    local_size: int = ranged(96, Range(1, 4096))  # global crops use model.img_size
    global_scale: tuple[float, float] = ranged((0.4, 1.0), SCALE, pair=True)  # DINO main_dino.py defaults
    local_scale: tuple[float, float] = ranged((0.05, 0.4), SCALE, pair=True)
    crop_ratio: tuple[float, float] = ranged((3 / 4, 4 / 3), ABOVE_0, pair=True)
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


register_section("multicrop", MultiCropConfig)
