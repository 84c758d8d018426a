"""Step metrics to JSONL and TensorBoard, and a progress bar (or plain log lines off a terminal)."""

from __future__ import annotations

import json
import math
import resource
import sys
import time
from pathlib import Path
from typing import Any

import torch

from slotmim_core.log import clock


def memory_gb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    # peak resident set size of this process (Linux reports KiB)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


class RunningMean:
    """Mean of the values seen since the last reset (K-bar is reported this way, per epoch)."""

    def __init__(self, total: float = 0.0, count: int = 0):
        self.total, self.count = total, count

    def add(self, value: float) -> None:
        self.total += value
        self.count += 1

    @property
    def value(self) -> float:
        return self.total / self.count if self.count else math.nan

    def state(self) -> dict[str, float]:
        return {"total": self.total, "count": self.count}


class MetricsLog:
    """Rank 0 writes; other ranks get a no-op object with the same interface."""

    def __init__(self, out_dir: Path, enabled: bool, total_steps: int, start_step: int, log_every: int):
        self.enabled = enabled
        self.log_every = log_every
        self.total_steps = total_steps
        self.start_step, self.started = start_step, time.perf_counter()  # the ETA of plain lines
        self._tb = None
        self._file = None
        self._progress = None
        if not enabled:
            return
        self._file = open(out_dir / "metrics.jsonl", "a", buffering=1)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(out_dir / "tensorboard"), purge_step=start_step or None)
        except ImportError:  # tensorboard is a declared dependency; stay usable without it
            self._tb = None
        if sys.stderr.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._progress = Progress(
                TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                TimeRemainingColumn(), transient=False,
            )
            self._progress.start()
            self._task = self._progress.add_task("train", total=total_steps, completed=start_step, info="")

    def step(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self._file.write(json.dumps(record) + "\n")
        step = record["step"]
        if self._tb is not None:
            for key, value in record.items():
                if key != "step" and isinstance(value, (int, float)) and math.isfinite(value):
                    self._tb.add_scalar(f"train/{key}", value, step)
        info = f"loss {record['loss']:.3f}  {record['images_per_s']:.1f} img/s"
        if "kbar" in record:  # SlotMIM's objects per image
            info += f"  K̄ {record['kbar']:.1f}"
        if self._progress is not None:
            self._progress.update(self._task, completed=step, info=info)
        elif step % self.log_every == 0 or step == self.total_steps:
            elapsed = time.perf_counter() - self.started
            done = step - self.start_step
            eta = clock(elapsed / done * (self.total_steps - step)) if done > 0 else "-"
            print(f"step {step}/{self.total_steps}  {info}  lr {record['lr']:.2e}  elapsed {clock(elapsed)}  "
                  f"ETA {eta}", flush=True)

    def message(self, text: str) -> None:
        if not self.enabled:
            return
        if self._progress is not None:
            self._progress.console.print(text)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
        if self._tb is not None:
            self._tb.close()
        if self._file is not None:
            self._file.close()


class StepTimer:
    def __init__(self):
        self.last = time.perf_counter()

    def lap(self) -> float:
        now = time.perf_counter()
        elapsed, self.last = now - self.last, now
        return elapsed
