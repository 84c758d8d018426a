"""The ``slotmim-eval`` command line: objectness, kbar, knn, maps, segments, report, encoders.

Every evaluation writes one result JSON (schema in docs/evals.md, :mod:`evals.results`); ``report`` turns a
folder of them into tables and the objectness-vs-success scatter. Bad input ends with one ``error:`` line and
exit status 2.

This module is the commands' front: their options, help text and option checks. Each command's body is the
function of the same name in :mod:`evals.commands` (called with the command's options, ``**locals()``), which
loads torch and timm: it is imported when a command runs, so ``slotmim-eval --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import typer

from evals.cli_common import (
    BatchSizeOpt,
    DeviceOpt,
    EncoderOpt,
    FractionOpt,
    ImgSizeOpt,
    LimitOpt,
    MapsOpt,
    MethodOpt,
    PretrainDatasetOpt,
    SeedOpt,
    ThreadsOpt,
    WorkersOpt,
    friendly,
)
from evals.errors import EvalInputError
from evals.manipulation.cli import app as manipulation_app
from evals.manipulation.cli import robot_objectness_command
from evals.report import build_report
from slotmim_core.cli import App

app = App(
    no_args_is_help=True,
    help="Evaluate frozen encoders: VOC objectness (Jaccard, K̄), weighted k-NN, manipulation, pictures, reports.",
)


def commands():
    """:mod:`evals.commands`, the commands' bodies (each command below calls its function of the same name)."""
    from evals import commands  # start-up time: it loads torch and timm; `slotmim-eval --help` must not

    return commands


# ---------------------------------------------------------------------- commands
@app.command("encoders")
def encoders_command() -> None:
    """List the encoder kinds the registry resolves, with examples."""
    commands().encoders()


@app.command("objectness")
@friendly
def objectness_command(
    encoder: EncoderOpt,
    voc_root: Path = typer.Option(None, "--voc-root",
                                  help="data root holding voc/VOCdevkit/VOC2012 (or that folder itself) "
                                       "[default: $SLOTMIM_DATA or datasets]"),
    split: str = typer.Option("val", help="ImageSets/Segmentation split"),
    img_size: int = typer.Option(224, help="images and masks are resized to this square size"),
    maps: MapsOpt = "auto",
    fraction: FractionOpt = None,
    score_threshold: float = typer.Option(
        1.0, help="prototype maps: minimum assignment mass (in patches) to be a candidate"),
    temperature: float = typer.Option(0.07, help="prototype maps: softmax temperature over prototypes"),
    batch_size: BatchSizeOpt = 32,
    workers: WorkersOpt = 0,
    limit: LimitOpt = None,
    method: MethodOpt = None,
    pretrain_dataset: PretrainDatasetOpt = None,
    seed: SeedOpt = None,
    out: Optional[Path] = typer.Option(None, help="result JSON [default: runs/evals/objectness-<encoder>.json]"),
    per_image: bool = typer.Option(False, help="also store per-image Jaccard in the result file"),
    device: DeviceOpt = "cpu",
    threads: ThreadsOpt = None,
) -> None:
    """Jaccard index of attention heads / prototype maps on Pascal VOC 2012 (void-correct and void-buggy)."""
    commands().objectness(**locals())


@app.command("kbar")
@friendly
def kbar_command(
    encoder: EncoderOpt,
    catalog: Path = typer.Option(..., help="catalog folder (DIR/<recipe>) or its catalog.parquet"),
    where: Optional[str] = typer.Option(None, help="SQL filter over catalog columns, e.g. \"source = 'coco'\""),
    limit: LimitOpt = None,
    img_size: ImgSizeOpt = 224,
    batch_size: BatchSizeOpt = 32,
    workers: WorkersOpt = 0,
    method: MethodOpt = None,
    pretrain_dataset: PretrainDatasetOpt = None,
    seed: SeedOpt = None,
    out: Optional[Path] = typer.Option(None, help="result JSON [default: runs/evals/kbar-<encoder>.json]"),
    device: DeviceOpt = "cpu",
    threads: ThreadsOpt = None,
) -> None:
    """Eval-time K̄: active prototypes per image of a frozen SlotMIM encoder over any catalog. (The paper's
    Tables 3/5 K̄ is training-time: the running mean slotmim-train logs over training crops.)"""
    commands().kbar(**locals())


@app.command("knn")
@friendly
def knn_command(
    encoder: EncoderOpt,
    train: Path = typer.Option(..., help="labelled train catalog (DIR/<recipe> or catalog.parquet)"),
    test: Path = typer.Option(..., help="labelled test catalog"),
    train_where: Optional[str] = typer.Option(None, help="SQL filter for the train catalog"),
    test_where: Optional[str] = typer.Option(None, help="SQL filter for the test catalog"),
    limit_train: Optional[int] = typer.Option(None, help="only the first N selected train images [default: all]"),
    limit_test: Optional[int] = typer.Option(None, help="only the first N selected test images [default: all]"),
    k: int = typer.Option(20, help="neighbours"),
    temperature: float = typer.Option(0.07, help="vote weight exp(similarity / T)"),
    pool: Literal["mean", "cls"] = typer.Option(
        "mean", help="mean (the reference's: global mean of the patch tokens, then the final norm) or cls "
                     "(the normed CLS token, DINO's k-NN)"),
    img_size: ImgSizeOpt = 224,
    batch_size: BatchSizeOpt = 64,
    workers: WorkersOpt = 0,
    method: MethodOpt = None,
    pretrain_dataset: PretrainDatasetOpt = None,
    seed: SeedOpt = None,
    task: Optional[str] = typer.Option(None, help="task label [default: the test catalog's folder name]"),
    out: Optional[Path] = typer.Option(None, help="result JSON [default: runs/evals/knn-<task>-<encoder>.json]"),
    device: DeviceOpt = "cpu",
    threads: ThreadsOpt = None,
) -> None:
    """Weighted k-NN (DINO voting) of frozen features with labelled train/test catalogs."""
    commands().knn(**locals())


