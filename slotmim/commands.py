"""What ``slotmim-train`` and ``slotmim-train export`` do once their options are read: the bodies behind
:mod:`slotmim.cli`.

This module imports the loader, the training loop and the exporter (torch, timm) at the top; :mod:`slotmim.cli`
imports it only when a command runs, so ``slotmim-train --help`` and a bad option never load torch.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Optional

from slotmim import train as training
from slotmim.config import Config
from slotmim.export import export_teacher
from slotmim.loader import open_catalog

PROG = "slotmim-train"  # as slotmim.cli.PROG (this module cannot import the front: no circle)


def train(catalog: str, configure: Callable[[str, int], Config], preset_given: bool, out: Optional[Path],
          resume: bool, stop_at: Optional[int], allow_other_catalog: bool) -> None:
    """Open ``catalog``, make the run's config from its name and size (``configure``: the command line's preset,
    overrides and lengths) and train."""
    opened = open_catalog(catalog)
    cfg = configure(opened.name, opened.num_rows)
    if not preset_given:
        print(f"{PROG}: no --preset given; using {cfg.preset} for {opened.num_rows:,} images in {opened.name}",
              file=sys.stderr)
    out = out or Path("runs") / f"{cfg.preset}-{opened.name}"
    summary = training.train(cfg, str(opened.path), out, resume=resume, stop_at=stop_at,  # looked up per call
                             allow_other_catalog=allow_other_catalog)
    if summary and os.environ.get("RANK", "0") == "0":
        print(f"{PROG}: step {summary['step']} loss {summary['loss']:.4f} -> {out / 'checkpoints' / 'last.pt'}")


def export(checkpoint: Path, out: Path) -> None:
    backbone, heads = export_teacher(checkpoint, out)
    print(f"{PROG}: wrote {backbone}" + (f" and {heads}" if heads else ""))
