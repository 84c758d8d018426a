"""``slotmim-eval report``: result JSONs -> per-dataset tables (Markdown + CSV) and the objectness scatter.

Aggregation. Records are grouped by (kind, task, metric, pre-training dataset, method); a cell is the mean
over the group's records (seeds, or repeated runs) with its standard deviation and count. Manipulation
results additionally get a ``mean over tasks`` table: per (dataset, method, seed) the mean over tasks, then
mean ± std over seeds — the "average manipulation performance" of the paper's Fig. 1b/2.

Tables. One per (kind, task, metric): rows are pre-training datasets, columns methods (the paper's Fig. 2
layout). Written to ``report.md`` and to ``tables/<kind>__<task>__<metric>.csv`` (wide), plus
``summary.csv`` (long: one row per cell).

Scatter (paper Fig. 1b). x: objectness (``jaccard`` by default) per (dataset, method); y: manipulation
success averaged over tasks and seeds for the same (dataset, method). Pearson's r over the matched points.
Written once manipulation results exist (``objectness_vs_success.png`` and ``.csv``).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from evals.errors import EvalInputError
from evals.results import load_all_records

MANIPULATION_KIND = "manipulation"
METRIC_ORDER = ("jaccard", "jaccard_void_bug", "instance_jaccard", "instance_jaccard_void_bug", "kbar", "top1", "top5",
                "success_rate", "success_rate_last")
MEAN_OVER_TASKS = "mean over tasks"


def _mean_std(values: list[float]) -> tuple[float, float, int]:
    arr = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=float)
    if arr.size == 0:
        return float("nan"), float("nan"), 0
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0, int(arr.size)


def aggregate(records: list[dict]) -> list[dict]:
    """One cell per (kind, task, metric, pretrain_dataset, method): mean, std, n, unit."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        groups[(r["kind"], r["task"], r["metric"], r["pretrain_dataset"], r["method"])].append(r)
    cells = []
    for (kind, task, metric, dataset, method), members in groups.items():
        mean, std, n = _mean_std([m["value"] for m in members])
        cells.append(dict(kind=kind, task=task, metric=metric, pretrain_dataset=dataset, method=method, mean=mean,
                          std=std, n=n, unit=members[0].get("unit", ""),
                          encoders=sorted({m["encoder"] for m in members})))
    # manipulation: average over tasks per (dataset, method, seed, metric), then over seeds
    per_seed: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if r["kind"] == MANIPULATION_KIND and r["value"] is not None:
            per_seed[(r["metric"], r["pretrain_dataset"], r["method"], r["seed"])][r["task"]].append(r["value"])
    by_group: dict[tuple, list[float]] = defaultdict(list)
    task_sets: dict[tuple, set] = defaultdict(set)
    for (metric, dataset, method, _seed), tasks in per_seed.items():
        by_group[(metric, dataset, method)].append(float(np.mean([np.mean(v) for v in tasks.values()])))
        task_sets[(metric, dataset, method)].update(tasks)
    for (metric, dataset, method), values in by_group.items():
        mean, std, n = _mean_std(values)
        cells.append(dict(kind=MANIPULATION_KIND, task=MEAN_OVER_TASKS, metric=metric, pretrain_dataset=dataset,
                          method=method, mean=mean, std=std, n=n, unit="percent",
                          num_tasks=len(task_sets[(metric, dataset, method)]), encoders=[]))
    return cells


def pearson_r(x: Iterable[float], y: Iterable[float]) -> float:
    x, y = np.asarray(list(x), dtype=float), np.asarray(list(y), dtype=float)
    if x.size < 2 or x.std() == 0 or y.std() == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def _format_cell(cell: Optional[dict]) -> str:
    if cell is None or cell["n"] == 0:
        return "–"
    text = f"{cell['mean']:.1f}" if cell["unit"] in ("percent", "") else f"{cell['mean']:.2f}"
    if cell["n"] > 1:
        text += f" ± {cell['std']:.1f} (n={cell['n']})"
    return text


def _sort_key(name: str) -> tuple:
    return (name == "unknown", name)


