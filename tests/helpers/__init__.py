"""Helpers the test modules import (never import conftest): the repository root, the console scripts'
folder and a runner for the CLIs as real processes. The data generators live next to this module:
sources_raw (raw trees of every source), synthetic_video (barcoded H.264 and an Ego4D tree), voc_trees (VOC
trees with known masks), slotmim_catalogs (tiny catalogs for the trainer), metaworld_demos (the tiny
Meta-World demo catalog), serve_data (output roots for the viewer), reference_formats (released weight
files), slurm_cluster (a private one-node SLURM)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def run_cli(*args: str, cwd: Path | None = None, env: dict | None = None, check: bool = True,
            tool: str = "builders") -> subprocess.CompletedProcess:
    full_env = {**os.environ, "COLUMNS": "200", **(env or {})}
    full_env = {k: v for k, v in full_env.items() if v is not None}  # None unsets a variable
    proc = subprocess.run([str(BIN / tool), *args], cwd=cwd, env=full_env, capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise AssertionError(f"{tool} {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def without_coverage(env: dict | None = None) -> dict:
    """`env` (default: this process's) minus coverage's subprocess hand-off (scripts/coverage.sh). For a child
    run under a file-size limit (RLIMIT_FSIZE): coverage could not write its data file there, and its warning
    would be a second line on the stderr the test checks."""
    base = dict(os.environ if env is None else env)
    return {k: v for k, v in base.items() if k not in ("COVERAGE_PROCESS_CONFIG", "COVERAGE_PROCESS_START")}


def one_line_error(exc_type, fn, *args, **kwargs) -> str:
    """The message of the `exc_type` that fn(*args, **kwargs) raises, checked to be one line."""
    with pytest.raises(exc_type) as info:
        fn(*args, **kwargs)
    assert "\n" not in str(info.value)
    return str(info.value)
