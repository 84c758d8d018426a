"""The results page: evaluation result JSONs under `--results DIR` aggregated as `slotmim-eval report` does
(per-dataset tables, the objectness vs manipulation scatter with Pearson r), and the PNG pictures found
there (`slotmim-eval maps` / `segments` grids, the report's scatter). Pictures are served by their index in
this listing, never by a path from the request."""

from __future__ import annotations

import math
from pathlib import Path

from evals.errors import EvalInputError
from evals.report import aggregate, pearson_r, scatter_points, tables
from evals.results import load_all_records

MAX_PICTURES = 500


def pictures(root: Path) -> list[Path]:
    root = Path(root).resolve()
    found = []
    for p in sorted(root.rglob("*.png")):
        try:
            if p.is_file() and p.resolve().is_relative_to(root):
                found.append(p)
        except OSError:  # pragma: no cover - a stat refused (EACCES) in a folder that lists; never for root
            continue
        if len(found) >= MAX_PICTURES:
            break
    return found


def _fmt(cell: dict | None) -> str:
    if cell is None or not cell.get("n"):
        return "–"
    text = f"{cell['mean']:.1f}" if cell.get("unit") in ("percent", "") else f"{cell['mean']:.2f}"
    if cell["n"] > 1:
        text += f" ± {cell['std']:.1f} (n={cell['n']})"
    return text


def _scatter_svg(points: list[dict], r: float, x_name: str, y_name: str) -> dict:
    """Plot coordinates for an inline SVG (labels are escaped by the template)."""
    w, h, pad, right = 780, 420, 56, 180  # room on the right for the point labels
    xs = [p["objectness"] for p in points]
    ys = [p["success"] for p in points]

    def span(v):
        lo, hi = min(v), max(v)
        if hi - lo < 1e-9:
            lo, hi = lo - 1, hi + 1
        m = (hi - lo) * 0.08
        return lo - m, hi + m

    (x0, x1), (y0, y1) = span(xs), span(ys)
    dots = [{"cx": pad + (p["objectness"] - x0) / (x1 - x0) * (w - pad - right),
             "cy": h - pad - (p["success"] - y0) / (y1 - y0) * (h - 2 * pad),
             "label": f"{p['pretrain_dataset']} / {p['method']}",
             "title": f"{p['pretrain_dataset']} / {p['method']}: {x_name} {p['objectness']:.1f}, "
                      f"{y_name} {p['success']:.1f} ± {p['success_std']:.1f} ({p['seeds']} seeds)"} for p in points]
    xt = [{"x": pad + k / 4 * (w - pad - right), "text": f"{x0 + k / 4 * (x1 - x0):.1f}"} for k in range(5)]
    yt = [{"y": h - pad - k / 4 * (h - 2 * pad), "text": f"{y0 + k / 4 * (y1 - y0):.1f}"} for k in range(5)]
    return {"w": w, "h": h, "pad": pad, "right": right, "dots": dots, "xticks": xt, "yticks": yt,
            "x_name": x_name, "y_name": y_name, "r": None if math.isnan(r) else r}


def load(root: Path, objectness_metric: str = "jaccard", success_metric: str = "success_rate") -> dict:
    root = Path(root)
    out = {"records": 0, "tables": [], "scatter": None, "skipped": [], "error": None}
    try:
        records, skipped = load_all_records([root])
    except (EvalInputError, OSError, ValueError) as exc:
        records, skipped = [], []
        out["error"] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    out["records"], out["skipped"] = len(records), skipped
    if records:
        cells = aggregate(records)
        for t in tables(cells):
            protocol = f" · protocol: {t['protocol']}" if t["protocol"] else ""  # as report.md heads each table
            out["tables"].append({
                "title": f"{t['kind']}: {t['task']} — {t['metric']}{protocol}", "methods": t["methods"],
                "rows": [{"dataset": d, "cells": [_fmt(t["lookup"].get((d, m))) for m in t["methods"]]}
                         for d in t["datasets"]]})
        points, _unpaired = scatter_points(records, objectness_metric, success_metric)
        if points:
            r = pearson_r([p["objectness"] for p in points], [p["success"] for p in points])
            out["scatter"] = _scatter_svg(points, r, objectness_metric, success_metric)
    files = pictures(root)
    out["files"] = files
    out["pictures"] = [{"n": i, "name": str(p.relative_to(root.resolve())) if p.is_relative_to(root.resolve())
                        else p.name} for i, p in enumerate(files)]
    return out
