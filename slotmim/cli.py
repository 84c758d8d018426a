"""`slotmim-train`: train from a catalog, export a teacher, list presets (typer, like `builders` and `slotmim-eval`).

    slotmim-train --catalog PATH|RECIPE [--preset NAME|PATH.toml] [--out DIR] [--epochs N | --max-steps N]
                  [--batch-size B] [--resume] [--stop-at STEP] [--set SECTION.KEY=VALUE ...]
    slotmim-train export CKPT OUT        (a timm model folder; OUT.safetensors: the older file pair)
    slotmim-train presets

Runs the same under `torchrun --nproc_per_node N [--nnodes ...] -m slotmim ...`. Bad input ends with
one `slotmim-train: error: ...` line and exit status 2.

This module is the front (options, help text, option checks, the config from a preset and the command line);
the bodies are in :mod:`slotmim.commands`, imported when a command runs (it loads torch).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Optional

import typer

from slotmim.config import Config, list_presets, load_preset, parse_override
from slotmim.errors import SlotMIMError
from slotmim_core.cli import App

PROG = "slotmim-train"


def default_preset(catalog_name: str, num_rows: int) -> str:
    """The paper's setting for a catalog of this size (appendix A.1: epochs and C per data scale)."""
    if catalog_name.startswith("coco-plus"):
        return "slotmim-vitb16-coco-plus"
    if num_rows <= 500_000:
        return "slotmim-vitb16-241k"
    if num_rows <= 2_500_000:
        return "slotmim-vitb16-1.28m"
    return "slotmim-vitb16-4m"


def _presets_text() -> str:
    width = max(len(n) for n in list_presets())
    return "\n".join(f"  {name:<{width}}  {desc}" for name, desc in list_presets().items())


def commands():
    """:mod:`slotmim.commands`, the commands' bodies (training, export)."""
    from slotmim import commands  # start-up time: it loads torch and timm; `slotmim-train --help` must not

    return commands


app = App(
    help="SlotMIM pre-training of a timm ViT from a catalog (Parquet + webdataset shards).\n\n"
         "Without a subcommand it trains: slotmim-train --catalog demo --preset cpu-smoke --out runs/smoke",
)


def build_config(preset: Optional[str], overrides: list[str], epochs: Optional[float], max_steps: Optional[int],
                 batch_size: Optional[int], catalog_name: str, num_rows: int) -> Config:
    cfg = load_preset(preset or default_preset(catalog_name, num_rows))
    for text in overrides:
        cfg.update(parse_override(text), f"--set {text}")
    if epochs is not None:
        cfg.train.epochs, cfg.train.max_steps = epochs, None
    if max_steps is not None:
        cfg.train.max_steps = max_steps
    if batch_size is not None:
        cfg.train.batch_size = batch_size
    cfg.validate("command line")
    return cfg


@app.callback(invoke_without_command=True, epilog="presets:\n\n\b\n" + _presets_text())
def train_command(
    ctx: typer.Context,
    catalog: Optional[str] = typer.Option(
        None, "--catalog",
        help="catalog.parquet, its folder, or a recipe name under $SLOTMIM_CATALOGS (default ./catalogs)"),
    preset: Optional[str] = typer.Option(
        None, "--preset", metavar="NAME|PATH.toml",
        help="training preset: a name listed below or your own .toml (its base may name one of them) "
             "(default: the paper's ViT-B/16 setting for the catalog's size)"),
    out: Optional[Path] = typer.Option(
        None, "--out",
        help="run folder for checkpoints, metrics.jsonl, tensorboard/ (default runs/<preset>-<catalog>)"),
    epochs: Optional[float] = typer.Option(None, "--epochs", help="training length in epochs (schedules span it)"),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="training length in steps (schedules span it)"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="global batch size over all processes"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out from checkpoints/last.pt"),
    stop_at: Optional[int] = typer.Option(
        None, "--stop-at", metavar="STEP",
        help="end this invocation at global step STEP with a checkpoint, keeping the full run's schedules "
             "(for time-limited jobs)"),
    overrides: list[str] = typer.Option(
        [], "--set", metavar="SECTION.KEY=VALUE",
        help="override any preset value, e.g. --set model.img_size=96 (repeatable)"),
    allow_other_catalog: bool = typer.Option(
        False, "--allow-other-catalog",
        help="with --resume: continue the run on another catalog than it trained on (labelled OLD+NEW)"),
) -> None:
    """Train SlotMIM (the default command)."""
    if ctx.invoked_subcommand is not None:
        return
    if catalog is None:
        raise SlotMIMError("missing option '--catalog' (a catalog.parquet, its folder, or a recipe name)")
    if epochs is not None and max_steps is not None:
        raise SlotMIMError("--epochs and --max-steps are exclusive; pass one of them")
    if stop_at is not None and stop_at < 1:
        raise SlotMIMError(f"--stop-at must be a step of 1 or more, got {stop_at}")
    if allow_other_catalog and not resume:
        raise SlotMIMError("--allow-other-catalog only applies with --resume")
    commands().train(catalog, functools.partial(build_config, preset, overrides, epochs, max_steps, batch_size),
                     preset_given=bool(preset), out=out, resume=resume, stop_at=stop_at,
                     allow_other_catalog=allow_other_catalog)


@app.command("export")
def export_command(
    checkpoint: Path = typer.Argument(..., help="a training checkpoint, e.g. RUN/checkpoints/last.pt"),
    out: Path = typer.Argument(..., help="output folder (config.json + model.safetensors + model.heads.safetensors, "
                               "loadable with timm.create_model('local-dir:OUT', pretrained=True)); a name ending "
                               "in .safetensors writes the older file pair instead"),
) -> None:
    """Write the teacher backbone as a timm model folder (and its heads beside it)."""
    commands().export(checkpoint, out)


@app.command("presets")
def presets_command() -> None:
    """List training presets."""
    print(_presets_text())


def main(argv: list[str] | None = None) -> int:
    """`slotmim-train`'s entry point: the exit status (2 and one `slotmim-train: error: ...` line for bad input)."""
    return app.run(argv, prog_name=PROG)


if __name__ == "__main__":
    sys.exit(main())