@app.command("maps")
@friendly
def maps_command(
    encoder: EncoderOpt,
    voc_root: Optional[Path] = typer.Option(
        None, help="VOC tree to draw images (and masks) from [default: $SLOTMIM_DATA or datasets]"),
    catalog: Optional[Path] = typer.Option(None, help="draw images from a catalog instead of VOC"),
    where: Optional[str] = typer.Option(None, help="SQL filter for --catalog"),
    split: str = typer.Option("val"),
    num_images: int = typer.Option(6, help="rows of the grid"),
    maps: MapsOpt = "auto",
    columns: int = typer.Option(6, help="map columns per image (heads, or the heaviest prototypes)"),
    fraction: FractionOpt = None,
    img_size: ImgSizeOpt = 224,
    out: Path = typer.Option(Path("runs/evals/maps.png"), help="PNG to write"),
    device: DeviceOpt = "cpu",
    threads: ThreadsOpt = None,
) -> None:
    """PNG grid of attention / prototype maps over images (the paper's Fig. 1d and 4a)."""
    commands().maps(**locals())


@app.command("segments")
@friendly
def segments_command(
    encoder: EncoderOpt,
    voc_root: Optional[Path] = typer.Option(
        None, help="VOC tree to retrieve segments from [default: $SLOTMIM_DATA or datasets]"),
    catalog: Optional[Path] = typer.Option(None, help="retrieve from a catalog instead (e.g. COCO val2017)"),
    where: Optional[str] = typer.Option(None),
    split: str = typer.Option("val"),
    num_images: int = typer.Option(200, help="images searched"),
    prototypes: Optional[str] = typer.Option(None, help="comma-separated prototype indices [default: the most used]"),
    num_prototypes: int = typer.Option(8, help="columns when --prototypes is not given"),
    top: int = typer.Option(5, help="segments per prototype"),
    img_size: ImgSizeOpt = 224,
    batch_size: BatchSizeOpt = 32,
    out: Path = typer.Option(Path("runs/evals/segments.png")),
    device: DeviceOpt = "cpu",
    threads: ThreadsOpt = None,
) -> None:
    """Top segments retrieved per prototype (the paper's Fig. 4b)."""
    chosen = None
    if prototypes:
        try:
            chosen = [int(p) for p in prototypes.split(",") if p.strip()]
        except ValueError:
            raise EvalInputError(f"--prototypes {prototypes!r}: expected comma-separated integers") from None
    commands().segments(encoder, voc_root, catalog, where, split, num_images, chosen, num_prototypes, top, img_size,
                        batch_size, out, device, threads)


@app.command("convert")
@friendly
def convert_command(
    src: Path = typer.Argument(..., help="a CVMI-Lab SlotMIM ckpt_epoch_*.pth, a slotmim-train checkpoint or run "
                               "folder, an export, or a DINO / iBOT / MAE / DINOv2 / timm weights file"),
    out: Path = typer.Argument(..., help="export folder to write (config.json + model.safetensors "
                               "[+ model.heads.safetensors]); timm loads it as local-dir:OUT"),
    arch: Optional[str] = typer.Option(None, help="timm architecture of the backbone [default: from the file's "
                                       "own args and tensor shapes]"),
    method: MethodOpt = None,
    pretrain_dataset: PretrainDatasetOpt = None,
) -> None:
    """Convert a released or trained checkpoint into this project's export, prototypes included where it has them."""
    commands().convert(**locals())


@app.command("report")
@friendly
def report_command(
    results: list[Path] = typer.Argument(
        None, help="result JSON files or folders searched recursively [default: runs/]"),
    out: Path = typer.Option(Path("runs/report"), help="folder for report.md, CSV tables and the scatter PNG"),
    objectness_metric: Literal["jaccard_void_bug", "jaccard", "instance_jaccard", "instance_jaccard_void_bug"] = (
        typer.Option("jaccard_void_bug", help="x axis of the scatter: jaccard_void_bug (the reference formula, the "
                     "paper's Fig. 1b), jaccard (void-correct, ours), or their per-instance forms")),
    success_metric: Literal["success_rate", "success_rate_last"] = typer.Option(
        "success_rate", help="manipulation metric on the y axis (the best evaluation of each run, or the last)"),
) -> None:
    """Collect result JSONs into per-dataset tables (Markdown + CSV) and the objectness-vs-success scatter."""

    summary = build_report(results or [Path("runs")], out, objectness_metric=objectness_metric,
                           success_metric=success_metric)
    typer.echo(f"{summary['num_records']} records from {summary['num_files']} files -> {summary['markdown']}")
    if summary["skipped"]:
        typer.echo(f"skipped {len(summary['skipped'])} files that are not result files (listed in "
                   f"{summary['markdown'].name})")
    for line in summary["notes"]:
        typer.echo(line)


app.add_typer(manipulation_app, name="manipulation")
app.command("robot-objectness")(robot_objectness_command)
