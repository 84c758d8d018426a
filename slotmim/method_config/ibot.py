"""iBOT's config side: its `[ibot]` section (masked patch self-distillation, main_ibot.py / loader.py) and its
settings check (DINO's first: the same crops and head). The method itself is `slotmim.methods.ibot`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from slotmim.errors import SlotMIMError
from slotmim.method_config.base import ABOVE_0, AT_LEAST_0, METHOD_CHECKS, SCALE, UNIT, UNIT_OPEN_TOP, register_section
from slotmim.method_config.dino import check_multicrop
from slotmim_core.tomlcfg import ranged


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


register_section("ibot", IBOTConfig)


@METHOD_CHECKS.register("ibot")
def check_ibot(cfg: Any, where: str) -> None:
    check_multicrop(cfg, where)
    i = cfg.ibot
    if len(i.pred_ratio) != len(i.pred_ratio_var) or not i.pred_ratio:
        raise SlotMIMError(f"{where}: ibot.pred_ratio and ibot.pred_ratio_var need the same, non-zero length")
    if any(not 0 <= v <= r or r + v >= 1 for r, v in zip(i.pred_ratio, i.pred_ratio_var)):
        raise SlotMIMError(f"{where}: each ibot.pred_ratio r needs 0 <= var <= r and r + var < 1")
