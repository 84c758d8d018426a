"""The registries the methods' config sides register in, the value ranges their fields share with
`slotmim.config`, and the ViT-grid helpers their checks use. Torch-free: `slotmim.config` imports it.

    register_section("mae", MAEConfig)           # Config gets a [mae] section: presets, --set mae.x=..., cfg.mae

    @METHOD_CHECKS.register("mae")               # run by Config.validate when cfg.method == "mae"
    def check_mae(cfg, where): ...

A section's fields carry their ranges and (min, max) pairs next to them (`ranged(default, Range(...))`,
`ranged(..., pair=True)`: `slotmim_core.tomlcfg.check_ranges` / `check_pairs`).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from typing import Any

from slotmim.errors import SlotMIMError
from slotmim_core.registry import Registry
from slotmim_core.tomlcfg import Range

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

Check = Callable[[Any, str], None]  # (cfg: slotmim.config.Config, where) -> None, raising a one-line SlotMIMError


@dataclasses.dataclass(frozen=True)
class Section:
    """A config section a method brings: its dataclass (one instance in every `Config`, whichever method runs),
    a settings check run on every config after the shared sections' checks (None: its ranges say it all), and
    the shared section its keys sat in before it existed (`moved_from`: their old spelling keeps loading,
    `slotmim.config.MOVED_KEYS`)."""

    cls: type
    check: Check | None = None
    moved_from: str = ""


# The methods' sections, in the order a written config holds them (`Config.to_dict`): registration order.
METHOD_SECTIONS: Registry[Section] = Registry("section", error=SlotMIMError)

# Settings checks per method, beyond the ranges (each runs after `check_ranges`, for the config's method only).
# A method registered in `slotmim.methods` has its entry here (a test holds the two registries equal).
METHOD_CHECKS: Registry[Check] = Registry("method", error=SlotMIMError)


def register_section(name: str, cls: type, *, check: Check | None = None, moved_from: str = "",
                     description: str = "") -> type:
    """Register dataclass ``cls`` as the config section ``[name]`` (description: its docstring's first line)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"config section {name!r}: {cls!r} is not a dataclass")
    summary = description or (cls.__doc__ or "").strip().split("\n")[0]
    METHOD_SECTIONS.add(name, Section(cls, check, moved_from), summary)
    return cls


# ------------------------------------------------------------------------------------------ ViT grid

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
