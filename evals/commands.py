"""What the ``slotmim-eval`` commands do once their options are read: the bodies behind :mod:`evals.cli`.

:mod:`evals.cli` declares each command (options, help text, option checks) and calls the function of the same
name here with its options. This module imports the evaluations (torch, timm) at the top; :mod:`evals.cli`
imports it only when a command runs, so ``slotmim-eval --help`` and a bad option never load torch.
:func:`load_encoder` is shared with :mod:`evals.manipulation.commands`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import torch
import typer

from evals.catalogs import CatalogImages, read_catalog
from evals.cli_common import Progress, console, default_data_root, default_results_dir, labels, slug
from evals.convert import convert as convert_checkpoint
from evals.encoders import list_encoder_kinds
from evals.encoders import load_encoder as load_spec
from evals.knn import evaluate_knn
from evals.objectness import evaluate_objectness, kbar_over_catalog, objectness_records
from evals.pictures import map_grid, prototype_segments
from evals.results import make_record, write_result
from evals.voc import VOCSegmentation


def load_encoder(encoder: str, img_size: int, device: str, threads: Optional[int]):
    """The command's encoder (``--encoder``, ``--img-size``, ``--device``) with ``--threads`` intra-op threads."""
    if threads:
        torch.set_num_threads(threads)
    return load_spec(encoder, device=device, img_size=img_size)


def encoders() -> None:
    for kind, description in list_encoder_kinds().items():
        typer.echo(f"{kind:<8} {description}")
    typer.echo("examples: timm:vit_small_patch16_224   timm:vit_base_patch16_224@weights/dino_vitb16.pth   "
               "slotmim:runs/cocoplus/checkpoints/last.pt")


def objectness(encoder: str, voc_root: Optional[Path], split: str, img_size: int, maps: str,
               fraction: Optional[float], score_threshold: float, temperature: float, batch_size: int, workers: int,
               limit: Optional[int], method: Optional[str], pretrain_dataset: Optional[str], seed: Optional[int],
               out: Optional[Path], per_image: bool, device: str, threads: Optional[int]) -> None:
    dataset = VOCSegmentation(voc_root or default_data_root(), split=split, size=img_size, limit=limit)
    enc = load_encoder(encoder, img_size, device, threads)
    method, pretrain_dataset = labels(enc, method, pretrain_dataset)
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


def kbar(encoder: str, catalog: Path, where: Optional[str], limit: Optional[int], img_size: int, batch_size: int,
         workers: int, method: Optional[str], pretrain_dataset: Optional[str], seed: Optional[int],
         out: Optional[Path], device: str, threads: Optional[int]) -> None:
    rows = read_catalog(catalog, where=where, limit=limit)
    enc = load_encoder(encoder, img_size, device, threads)
    method, pretrain_dataset = labels(enc, method, pretrain_dataset)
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


def knn(encoder: str, train: Path, test: Path, train_where: Optional[str], test_where: Optional[str],
        limit_train: Optional[int], limit_test: Optional[int], k: int, temperature: float, pool: str, img_size: int,
        batch_size: int, workers: int, method: Optional[str], pretrain_dataset: Optional[str], seed: Optional[int],
        task: Optional[str], out: Optional[Path], device: str, threads: Optional[int]) -> None:
    train_rows = read_catalog(train, require_labels=True, where=train_where, limit=limit_train)
    test_rows = read_catalog(test, require_labels=True, where=test_where, limit=limit_test)
    enc = load_encoder(encoder, img_size, device, threads)
    method, pretrain_dataset = labels(enc, method, pretrain_dataset)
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


def picture_images(voc_root: Optional[Path], catalog: Optional[Path], where: Optional[str], split: str,
                   num_images: int, img_size: int):
    """uint8 images (+ class masks for VOC) for the picture commands."""
    if catalog is not None:
        ds = CatalogImages(read_catalog(catalog, where=where, limit=num_images), img_size)
        images = torch.stack([ds[i][1] for i in range(len(ds))])
        return images, None, list(ds.rows.ids)
    ds = VOCSegmentation(voc_root or default_data_root(), split=split, size=img_size, limit=num_images)
    items = [ds[i] for i in range(len(ds))]
    return torch.stack([it[1] for it in items]), torch.stack([it[2] for it in items]), list(ds.ids)


def maps(encoder: str, voc_root: Optional[Path], catalog: Optional[Path], where: Optional[str], split: str,
         num_images: int, maps: str, columns: int, fraction: Optional[float], img_size: int, out: Path, device: str,
         threads: Optional[int]) -> None:
    images, masks, ids = picture_images(voc_root, catalog, where, split, num_images, img_size)
    enc = load_encoder(encoder, img_size, device, threads)
    path = map_grid(enc, images, out, kind=maps, columns=columns, fraction=fraction, class_masks=masks, titles=ids)
    typer.echo(f"wrote {path}")


def segments(encoder: str, voc_root: Optional[Path], catalog: Optional[Path], where: Optional[str], split: str,
             num_images: int, prototypes: Optional[list[int]], num_prototypes: int, top: int, img_size: int,
             batch_size: int, out: Path, device: str, threads: Optional[int]) -> None:
    images, _, ids = picture_images(voc_root, catalog, where, split, num_images, img_size)
    enc = load_encoder(encoder, img_size, device, threads)
    path = prototype_segments(enc, images, out, prototypes=prototypes, num_prototypes=num_prototypes, top=top,
                              batch_size=batch_size)
    typer.echo(f"wrote {path}")


def convert(src: Path, out: Path, arch: Optional[str], method: Optional[str], pretrain_dataset: Optional[str]) -> None:
    summary = convert_checkpoint(src, out, arch=arch, method=method, pretrain_dataset=pretrain_dataset)
    carried = "backbone" + (f" + projector + {summary['num_prototypes']} prototypes" if summary["heads"] else
                            " only (the source has no prototypes)")
    step = f", step {summary['step']}" if summary["step"] not in (None, "") else ""
    dropped = f"; dropped {', '.join(summary['dropped'])}" if summary["dropped"] else ""
    typer.echo(f"{src}: {summary['format_name']} (method {summary['method'] or 'unknown'}{step}) -> "
               f"{summary['folder'] or summary['backbone']}: {carried}{dropped}")
