"""The study folder and its one state file.

    STUDY/catalogs/ runs/ results/ report/ logs/   what the cells write (folders named after cell keys)
    STUDY/cells/<key>.json                         one marker per cell, written by the process that runs it
    STUDY/study.json                               cells, digests, states, timings: the markers gathered

A cell's marker is written atomically by whoever runs it (a local child process or a SLURM job on another
node): ``running`` with its digest when it starts, ``done`` (with seconds and outputs) or ``failed`` (one line)
when it ends. ``study.json`` is rewritten atomically from the markers by the command that plans or runs. A cell
is *done* when its marker says done with the current digest and its output exists; *stale* when it holds output
of another digest; *todo* otherwise (``failed`` and ``interrupted`` say why it is still to do).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from slotmim_core.atomic import pid_alive, write_json_atomic
from slotmim_core.catalogs import is_finished

from .cells import Cell, Graph, safe
from .config import StudyError

SCHEMA = "slotmim-study/v1"
FOLDERS = ("catalogs", "runs", "results", "report", "logs", "cells")


def marker_path(study_dir: Path, key: str) -> Path:
    return study_dir / "cells" / f"{safe(key.replace('/', '__'))}.json"


def log_path(study_dir: Path, key: str) -> Path:
    return study_dir / "logs" / f"{safe(key.replace('/', '__'))}.log"


def read_marker(study_dir: Path, key: str) -> dict[str, Any] | None:
    try:
        data = json.loads(marker_path(study_dir, key).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_marker(study_dir: Path, key: str, **fields: Any) -> dict:
    path = marker_path(study_dir, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"key": key, "host": socket.gethostname(), "pid": os.getpid(), **fields}
    write_json_atomic(path, data)
    return data


def output_exists(study_dir: Path, cell: Cell) -> bool:
    path = study_dir / cell.out
    if cell.kind in ("build", "demos"):
        return is_finished(path)
    if cell.kind == "train":
        return (path / "checkpoints" / "last.pt").is_file()
    if cell.kind == "eval" and cell.eval_kind == "manipulation":
        return path.is_dir() and any(path.rglob("*.json"))
    return path.is_file()


def cell_state(study_dir: Path, cell: Cell) -> tuple[str, str]:
    """(state, note): done / stale / todo (note: failed, interrupted, resumable ...)."""
    marker = read_marker(study_dir, cell.key)
    if marker is None:
        return ("stale", "output of an unknown run") if output_exists(study_dir, cell) else ("todo", "")
    if marker.get("digest") != cell.digest:
        return "stale", "inputs changed"
    state = marker.get("state")
    if state == "done":
        return ("done", "") if output_exists(study_dir, cell) else ("todo", "output missing")
    if state == "failed":
        return "todo", f"failed: {marker.get('error', '')}"
    if state == "running":
        note = "running" if _alive(marker) else "interrupted"
        if cell.kind == "train" and output_exists(study_dir, cell):
            note += ", resumes from its checkpoint"
        return "todo", note
    return "todo", ""


def _alive(marker: dict) -> bool:
    if marker.get("host") != socket.gethostname():
        return True  # a SLURM job elsewhere: trust the marker
    return pid_alive(int(marker.get("pid", 0)))


def write_study_json(study_dir: Path, graph: Graph, extra: dict | None = None) -> Path:
    cells = []
    for cell in graph.cells.values():
        state, note = cell_state(study_dir, cell)
        marker = read_marker(study_dir, cell.key) or {}
        cells.append({"key": cell.key, "kind": cell.kind, "digest": cell.digest, "deps": cell.deps,
                      "aliases": cell.aliases, "out": cell.out, "state": state, "note": note,
                      "cost": cell.cost, "cost_unit": cell.cost_unit,
                      "started": marker.get("started"), "finished": marker.get("finished"),
                      "seconds": marker.get("seconds"), "log": marker.get("log"),
                      "executor": marker.get("executor")})
    payload = {"schema": SCHEMA, "study": graph.study.name, "study_file": str(graph.study.path),
               "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **(extra or {}), "cells": cells}
    return write_json_atomic(study_dir / "study.json", payload)


def prepare(study_dir: Path) -> None:
    for name in FOLDERS:
        (study_dir / name).mkdir(parents=True, exist_ok=True)


@contextlib.contextmanager
def locked(study_dir: Path):
    """One `run` per study folder at a time (an OS lock; a second one names the holder, exit 2)."""
    study_dir.mkdir(parents=True, exist_ok=True)
    path = study_dir / ".lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = Path(path).read_text().strip() or "another process"
            raise StudyError(f"{study_dir} is being run by {holder}; wait for it or pass another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}".encode())
        yield
    finally:
        os.close(fd)
