"""SlotMIM's config side: its `[slotmim]` section (its loss settings, Sec. 4.2) and their checks. The model
(`[model]`), the two-view stream (`[mask]`, `[views]`) and the temperatures (`[loss]`) are shared sections of
`slotmim.config`; the method itself is `slotmim.methods.slotmim`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from slotmim.errors import SlotMIMError
from slotmim.method_config.base import ABOVE_0, AT_LEAST_0, DIM, METHOD_CHECKS, register_section
from slotmim_core.tomlcfg import Range, ranged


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


def check_section(cfg: Any, where: str) -> None:
    """The `[slotmim]` settings, checked on every config (as before the section existed, whatever the method)."""
    s = cfg.slotmim
    if s.teacher_assign not in ("center", "sinkhorn"):
        raise SlotMIMError(f"{where}: slotmim.teacher_assign must be 'center' or 'sinkhorn', "
                           f"got {s.teacher_assign!r}")
    if s.within_mean not in ("batch", "image"):
        raise SlotMIMError(f"{where}: slotmim.within_mean must be 'batch' or 'image', got {s.within_mean!r}")
    if not (s.use_within or s.use_cross or s.use_slot):
        raise SlotMIMError(f"{where}: every loss is switched off; enable one of "
                           "slotmim.use_within/use_cross/use_slot")
    if s.use_within and not cfg.mask.enabled:
        raise SlotMIMError(f"{where}: slotmim.use_within needs mask.enabled "
                           "(the within-view loss is computed on masked patches)")


register_section("slotmim", SlotMIMConfig, check=check_section, moved_from="loss")


@METHOD_CHECKS.register("slotmim", description="its [slotmim] section's checks (run on every config)")
def check_slotmim(cfg: Any, where: str) -> None:
    """Nothing beyond `check_section`, which runs on every config."""
