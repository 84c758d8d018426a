"""DINO's config side: its `[head]` section (iBOT's head too) and its settings check, which iBOT's runs
first. It trains on `[multicrop]`'s crops (`slotmim.method_config.multicrop`); the method itself is
`slotmim.methods.dino`. Defaults are main_dino.py's."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from slotmim.errors import SlotMIMError
from slotmim.method_config.base import DIM, HEAD_LAYERS, METHOD_CHECKS, check_vit_grid, register_section
from slotmim.method_config.multicrop import POS_INTERPS
from slotmim_core.tomlcfg import ranged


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


register_section("head", HeadConfig)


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
