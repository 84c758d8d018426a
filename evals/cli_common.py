"""What the ``slotmim-eval`` commands share: option types, error handling, progress, labels.

Every command module (:mod:`evals.cli`, :mod:`evals.manipulation.cli`) imports from here and nothing from
another command module, so the command modules form no import circle. The option types are
``typing.Annotated`` aliases: a command declares ``encoder: EncoderOpt`` instead of repeating the option's
flags and help text.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer
from rich.console import Console
from rich.markup import escape

from evals.errors import EvalInputError
from evals.results import infer_method
from slotmim_core.catalogs import data_root
from slotmim_core.cli import one_line
from slotmim_core.errors import UserError
from slotmim_core.log import ProgressLines, setup_logging
from slotmim_core.tomlcfg import Range, field_range, ranged

console = Console(stderr=True)

ENCODER_HELP = ("encoder spec: timm:<arch>, timm:<arch>@<weights file>, slotmim:<run|checkpoint|export> "
                "(see `slotmim-eval encoders`)")

# ---------------------------------------------------------------------- option types
EncoderOpt = Annotated[str, typer.Option("--encoder", "-e", help=ENCODER_HELP)]
MethodOpt = Annotated[Optional[str], typer.Option(
    help="method label for reports [default: slotmim / random-init / weights file stem]")]
PretrainDatasetOpt = Annotated[Optional[str], typer.Option(
    help="pre-training dataset label for reports, e.g. coco-plus [default: the checkpoint's recipe]")]
SeedOpt = Annotated[Optional[int], typer.Option(help="pre-training seed label for reports")]
DeviceOpt = Annotated[str, typer.Option(help="torch device: cpu, cuda, cuda:1, ...")]
ThreadsOpt = Annotated[Optional[int], typer.Option(help="torch intra-op threads")]
ImgSizeOpt = Annotated[int, typer.Option(help="encoder input size; images are resized to it")]
BatchSizeOpt = Annotated[int, typer.Option(help="images per encoder batch")]
WorkersOpt = Annotated[int, typer.Option(help="DataLoader worker processes for JPEG/PNG decoding")]
LimitOpt = Annotated[Optional[int], typer.Option(help="only the first N selected images")]
MapsOpt = Annotated[Literal["auto", "attention", "prototypes"], typer.Option(
    help="auto (prototypes for SlotMIM, else attention), attention or prototypes")]
FractionOpt = Annotated[Optional[float], typer.Option(
    help="mass kept per map [default: 0.9 heads, 0.99 prototypes]")]


def default_data_root() -> Path:
    return data_root()


def default_results_dir() -> Path:
    return Path(os.environ.get("SLOTMIM_RESULTS", "runs/evals"))


def fail(message: str, code: int = 2) -> None:
    console.print(f"[bold red]error:[/] {escape(one_line(message))}", highlight=False, soft_wrap=True, markup=True)
    raise typer.Exit(code)


# The ranges of the numeric options the commands share, by kind (the message wording goes with the kind).
POSITIVE_INT = Range(1, None)
NON_NEGATIVE_INT = Range(0, None)
POSITIVE_FLOAT = Range(0, None, low_open=True)
NON_NEGATIVE_FLOAT = Range(0, None)
FRACTION = Range(0, 1, low_open=True)  # mass kept per map: (0, 1]


@dataclass
class CommandOptions:
    """The numeric options of the ``slotmim-eval`` commands (and ``slotmim-eval manipulation``), each with its
    range next to it (:func:`slotmim_core.tomlcfg.ranged`). A command's options of these names are checked
    before it runs (:func:`check_values`); absent or None is fine."""

    img_size: Optional[int] = ranged(None, POSITIVE_INT)
    batch_size: Optional[int] = ranged(None, POSITIVE_INT)
    limit: Optional[int] = ranged(None, POSITIVE_INT)
    limit_train: Optional[int] = ranged(None, POSITIVE_INT)
    limit_test: Optional[int] = ranged(None, POSITIVE_INT)
    num_images: Optional[int] = ranged(None, POSITIVE_INT)
    columns: Optional[int] = ranged(None, POSITIVE_INT)
    top: Optional[int] = ranged(None, POSITIVE_INT)
    k: Optional[int] = ranged(None, POSITIVE_INT)
    num_prototypes: Optional[int] = ranged(None, POSITIVE_INT)
    threads: Optional[int] = ranged(None, POSITIVE_INT)
    steps: Optional[int] = ranged(None, POSITIVE_INT)
    eval_every: Optional[int] = ranged(None, POSITIVE_INT)
    eval_episodes: Optional[int] = ranged(None, POSITIVE_INT)
    demos_per_task: Optional[int] = ranged(None, POSITIVE_INT)
    every: Optional[int] = ranged(None, POSITIVE_INT)
    workers: Optional[int] = ranged(None, NON_NEGATIVE_INT)
    envs_per_worker: Optional[int] = ranged(None, NON_NEGATIVE_INT)
    temperature: Optional[float] = ranged(None, POSITIVE_FLOAT)
    lr: Optional[float] = ranged(None, POSITIVE_FLOAT)
    score_threshold: Optional[float] = ranged(None, NON_NEGATIVE_FLOAT)
    fraction: Optional[float] = ranged(None, FRACTION)


_OPTION_TYPES = {f.name: str(f.type) for f in dataclasses.fields(CommandOptions)}


def _out_of_range(flag: str, rule: Range, integer: bool, value) -> str:
    if rule == FRACTION:
        return f"{flag} is the share of attention/assignment mass kept per map: a number in (0, 1], got {value}"
    if integer:
        return f"{flag} must be {'a positive integer' if rule.low == 1 else '0 or more'}, got {value}"
    return f"{flag} must be a finite number {'above 0' if rule.low_open else 'of 0 or more'}, got {value}"


def check_values(values: dict) -> None:
    """One-line :class:`EvalInputError` for a command option outside its :class:`CommandOptions` range (a count
    below its minimum, a float outside its range, NaN too), before a command loads anything or writes a result."""
    for name, value in values.items():  # in the command's own order: its first bad option is named
        if name not in _OPTION_TYPES or value is None or isinstance(value, bool):
            continue
        rule = field_range(CommandOptions, name)
        if not rule.contains(value):
            message = _out_of_range("--" + name.replace("_", "-"), rule, "int" in _OPTION_TYPES[name], value)
            if name.startswith("limit"):
                message += "; leave it out to use every image"
            raise EvalInputError(message)


def friendly(fn: Callable) -> Callable:
    """Turn user errors (EvalInputError, the shared layer's catalog/config errors, the simulators' setup
    errors: all :class:`slotmim_core.errors.UserError`) into one line + exit 2, also when a test invokes the
    typer app directly."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        setup_logging()
        try:
            check_values(kwargs)
            return fn(*args, **kwargs)
        except UserError as exc:
            fail(str(exc))
        except ImportError as exc:
            if "slotmim" in str(exc):
                fail(f"the slotmim package is not importable ({exc})")
            raise

    return wrapper


