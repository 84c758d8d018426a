"""The study's report: ``slotmim-eval report`` (evals.report.build_report) over ``results/``, the result files
copied beside it (so ``builders serve --results STUDY/report`` shows tables, scatter and pictures), and, when a
data type comes at several sizes, a Fig. 4-style plot: manipulation success (mean over tasks, then over policy
and pre-training seeds) against pre-training set size, one line per (method, data type)."""

from __future__ import annotations

import math
import shutil
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 (after choosing the file backend)
import numpy as np  # noqa: E402

from evals.report import build_report  # noqa: E402
from evals.results import load_all_records  # noqa: E402
from slotmim_core.catalogs import BadCatalog, BuildInfo  # noqa: E402

from .cells import Graph  # noqa: E402
from .config import StudyError  # noqa: E402


def scale_points(study_dir: Path, graph: Graph, records: list[dict]) -> list[dict]:
    """(method, type, images, success mean, std, n) per trained (data, method) with manipulation results."""
    sizes: dict[str, tuple[str, int]] = {}
    for entry in graph.study.data:
        cell = graph.cells[graph.resolve(f"build/{entry.name}")]
        images = cell.params.get("nominal_images")
        try:
            images = BuildInfo.read(study_dir / cell.out).images or images
        except BadCatalog:
            pass
        if images:
            sizes[entry.name] = (cell.params.get("type") or entry.name, int(images))
    per_run: dict[tuple, list[float]] = defaultdict(list)  # (data, method, pre-training seed) -> task x seed values
    for r in records:
        if r["kind"] != "manipulation" or r["metric"] != "success_rate" or r["value"] is None:
            continue
        if r["pretrain_dataset"] in sizes:
            per_run[(r["pretrain_dataset"], r["method"], r.get("encoder"))].append(r["value"])
    grouped: dict[tuple, list[float]] = defaultdict(list)
    for (data, method, _), values in per_run.items():
        grouped[(data, method)].append(float(np.mean(values)))
    points = []
    for (data, method), values in grouped.items():
        kind, images = sizes[data]
        points.append({"data": data, "method": method, "type": kind, "images": images,
                       "success": float(np.mean(values)),
                       "std": float(np.std(values, ddof=1)) if len(values) > 1 else 0.0, "n": len(values)})
    return sorted(points, key=lambda p: (p["method"], p["type"], p["images"]))


def several_scales(graph: Graph) -> bool:
    by_type: dict[str, set] = defaultdict(set)
    for entry in graph.study.data:
        cell = graph.cells[graph.resolve(f"build/{entry.name}")]
        by_type[cell.params.get("type") or entry.name].add(cell.params.get("nominal_images") or entry.size)
    return any(len(v) > 1 for v in by_type.values())


def plot_scaling(points: list[dict], out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    lines: dict[tuple, list[dict]] = defaultdict(list)
    for p in points:
        lines[(p["method"], p["type"])].append(p)
    for (method, kind), pts in sorted(lines.items()):
        xs = [p["images"] for p in pts]
        ys = [p["success"] for p in pts]
        ax.errorbar(xs, ys, yerr=[p["std"] for p in pts], marker="o", capsize=3, label=f"{method} / {kind}")
    ax.set_xscale("log")
    ax.set_xlabel("pre-training images")
    ax.set_ylabel("manipulation success, mean over tasks (%)")
    ax.set_title("Success vs. pre-training set size (Fig. 4 style)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def make_report(study_dir: Path, graph: Graph) -> dict:
    results = study_dir / "results"
    if not results.is_dir() or not any(results.rglob("*.json")):
        raise StudyError(f"no results under {results} yet; run `slotmim-study run {graph.study.name} --out "
                         f"{study_dir}` first")
    out = study_dir / "report"
    copies = out / "results"
    if copies.exists():
        shutil.rmtree(copies)
    shutil.copytree(results, copies)
    summary = build_report([copies], out)
    notes = list(summary["notes"])
    if several_scales(graph):
        records, _ = load_all_records([copies])
        points = scale_points(study_dir, graph, records)
        if points:
            summary["scaling"] = plot_scaling(points, out / "success_vs_scale.png")
            with open(out / "success_vs_scale.md", "w") as f:
                f.write("| method | type | images | success (mean over tasks) | ± std | n |\n"
                        "|---|---|---|---|---|---|\n")
                for p in points:
                    f.write(f"| {p['method']} | {p['type']} | {p['images']:,} | {p['success']:.1f} | {p['std']:.1f} "
                            f"| {p['n']} |\n")
            with open(summary["markdown"], "a") as f:
                f.write("\n## Success vs. pre-training set size\n\n" + (out / "success_vs_scale.md").read_text()
                        + "\n![success vs scale](success_vs_scale.png)\n")
            notes.append(f"scaling plot over {len(points)} (data, method) points -> {summary['scaling']}")
        else:
            notes.append("scaling plot skipped: no manipulation results yet")
    summary["notes"] = notes
    summary["pearson_r"] = None if math.isnan(summary["pearson_r"]) else summary["pearson_r"]
    return summary
