"""What the ``slotmim-eval`` commands share: option types, error handling, progress, encoder loading, labels.

Every command module (:mod:`evals.cli`, :mod:`evals.manipulation.cli`) imports from here and nothing from
another command module, so the command modules form no import circle. The option types are
``typing.Annotated`` aliases: a command declares ``encoder: EncoderOpt`` instead of repeating the option's
flags and help text.
"""

from __future__ import annotations

import functools
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer
from rich.console import Console

from evals.errors import EvalInputError
from slotmim_data.errors import UserError
from slotmim_data.log import ProgressLines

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
    from slotmim_data.catalogs import data_root

    return data_root()


def default_results_dir() -> Path:
    return Path(os.environ.get("SLOTMIM_RESULTS", "runs/evals"))


def fail(message: str, code: int = 2) -> None:
    from rich.markup import escape

    from slotmim_data.cli import one_line

    console.print(f"[bold red]error:[/] {escape(one_line(message))}", highlight=False, soft_wrap=True, markup=True)
    raise typer.Exit(code)


# Options every command checks by the same rule before it runs (by parameter name; absent or None is fine).
POSITIVE_INTS = {"img_size", "batch_size", "limit", "limit_train", "limit_test", "num_images", "columns", "top", "k",
                 "num_prototypes", "threads", "steps", "eval_every", "eval_episodes", "demos_per_task", "every"}
NON_NEGATIVE_INTS = {"workers", "envs_per_worker"}
POSITIVE_FLOATS = {"temperature", "lr"}
NON_NEGATIVE_FLOATS = {"score_threshold"}
FRACTIONS = {"fraction"}  # mass kept per map: (0, 1]


def check_values(values: dict) -> None:
    """One-line :class:`EvalInputError` for a count below its minimum or a float outside its range (NaN too),
    before a command loads anything or writes a result."""
    import math

    for name, value in values.items():
        if value is None or isinstance(value, bool):
            continue
        flag = "--" + name.replace("_", "-")
        if name in POSITIVE_INTS and value < 1:
            hint = "; leave it out to use every image" if name.startswith("limit") else ""
            raise EvalInputError(f"{flag} must be a positive integer, got {value}{hint}")
        if name in NON_NEGATIVE_INTS and value < 0:
            raise EvalInputError(f"{flag} must be 0 or more, got {value}")
        if name in POSITIVE_FLOATS and not (math.isfinite(value) and value > 0):
            raise EvalInputError(f"{flag} must be a finite number above 0, got {value}")
        if name in NON_NEGATIVE_FLOATS and not (math.isfinite(value) and value >= 0):
            raise EvalInputError(f"{flag} must be a finite number of 0 or more, got {value}")
        if name in FRACTIONS and not (math.isfinite(value) and 0 < value <= 1):
            raise EvalInputError(f"{flag} is the share of attention/assignment mass kept per map: a number in (0, 1], "
                                 f"got {value}")


def friendly(fn: Callable) -> Callable:
    """Turn user errors (EvalInputError, the shared layer's catalog/config errors, the simulators' setup
    errors: all :class:`slotmim_data.errors.UserError`) into one line + exit 2, also when a test invokes the
    typer app directly."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from slotmim_data.log import setup_logging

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
    (:class:`slotmim_data.log.ProgressLines`: one every $SLOTMIM_PROGRESS_EVERY seconds, 10 by default, and a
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


def load_encoder(encoder: str, img_size: int, device: str, threads: Optional[int]):
    import torch

    from evals.encoders import load_encoder as load

    if threads:
        torch.set_num_threads(threads)
    return load(encoder, device=device, img_size=img_size)


def labels(enc, method: Optional[str], pretrain_dataset: Optional[str]) -> tuple[str, str]:
    """(method, pre-training dataset) labels of an encoder's results."""
    from evals.results import infer_method

    # A random init was trained on nothing; a checkpoint records its catalog's recipe (slotmim-train). A method
    # or dataset the file does not state is "unknown" (the report keeps each such encoder in its own row).
    default = "none" if enc.info.get("init") == "random" else "unknown"
    return method or infer_method(enc.describe()), pretrain_dataset or enc.info.get("pretrain_dataset") or default
