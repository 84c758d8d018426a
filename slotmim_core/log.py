"""Logging for the CLIs: library code logs through ``logging.getLogger(__name__)``; a CLI calls
:func:`setup_logging` once, which sends records to stderr, one line each (stdout stays for results)."""

from __future__ import annotations

import logging
import os
import sys
import time

_configured = False


class _Plain(logging.Formatter):
    """``warning: message`` (the level in lower case, as the CLIs' own error lines), or the bare message
    below WARNING; one record, one line: nothing wraps it at a terminal width."""

    def format(self, record: logging.LogRecord) -> str:
        message = super().format(record)
        return f"{record.levelname.lower()}: {message}" if record.levelno >= logging.WARNING else message


class _Stderr(logging.StreamHandler):
    """A handler on whatever ``sys.stderr`` is at the time of the record (pytest and redirections swap it)."""

    def __init__(self) -> None:
        super().__init__()

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # StreamHandler's constructor sets it; the property decides
        pass


def setup_logging(verbose: bool = False) -> None:
    """INFO (DEBUG with ``verbose`` or ``$SLOTMIM_LOG=debug``) for our packages, WARNING for everyone else;
    records go to stderr, one line each (``warning: ...``)."""
    global _configured
    level = logging.DEBUG if verbose or os.environ.get("SLOTMIM_LOG", "").lower() == "debug" else logging.INFO
    if not _configured:
        handler = _Stderr()
        handler.setFormatter(_Plain("%(message)s"))
        root = logging.getLogger()
        root.addHandler(handler)
        root.setLevel(logging.WARNING)
        _configured = True
    for name in ("builders", "slotmim", "evals", "slotmim_core"):
        logging.getLogger(name).setLevel(level)


# ---------------------------------------------------------------------- progress without a terminal
PROGRESS_EVERY_ENV = "SLOTMIM_PROGRESS_EVERY"  # seconds between plain progress lines (default 10)


def progress_every() -> float:
    """Seconds between two plain progress lines: ``$SLOTMIM_PROGRESS_EVERY``, else 10 (a bad value is 10)."""
    try:
        value = float(os.environ.get(PROGRESS_EVERY_ENV, "10"))
    except ValueError:
        return 10.0
    return value if value >= 0 else 10.0


def clock(seconds: float) -> str:
    """``h:mm:ss``, as rich's elapsed and remaining columns print it."""
    seconds = max(0, int(round(seconds)))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class ProgressLines:
    """One phase's progress as plain lines on stderr, for when stderr is not a terminal (a log file, a CI
    job, a pipe): ``NAME: 120/360 (33%), 40.1 img/s, elapsed 0:00:03, ETA 0:00:06``, at most one line every
    ``every`` seconds while the phase runs, and one final line (``done``) when it ends. Nothing is cut to a
    terminal's width."""

    def __init__(self, name: str, total: int | None = None, unit: str = "img", every: float | None = None,
                 stream=None, now=time.monotonic):
        self.name, self.total, self.unit = name, total, unit
        self.every = progress_every() if every is None else every
        self.stream, self.now = stream, now
        self.done_count = 0
        self.started = self.last = now()
        self.finished = False

    def update(self, done: int, total: int | None = None) -> None:
        """The count so far (and the total, when it becomes known)."""
        self.done_count = done
        if total is not None:
            self.total = total
        reached = bool(self.total) and done >= self.total  # the final line follows: no "100%" line before it
        if not reached and self.now() - self.last >= self.every:
            self._emit(final=False)

    def advance(self, n: int) -> None:
        self.update(self.done_count + n)

    def finish(self) -> None:
        """The final line of the phase (once)."""
        if not self.finished:
            self.finished = True
            self._emit(final=True)

    def line(self, final: bool = False) -> str:
        elapsed = self.now() - self.started
        rate = self.done_count / elapsed if elapsed > 0 else 0.0
        count = f"{self.done_count:,}" + (f"/{self.total:,}" if self.total else "")
        if self.total and not final:
            count += f" ({100 * self.done_count / self.total:.0f}%)"
        parts = [f"{self.name}: {count}"]
        if rate:
            parts.append(f"{rate:,.1f} {self.unit}/s")
        if final:
            parts.append(f"done in {clock(elapsed)}")
        else:
            parts.append(f"elapsed {clock(elapsed)}")
            if self.total and rate:
                parts.append(f"ETA {clock(max(0, self.total - self.done_count) / rate)}")
        return ", ".join(parts)

    def _emit(self, final: bool) -> None:
        self.last = self.now()
        print(self.line(final), file=self.stream or sys.stderr, flush=True)
