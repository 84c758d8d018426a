"""The builder's terminal output: the stderr and stdout consoles, the one-line ``error:`` exit, and the build's
progress reporters (rich bars at a terminal, plain lines elsewhere). Light (rich only): the command line's
front (:mod:`builders.cli`) and its bodies (:mod:`builders.commands`) both print through it."""

from __future__ import annotations

import sys

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from slotmim_core.log import ProgressLines

console = Console(stderr=True, soft_wrap=True)  # messages stay whole lines in a log file or a pipe
out_console = Console()


def fail(message: str, code: int = 2) -> None:
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)  # text, not markup
    raise typer.Exit(code)


class RateColumn(ProgressColumn):
    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        return Text(f"{speed:,.0f} img/s" if speed else "- img/s", style="progress.data.speed")


class RichReporter:
    def __init__(self):
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), RateColumn(), TimeElapsedColumn(), TextColumn("ETA"),
                                 TimeRemainingColumn(), console=console, transient=False)
        self.task = None

    def __enter__(self):
        self.progress.start()
        return self

    def __exit__(self, *exc):
        self.progress.stop()

    def phase(self, name, total=None):
        self.task = self.progress.add_task(name, total=total)

    def advance(self, n):
        if self.task is not None and n:
            self.progress.advance(self.task, n)

    def done(self):
        if self.task is not None:
            t = self.progress.tasks[self.task]
            self.progress.update(self.task, total=t.completed)
            self.progress.stop_task(self.task)

    def message(self, text):
        self.progress.console.print(text)


class PlainReporter:
    """The build's progress as plain lines (stderr is not a terminal): one line every
    $SLOTMIM_PROGRESS_EVERY seconds (10) per phase with count, rate and ETA, and a final line per phase."""

    def __init__(self):
        self.current: ProgressLines | None = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:  # no "done" line for a phase an error or Ctrl-C cut short
            self.done()

    def phase(self, name, total=None):
        self.done()
        self.current = ProgressLines(name, total)

    def advance(self, n):
        if self.current is not None and n:
            self.current.advance(n)

    def done(self):
        if self.current is not None:
            self.current.finish()
            self.current = None

    def message(self, text):
        print(text, file=sys.stderr, flush=True)


def reporter() -> RichReporter | PlainReporter:
    """Rich bars at a terminal; plain lines (nothing cut to a width) in a log file, a pipe or CI."""
    return RichReporter() if console.is_terminal else PlainReporter()
