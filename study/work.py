"""What one cell does, through the library functions of the three packages (never their command lines).

``run_cell`` is what every executor runs, in a process of its own (a local child, a SLURM job): it writes the
cell's marker (``running``, then ``done`` or ``failed``), clears a stale output first, and resumes what can be
resumed: a build by rerunning it (finished shards are kept), a training run through the trainer's resume from
``checkpoints/last.pt`` when the marker says it is the same run.
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import torch

from builders.build import BuildOptions, build
from builders.recipes import get_recipe
from builders.sample_data import write_sample_tree
from evals.catalogs import read_catalog
from evals.cli_common import slug
from evals.encoders import load_encoder
from evals.knn import evaluate_knn
from evals.manipulation.demos import ensure_demo_catalog, load_suite_demos
from evals.manipulation.train import ManipulationConfig, evaluate_manipulation
from evals.objectness import evaluate_objectness, kbar_over_catalog, objectness_records
from evals.results import make_record, write_result
from evals.voc import VOCSegmentation
from slotmim.config import load_preset, parse_override
from slotmim.export import export_teacher
from slotmim.train import train
from slotmim_core.cli import one_line
from slotmim_core.errors import UserError

from .cells import Cell
from .state import log_path, output_exists, read_marker, write_marker

log = logging.getLogger("study")


def encoder_spec(study_dir: Path, spec: str) -> str:
    """A trained encoder's spec (``study:<export path>``) as slotmim-eval's ``slotmim:<absolute path>``."""
    if spec.startswith("study:"):
        return f"slotmim:{(study_dir / spec[len('study:'):]).resolve()}"
    return spec


def run_cell(study_dir: str | Path, cell: Cell | dict, threads: int = 1, device: str = "cpu",
             executor: str = "local", data_root: str = "", build_workers: int = 1) -> int:
    """Run one cell; 0 done, 2 bad input (one line in the marker and the log), 1 a bug (traceback in the log)."""
    study_dir = Path(study_dir).resolve()
    cell = cell if isinstance(cell, Cell) else Cell(**cell)
    if threads > 0:
        torch.set_num_threads(threads)
        os.environ["OMP_NUM_THREADS"] = str(threads)
    previous = read_marker(study_dir, cell.key)
    same_run = previous is not None and previous.get("digest") == cell.digest
    logfile = log_path(study_dir, cell.key)
    started = time.time()
    write_marker(study_dir, cell.key, digest=cell.digest, state="running", started=_stamp(started),
                 log=str(logfile), executor=executor)
    try:
        if not same_run:
            clear_output(study_dir, cell)
        outputs = CELL_KINDS[cell.kind](study_dir, cell, device=device, data_root=data_root,
                                        build_workers=build_workers, resume=same_run)
    except UserError as exc:
        message = one_line(str(exc))
        print(f"error: {message}", file=sys.stderr, flush=True)
        write_marker(study_dir, cell.key, digest=cell.digest, state="failed", error=message, started=_stamp(started),
                     finished=_stamp(time.time()), log=str(logfile), executor=executor)
        return 2
    except Exception as exc:  # a bug: keep its traceback in the log, one line in the marker
        traceback.print_exc()
        sys.stderr.flush()
        message = one_line(f"{type(exc).__name__}: {exc}")
        write_marker(study_dir, cell.key, digest=cell.digest, state="failed", error=message, started=_stamp(started),
                     finished=_stamp(time.time()), log=str(logfile), executor=executor)
        return 1
    seconds = round(time.time() - started, 2)
    write_marker(study_dir, cell.key, digest=cell.digest, state="done", started=_stamp(started),
                 finished=_stamp(time.time()), seconds=seconds, outputs=outputs or {}, log=str(logfile),
                 executor=executor)
    print(f"done in {seconds:.1f} s", flush=True)
    return 0


def _stamp(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def clear_output(study_dir: Path, cell: Cell) -> None:
    """Remove what a stale cell left (another digest, or a run the markers do not know)."""
    path = study_dir / cell.out
    if cell.kind in ("build", "demos"):
        return  # the builder rebuilds beside a finished build and swaps it in; a partial build resumes
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


# ------------------------------------------------------------------------------------------ kinds

def do_build(study_dir: Path, cell: Cell, *, data_root: str, build_workers: int, **_: Any) -> dict:
    p = cell.params
    recipe = get_recipe(p["recipe"])
    root = Path(data_root)
    if p.get("sample_tree"):  # the embedded sample tree: generated on first use, like the builder's demo recipe
        tree = root / recipe.data_subdir
        if not tree.exists():
            write_sample_tree(tree)
    # BuildError (a UserError) passes through: one line, exit 2
    info = build(BuildOptions(recipe=p["recipe"], data_root=root, out=study_dir / "catalogs", name=p["name"],
                              size=p["size"], seed=p["seed"], max_side=p["max_side"], workers=build_workers))
    print(f"built {p['name']}: {info['images']} images in {len(info['shards'])} shards", flush=True)
    return {"images": info["images"], "shards": len(info["shards"])}


def do_demos(study_dir: Path, cell: Cell, *, build_workers: int, resume: bool, **_: Any) -> dict:
    p = cell.params
    folder = study_dir / cell.out
    if not resume and folder.exists():
        shutil.rmtree(folder)  # a demo catalog of other tasks or seeds: ensure_demo_catalog would keep it
    ensure_demo_catalog(folder, p["recipe"], p["tasks"], p["demos_per_task"], seed=p["seed"], workers=build_workers)
    return {"catalog": str(folder)}


def do_train(study_dir: Path, cell: Cell, *, resume: bool, **_: Any) -> dict:
    p = cell.params
    cfg = load_preset(p["preset"])
    for text in p["overrides"]:
        cfg.update(parse_override(text), f"set {text}")
    cfg.validate("study")
    out = study_dir / cell.out
    resumed = resume and output_exists(study_dir, cell)
    print(f"train {cell.key}: preset {p['preset']}, {p['overrides']}"
          + (", resuming from checkpoints/last.pt" if resumed else ""), flush=True)
    summary = train(cfg, str(study_dir / p["catalog"]), out, resume=resumed)
    return {"step": summary.get("step"), "loss": summary.get("loss"), "resumed": resumed}


def do_export(study_dir: Path, cell: Cell, **_: Any) -> dict:
    backbone, heads = export_teacher(study_dir / cell.params["checkpoint"], study_dir / cell.out)
    return {"backbone": str(backbone), "heads": str(heads) if heads else None}


def do_eval(study_dir: Path, cell: Cell, *, device: str, **_: Any) -> dict:
    return EVALS[cell.eval_kind](study_dir, cell, device)


def _labels(p: dict) -> dict:
    return dict(method=p["method"], pretrain_dataset=p["pretrain_dataset"], seed=p["seed"])


def eval_objectness(study_dir: Path, cell: Cell, device: str) -> dict:
    p = cell.params
    spec = encoder_spec(study_dir, p["encoder"])
    dataset = VOCSegmentation(p["voc_root"], split=p["split"], size=p["img_size"], limit=p["limit"])
    enc = load_encoder(spec, device=device, img_size=p["img_size"])
    result = evaluate_objectness(enc, dataset, maps=p["maps"], batch_size=p["batch_size"], workers=0)
    records = objectness_records(result, spec, **_labels(p), task=f"voc2012-{p['split']}")
    write_result(study_dir / cell.out, "objectness", records, encoder_info=enc.describe(), details=result.to_dict(),
                 config={"voc_root": str(dataset.root), "split": p["split"], "img_size": p["img_size"],
                         "maps": p["maps"], "fraction": result.fraction, "limit": p["limit"],
                         "study_cell": cell.key, "study_digest": cell.digest})
    print(f"{spec}: Jaccard {result.jaccard:.2f} (void-buggy {result.jaccard_void_bug:.2f}), {result.map_kind} maps",
          flush=True)
    return {"jaccard": result.jaccard, "jaccard_void_bug": result.jaccard_void_bug, "map_kind": result.map_kind}


def eval_kbar(study_dir: Path, cell: Cell, device: str) -> dict:
    p = cell.params
    spec = encoder_spec(study_dir, p["encoder"])
    rows = read_catalog(study_dir / p["catalog"], where=p["where"], limit=p["limit"])
    enc = load_encoder(spec, device=device, img_size=p["img_size"])
    stats = kbar_over_catalog(enc, rows, p["batch_size"], 0, None)
    record = make_record("kbar", spec, "kbar", stats["kbar"], **_labels(p), task=rows.path.parent.name, unit="count",
                         num_items=stats["num_images"], kbar_stage="eval")
    write_result(study_dir / cell.out, "kbar", [record], encoder_info=enc.describe(), details=stats,
                 config={"catalog": str(rows.path), "where": p["where"], "limit": p["limit"],
                         "img_size": p["img_size"], "study_cell": cell.key, "study_digest": cell.digest})
    print(f"{spec}: eval-time K̄ {stats['kbar']:.2f} over {stats['num_images']} images", flush=True)
    return {"kbar": stats["kbar"]}


def eval_knn(study_dir: Path, cell: Cell, device: str) -> dict:
    p = cell.params
    spec = encoder_spec(study_dir, p["encoder"])
    train_rows = read_catalog(study_dir / p["train"], require_labels=True, limit=p["limit_train"])
    test_rows = read_catalog(study_dir / p["test"], require_labels=True, limit=p["limit_test"])
    enc = load_encoder(spec, device=device, img_size=p["img_size"])
    result = evaluate_knn(enc, train_rows, test_rows, k=p["k"], temperature=p["temperature"], pool=p["pool"],
                          batch_size=p["batch_size"], workers=0)
    common = dict(**_labels(p), task=test_rows.path.parent.name, k=result.k, pool=p["pool"],
                  temperature=p["temperature"], num_items=result.num_test)
    records = [make_record("knn", spec, "top1", result.top1, **common),
               make_record("knn", spec, "top5", result.top5, **common)]
    write_result(study_dir / cell.out, "knn", records, encoder_info=enc.describe(), details=result.to_dict(),
                 config={"train": str(train_rows.path), "test": str(test_rows.path), "img_size": p["img_size"],
                         "study_cell": cell.key, "study_digest": cell.digest})
    print(f"{spec}: {result.k}-NN top-1 {result.top1:.2f}", flush=True)
    return {"top1": result.top1, "top5": result.top5}


def eval_manipulation(study_dir: Path, cell: Cell, device: str) -> dict:
    p = cell.params
    spec = encoder_spec(study_dir, p["encoder"])
    config = ManipulationConfig(**{**p["config"], "img_size": p["img_size"]})
    config.validate()
    demo_sets = load_suite_demos(p["suites"], config.tasks, config.demos_per_task,
                                 catalogs=[study_dir / c for c in p["catalogs"]])
    enc = load_encoder(spec, device=device, img_size=config.img_size)
    out = study_dir / cell.out
    summary = evaluate_manipulation(enc, demo_sets, config, out.parent, out.name, method=p["method"],
                                    pretrain_dataset=p["pretrain_dataset"], cache_dir=study_dir / "cache",
                                    workers=p["rollout_workers"])
    print(f"{spec}: mean success over {len(summary['tasks'])} task(s) {summary['mean']:.1f}% "
          f"(per task and seed: {summary['per_task']})", flush=True)
    return {"mean": summary["mean"], "per_task": summary["per_task"], "slug": slug(spec)}


EVALS = {"objectness": eval_objectness, "kbar": eval_kbar, "knn": eval_knn, "manipulation": eval_manipulation}
CELL_KINDS = {"build": do_build, "demos": do_demos, "train": do_train, "export": do_export, "eval": do_eval}


def child_main(study_dir: str, cell: dict, threads: int, device: str, executor: str, data_root: str,
               build_workers: int, gpu: str | None = None) -> int:
    """Entry of a local child process: output to the cell's log file, then :func:`run_cell`."""
    study_path = Path(study_dir)
    logfile = log_path(study_path, cell["key"])
    logfile.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(logfile, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
    sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
    if gpu is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    print(f"--- {cell['key']} (digest {cell['digest'][:12]}) pid {os.getpid()} at {_stamp(time.time())}", flush=True)
    return run_cell(study_path, cell, threads=threads, device=device, executor=executor, data_root=data_root,
                    build_workers=build_workers)
