"""The pre-training methods' config side, torch-free (`slotmim.config` imports it; the methods themselves are
`slotmim.methods`): one module per method, each declaring its own section(s), with the value ranges and
(min, max) pairs next to the fields, and its settings check, registered in `base.METHOD_SECTIONS` /
`base.METHOD_CHECKS` (the core's `Registry`). `slotmim.config.Config` holds one instance of every registered
section (`cfg.mae`, `[mae]` in presets, `--set mae.decoder_depth=4`); no table of methods is kept anywhere else.

    slotmim.py    [slotmim]    SlotMIM's loss settings (once in [loss]), checked on every config
    multicrop.py  [multicrop]  the multi-crop loader's crops (DINO, iBOT; MAE's one crop)
    dino.py       [head]       DINO's (and iBOT's) head; DINO's check
    ibot.py       [ibot]       iBOT's masked patch loss; iBOT's check
    mae.py        [mae]        MAE's encoder/decoder; MAE's check

They join the sections of `slotmim.config` that every method shares: the backbone (`model.*`), the
temperatures (`loss.*`), the two-view stream (`mask`, `views`), optimisation (`optim.*`;
`optim.freeze_prototypes_epochs` freezes DINO/iBOT's last head layer, their `freeze_last_layer`) and the run
(`train.*`). Adding a method: a module here (imported below) and one under `slotmim.methods`.
"""

from __future__ import annotations

from slotmim.method_config.base import (
    ABOVE_0,
    AT_LEAST_0,
    AT_LEAST_1,
    DIM,
    HEAD_LAYERS,
    LAYERS,
    MAX_DIM,
    METHOD_CHECKS,
    METHOD_SECTIONS,
    SCALE,
    UNIT,
    UNIT_OPEN_TOP,
    Section,
    arch_patch_size,
    check_vit_grid,
    model_patch_size,
    register_section,
)

# The member modules register their sections and checks when imported, here at the package's top. Their order
# is the order of the sections in a written config (`Config.to_dict`, every checkpoint's stored config): add a
# new method's module at the end.
# isort: off
from slotmim.method_config.slotmim import SlotMIMConfig
from slotmim.method_config.multicrop import POS_INTERPS, MultiCropConfig
from slotmim.method_config.dino import HeadConfig, check_multicrop
from slotmim.method_config.ibot import IBOTConfig, check_ibot
from slotmim.method_config.mae import MAEConfig, check_mae
# isort: on

__all__ = [
    "ABOVE_0", "AT_LEAST_0", "AT_LEAST_1", "DIM", "HEAD_LAYERS", "LAYERS", "MAX_DIM", "METHOD_CHECKS",
    "METHOD_SECTIONS", "POS_INTERPS", "SCALE", "UNIT", "UNIT_OPEN_TOP", "HeadConfig", "IBOTConfig", "MAEConfig",
    "MultiCropConfig", "Section", "SlotMIMConfig", "arch_patch_size", "check_ibot", "check_mae", "check_multicrop",
    "check_vit_grid", "model_patch_size", "register_section",
]