def tables(cells: list[dict]) -> list[dict]:
    """Group cells into (kind, task, metric) tables: rows datasets, columns methods."""
    grouped: dict[tuple, list[dict]] = defaultdict(list)
    for cell in cells:
        grouped[(cell["kind"], cell["task"], cell["metric"])].append(cell)
    kind_order = {"objectness": 0, "kbar": 1, "knn": 2, MANIPULATION_KIND: 3}
    out = []
    def metric_rank(metric: str) -> tuple:
        return (METRIC_ORDER.index(metric) if metric in METRIC_ORDER else len(METRIC_ORDER), metric)

    for key in sorted(grouped, key=lambda k: (kind_order.get(k[0], 9), k[0], k[1] == MEAN_OVER_TASKS, k[1],
                                              metric_rank(k[2]))):
        members = grouped[key]
        datasets = sorted({c["pretrain_dataset"] for c in members}, key=_sort_key)
        methods = sorted({c["method"] for c in members}, key=_sort_key)
        lookup = {(c["pretrain_dataset"], c["method"]): c for c in members}
        out.append(dict(kind=key[0], task=key[1], metric=key[2], datasets=datasets, methods=methods, lookup=lookup,
                        unit=members[0]["unit"]))
    return out


def _table_markdown(table: dict) -> str:
    header = "| pre-training data | " + " | ".join(table["methods"]) + " |"
    rule = "| --- | " + " | ".join("---:" for _ in table["methods"]) + " |"
    rows = [
        f"| {d} | " + " | ".join(_format_cell(table["lookup"].get((d, m))) for m in table["methods"]) + " |"
        for d in table["datasets"]
    ]
    return "\n".join([header, rule, *rows])


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in name).strip("-") or "x"


def scatter_points(cells: list[dict], objectness_metric: str, success_metric: str) -> list[dict]:
    objectness = {(c["pretrain_dataset"], c["method"]): c for c in cells
                  if c["kind"] == "objectness" and c["metric"] == objectness_metric and c["n"]}
    success = {(c["pretrain_dataset"], c["method"]): c for c in cells
               if c["kind"] == MANIPULATION_KIND and c["task"] == MEAN_OVER_TASKS and c["metric"] == success_metric and c["n"]}
    return [dict(pretrain_dataset=key[0], method=key[1], objectness=objectness[key]["mean"],
                 success=success[key]["mean"], success_std=success[key]["std"], seeds=success[key]["n"])
            for key in sorted(set(objectness) & set(success))]


