"""MAE's config side: its `[mae]` section (models_mae.py, main_pretrain.py) and its settings check. It trains
on one `[multicrop]` crop per image; the method itself is `slotmim.methods.mae`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from slotmim.errors import SlotMIMError
from slotmim.method_config.base import DIM, LAYERS, METHOD_CHECKS, check_vit_grid, register_section
from slotmim_core.tomlcfg import Range, ranged


@dataclass(slots=True)
class MAEConfig:
    """MAE (models_mae.py, main_pretrain.py)."""

    mask_ratio: float = ranged(0.75, Range(0, 1, True, True))
    decoder_dim: int = ranged(512, DIM)
    decoder_depth: int = ranged(8, LAYERS)
    decoder_heads: int = ranged(16, Range(1, 1024))
    norm_pix_loss: bool = True


register_section("mae", MAEConfig)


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
