"""The ``slotmim-eval`` command line: objectness, kbar, knn, maps, segments, report, encoders.

Every evaluation writes one result JSON (schema in docs/evals.md, :mod:`evals.results`); ``report`` turns a
folder of them into tables and the objectness-vs-success scatter. Bad input ends with one ``error:`` line and
exit status 2.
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
    Progress,
    SeedOpt,
    ThreadsOpt,
    WorkersOpt,
    console,
    default_data_root,
    default_results_dir,
    friendly,
    slug,
)
from evals.cli_common import labels as _labels
from evals.cli_common import load_encoder as _load
from evals.errors import EvalInputError
from evals.manipulation.cli import app as manipulation_app
from evals.manipulation.cli import robot_objectness_command
from evals.report import build_report
from evals.results import make_record, write_result
from slotmim_core.cli import App

app = App(
    no_args_is_help=True,
    help="Evaluate frozen encoders: VOC objectness (Jaccard, K̄), weighted k-NN, manipulation, pictures, reports.",
)


# ---------------------------------------------------------------------- commands
@app.command("encoders")
def encoders_command() -> None:
    """List the encoder kinds the registry resolves, with examples."""
    from evals.encoders import list_encoder_kinds  # start-up time: loads torch (slotmim-eval --help stays fast)

    for kind, description in list_encoder_kinds().items():
        typer.echo(f"{kind:<8} {description}")
    typer.echo("examples: timm:vit_small_patch16_224   timm:vit_base_patch16_224@weights/dino_vitb16.pth   "
               "slotmim:runs/cocoplus/checkpoints/last.pt")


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
    from evals.objectness import (  # start-up time: loads torch (slotmim-eval --help stays fast)
        evaluate_objectness,
        objectness_records,
    )
    from evals.voc import VOCSegmentation  # start-up time: loads torch (slotmim-eval --help stays fast)

    dataset = VOCSegmentation(voc_root or default_data_root(), split=split, size=img_size, limit=limit)
    enc = _load(encoder, img_size, device, threads)
    method, pretrain_dataset = _labels(enc, method, pretrain_dataset)
    with Progress() as progress:
        result = evaluate_objectness(enc, dataset, maps=maps, fraction=fraction, batch_size=batch_size, workers=workers,
                                     score_threshold=score_threshold, temperature=temperature,
                                     progress=progress.callback(f"objectness {split}"))
    task = f"voc2012-{split}"
    records = objectness_records(result, encoder, method=method, pretrain_dataset=pretrain_dataset, task=task,
                                 seed=seed)
    out = out or default_results_dir() / f"objectness-{slug(encoder)}.json"
    details = result.to_dict(with_per_image=per_image)
    write_result(out, "objectness", records, encoder_info=enc.describe(), details=details,
                 config={"voc_root": str(dataset.root), "split": split, "img_size": img_size, "maps": maps,
                         "fraction": result.fraction, "score_threshold": score_threshold, "temperature": temperature,
                         "limit": limit})
    typer.echo(
        f"{encoder}: Jaccard {result.jaccard:.2f} (void-buggy {result.jaccard_void_bug:.2f}), per-instance "
        f"{result.instance_jaccard:.2f} ({result.instance_jaccard_void_bug:.2f}) over {result.num_images} images, "
        f"{'prototype' if result.map_kind == 'prototypes' else 'attention'} maps, mass {result.fraction}"
        + (f", eval-time K̄ {result.kbar:.2f}" if result.kbar is not None else "")
        + f"; {result.seconds:.1f} s, {result.images_per_s:.1f} img/s -> {out}"
    )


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
    from evals.catalogs import read_catalog  # start-up time: loads torch (slotmim-eval --help stays fast)
    from evals.objectness import kbar_over_catalog  # start-up time: loads torch (slotmim-eval --help stays fast)

    rows = read_catalog(catalog, where=where, limit=limit)
    enc = _load(encoder, img_size, device, threads)
    method, pretrain_dataset = _labels(enc, method, pretrain_dataset)
    with Progress() as progress:
        stats = kbar_over_catalog(enc, rows, batch_size, workers, progress.callback("K̄"))
    task = rows.path.parent.name
    record = make_record("kbar", encoder, "kbar", stats["kbar"], method=method, pretrain_dataset=pretrain_dataset,
                         task=task, seed=seed, unit="count", num_items=stats["num_images"], kbar_stage="eval")
    out = out or default_results_dir() / f"kbar-{slug(task)}-{slug(encoder)}.json"
    write_result(out, "kbar", [record], encoder_info=enc.describe(), details=stats,
                 config={"catalog": str(rows.path), "where": where, "limit": limit, "img_size": img_size})
    typer.echo(f"{encoder}: eval-time K̄ {stats['kbar']:.2f} (min {stats['kbar_min']}, max {stats['kbar_max']}) over "
               f"{stats['num_images']} images of {task} -> {out}")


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
    from evals.catalogs import read_catalog  # start-up time: loads torch (slotmim-eval --help stays fast)
    from evals.knn import evaluate_knn  # start-up time: loads torch (slotmim-eval --help stays fast)

    train_rows = read_catalog(train, require_labels=True, where=train_where, limit=limit_train)
    test_rows = read_catalog(test, require_labels=True, where=test_where, limit=limit_test)
    enc = _load(encoder, img_size, device, threads)
    method, pretrain_dataset = _labels(enc, method, pretrain_dataset)
    with Progress() as progress:
        result = evaluate_knn(enc, train_rows, test_rows, k=k, temperature=temperature, pool=pool,
                              batch_size=batch_size, workers=workers,
                              progress=lambda stage, done, total: progress.callback(f"features {stage}")(done, total))
    task = task or test_rows.path.parent.name
    common = dict(method=method, pretrain_dataset=pretrain_dataset, task=task, seed=seed, k=result.k, pool=pool,
                  temperature=temperature, num_items=result.num_test)
    records = [make_record("knn", encoder, "top1", result.top1, **common),
               make_record("knn", encoder, "top5", result.top5, **common)]
    out = out or default_results_dir() / f"knn-{slug(task)}-{slug(encoder)}.json"
    write_result(out, "knn", records, encoder_info=enc.describe(), details=result.to_dict(),
                 config={"train": str(train_rows.path), "test": str(test_rows.path), "train_where": train_where,
                         "test_where": test_where, "img_size": img_size})
    typer.echo(f"{encoder}: {result.k}-NN top-1 {result.top1:.2f}, top-5 {result.top5:.2f} ({pool} features, "
               f"{result.num_train} train / {result.num_test} test, {result.num_classes} classes) -> {out}")
    if result.test_unseen_labels:
        console.print(f"[yellow]note:[/] {result.test_unseen_labels} test images carry labels absent "
                      "from the train catalog (counted wrong)")


def _picture_images(voc_root: Optional[Path], catalog: Optional[Path], where: Optional[str], split: str,
                    num_images: int, img_size: int):
    """uint8 images (+ class masks for VOC) for the picture commands."""
    import torch

    if catalog is not None:
        from evals.catalogs import (  # start-up time: loads torch (slotmim-eval --help stays fast)
            CatalogImages,
            read_catalog,
        )

        ds = CatalogImages(read_catalog(catalog, where=where, limit=num_images), img_size)
        images = torch.stack([ds[i][1] for i in range(len(ds))])
        return images, None, list(ds.rows.ids)
    from evals.voc import VOCSegmentation  # start-up time: loads torch (slotmim-eval --help stays fast)

    ds = VOCSegmentation(voc_root or default_data_root(), split=split, size=img_size, limit=num_images)
    items = [ds[i] for i in range(len(ds))]
    return torch.stack([it[1] for it in items]), torch.stack([it[2] for it in items]), list(ds.ids)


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
    from evals.pictures import map_grid  # start-up time: loads torch (slotmim-eval --help stays fast)

    images, masks, ids = _picture_images(voc_root, catalog, where, split, num_images, img_size)
    enc = _load(encoder, img_size, device, threads)
    path = map_grid(enc, images, out, kind=maps, columns=columns, fraction=fraction, class_masks=masks, titles=ids)
    typer.echo(f"wrote {path}")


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
    from evals.pictures import prototype_segments  # start-up time: loads torch (slotmim-eval --help stays fast)

    images, _, ids = _picture_images(voc_root, catalog, where, split, num_images, img_size)
    enc = _load(encoder, img_size, device, threads)
    chosen = None
    if prototypes:
        try:
            chosen = [int(p) for p in prototypes.split(",") if p.strip()]
        except ValueError:
            raise EvalInputError(f"--prototypes {prototypes!r}: expected comma-separated integers") from None
    path = prototype_segments(enc, images, out, prototypes=chosen, num_prototypes=num_prototypes, top=top,
                              batch_size=batch_size)
    typer.echo(f"wrote {path}")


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
    from evals.convert import convert  # start-up time: loads torch (slotmim-eval --help stays fast)

    summary = convert(src, out, arch=arch, method=method, pretrain_dataset=pretrain_dataset)
    carried = "backbone" + (f" + projector + {summary['num_prototypes']} prototypes" if summary["heads"] else
                            " only (the source has no prototypes)")
    step = f", step {summary['step']}" if summary["step"] not in (None, "") else ""
    dropped = f"; dropped {', '.join(summary['dropped'])}" if summary["dropped"] else ""
    typer.echo(f"{src}: {summary['format_name']} (method {summary['method'] or 'unknown'}{step}) -> "
               f"{summary['folder'] or summary['backbone']}: {carried}{dropped}")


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