def plot_scatter(points: list[dict], r: float, out: Path, objectness_metric: str, success_metric: str) -> Path:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    methods = sorted({p["method"] for p in points})
    datasets = sorted({p["pretrain_dataset"] for p in points})
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    markers = "osD^vP*Xh<>"
    fig, ax = plt.subplots(figsize=(5.6, 4.4))
    for p in points:
        color = colors[methods.index(p["method"]) % len(colors)]
        marker = markers[datasets.index(p["pretrain_dataset"]) % len(markers)]
        ax.errorbar(p["objectness"], p["success"], yerr=p["success_std"] if p["seeds"] > 1 else None, fmt=marker,
                    color=color, markersize=7, capsize=2, markeredgecolor="black", markeredgewidth=0.5)
        ax.annotate(f"{p['method']}/{p['pretrain_dataset']}", (p["objectness"], p["success"]), fontsize=6,
                    xytext=(4, 3), textcoords="offset points")
    if len(points) >= 2 and not math.isnan(r):
        x = np.array([p["objectness"] for p in points])
        y = np.array([p["success"] for p in points])
        slope, intercept = np.polyfit(x, y, 1)
        xs = np.linspace(x.min(), x.max(), 2)
        ax.plot(xs, slope * xs + intercept, "--", color="gray", linewidth=1)
    for i, m in enumerate(methods):
        ax.plot([], [], "o", color=colors[i % len(colors)], label=m)
    for i, d in enumerate(datasets):
        ax.plot([], [], markers[i % len(markers)], color="lightgray", markeredgecolor="black", label=d)
    ax.legend(fontsize=6, loc="best", ncol=2)
    ax.set_xlabel(f"VOC objectness ({objectness_metric}, %)")
    ax.set_ylabel(f"manipulation {success_metric} (%, mean over tasks)")
    r_text = "n/a" if math.isnan(r) else f"{r:.2f}"
    ax.set_title(f"Objectness vs. manipulation success: Pearson r = {r_text} (n = {len(points)})", fontsize=9)
    ax.grid(alpha=0.3)
    ax.margins(x=0.18, y=0.1)  # room for the point labels
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def build_report(
    inputs: Iterable[Path | str],
    out_dir: Path | str,
    *,
    objectness_metric: str = "jaccard",
    success_metric: str = "success_rate",
) -> dict:
    inputs = list(inputs)
    records, skipped = load_all_records(inputs)
    if not records:
        raise EvalInputError(
            f"no result records under {', '.join(str(p) for p in inputs)}; run slotmim-eval objectness/knn/... first"
        )
    out_dir = Path(out_dir)
    (out_dir / "tables").mkdir(parents=True, exist_ok=True)
    cells = aggregate(records)
    all_tables = tables(cells)
    notes: list[str] = []

    with open(out_dir / "summary.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["kind", "task", "metric", "unit", "pretrain_dataset", "method", "mean", "std", "n"])
        for c in sorted(cells, key=lambda c: (c["kind"], c["task"], c["metric"], c["pretrain_dataset"], c["method"])):
            writer.writerow([c["kind"], c["task"], c["metric"], c["unit"], c["pretrain_dataset"], c["method"],
                             f"{c['mean']:.4f}", f"{c['std']:.4f}", c["n"]])
    for table in all_tables:
        name = f"{_safe(table['kind'])}__{_safe(table['task'])}__{_safe(table['metric'])}.csv"
        with open(out_dir / "tables" / name, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["pretrain_dataset", *table["methods"]])
            for d in table["datasets"]:
                row = []
                for m in table["methods"]:
                    cell = table["lookup"].get((d, m))
                    row.append("" if cell is None or cell["n"] == 0 else f"{cell['mean']:.4f}")
                writer.writerow([d, *row])

    points = scatter_points(cells, objectness_metric, success_metric)
    r = pearson_r([p["objectness"] for p in points], [p["success"] for p in points])
    scatter_png = None
    has_manipulation = any(c["kind"] == MANIPULATION_KIND for c in cells)
    if points:
        scatter_png = plot_scatter(points, r, out_dir / "objectness_vs_success.png", objectness_metric, success_metric)
        with open(out_dir / "objectness_vs_success.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["pretrain_dataset", "method", objectness_metric, f"{success_metric}_mean", "std", "seeds"])
            for p in points:
                writer.writerow([p["pretrain_dataset"], p["method"], f"{p['objectness']:.4f}", f"{p['success']:.4f}",
                                 f"{p['success_std']:.4f}", p["seeds"]])
        notes.append(f"objectness vs success: Pearson r = {r:.3f} over {len(points)} (dataset, method) points"
                     if not math.isnan(r) else f"objectness vs success: {len(points)} point(s), r undefined")
    elif has_manipulation:
        notes.append(f"scatter skipped: no (dataset, method) has both objectness {objectness_metric!r} and "
                     f"manipulation {success_metric!r} results")
    else:
        notes.append("scatter skipped: no manipulation results yet")

    lines = ["# Evaluation report", "",
             f"{len(records)} records from {len({r['source_file'] for r in records})} result files. "
             "Cells: mean over seeds/runs (± std, n when more than one). Objectness and k-NN in %, K̄ in prototypes.",
             ""]
    if skipped:
        lines += [f"Skipped {len(skipped)} JSON files that are not results: " + ", ".join(skipped[:5])
                  + (" ..." if len(skipped) > 5 else ""), ""]
    current_kind = None
    for table in all_tables:
        if table["kind"] != current_kind:
            current_kind = table["kind"]
            lines += [f"## {current_kind}", ""]
        lines += [f"### {table['task']} — {table['metric']}", "", _table_markdown(table), ""]
    lines += ["## Objectness vs. manipulation success", ""]
    if scatter_png is not None:
        r_text = "undefined" if math.isnan(r) else f"{r:.3f}"
        lines += [f"Pearson r = {r_text} over {len(points)} (pre-training dataset, method) pairs "
                  f"(x: objectness {objectness_metric}; y: {success_metric} averaged over tasks, then seeds).", "",
                  f"![objectness vs success]({scatter_png.name})", ""]
    else:
        lines += [notes[-1], ""]
    markdown = out_dir / "report.md"
    markdown.write_text("\n".join(lines))
    return {
        "markdown": markdown,
        "summary_csv": out_dir / "summary.csv",
        "scatter": scatter_png,
        "pearson_r": r,
        "points": points,
        "num_records": len(records),
        "num_files": len({r["source_file"] for r in records}),
        "skipped": skipped,
        "notes": notes,
        "tables": [(t["kind"], t["task"], t["metric"]) for t in all_tables],
    }