def slug(text: str) -> str:
    text = re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-")
    return text[-80:] or "encoder"


def split_list(text: Optional[str], cast=str) -> Optional[list]:
    """"a,b,c" -> [a, b, c] (None stays None); a bad item is a one-line error."""
    if text is None:
        return None
    try:
        return [cast(part.strip()) for part in text.split(",") if part.strip()]
    except ValueError:
        raise EvalInputError(f"expected a comma-separated list, got {text!r}") from None


class Progress:
    """Progress of a command's phases on stderr, with an ETA: a rich bar per phase at a terminal; plain lines
    (:class:`slotmim_core.log.ProgressLines`: one every $SLOTMIM_PROGRESS_EVERY seconds, 10 by default, and a
    final one per phase) when stderr is not a terminal."""

    def __init__(self, terminal: Optional[bool] = None) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        from rich.progress import Progress as RichProgress

        self.terminal = sys.stderr.isatty() if terminal is None else terminal
        self.bar = RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=console,
                                transient=True, disable=not self.terminal)
        self.tasks: dict[str, int] = {}
        self.lines: dict[str, ProgressLines] = {}

    def __enter__(self) -> "Progress":
        self.bar.start()
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.bar.stop()
        for line in self.lines.values():
            if exc_type is None:  # no "done" line for a phase an error cut short
                line.finish()

    def callback(self, name: str, unit: str = "img") -> Callable[[int, int], None]:
        """``update(done, total)`` for the phase ``name``."""

        def update(done: int, total: int) -> None:
            if not self.terminal:
                line = self.lines.setdefault(name, ProgressLines(name, total, unit=unit))
                line.update(done, total)
                if total and done >= total:
                    line.finish()
                return
            if name not in self.tasks:
                self.tasks[name] = self.bar.add_task(name, total=total)
            self.bar.update(self.tasks[name], completed=done)

        return update


def labels(enc, method: Optional[str], pretrain_dataset: Optional[str]) -> tuple[str, str]:
    """(method, pre-training dataset) labels of an encoder's results."""
    # A random init was trained on nothing; a checkpoint records its catalog's recipe (slotmim-train). A method
    # or dataset the file does not state is "unknown" (the report keeps each such encoder in its own row).
    default = "none" if enc.info.get("init") == "random" else "unknown"
    return method or infer_method(enc.describe()), pretrain_dataset or enc.info.get("pretrain_dataset") or default
