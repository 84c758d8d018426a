"""``slotmim-eval report``: result JSONs -> per-dataset tables (Markdown + CSV) and the objectness scatter.

Aggregation. Records are grouped by (kind, task, metric, protocol, pre-training dataset, method); a cell is
the mean over the group's records (seeds, or repeated runs) with its standard deviation and count. The
protocol is every field that changes what a number means (:data:`PROTOCOL_FIELDS`: objectness map kind and
mass fraction; k-NN k, pooling and temperature; manipulation suite, success rule, preset, pooling head, MLP,
action repeat, frames, steps, demos, episodes), so results of different protocols are never averaged
together: each protocol gets its own table. Manipulation results additionally get a ``mean over tasks``
table: per (dataset, method, seed, protocol) the mean over tasks, then mean ± std over seeds — the "average
manipulation performance" of the paper's Fig. 1b/2; seeds that cover different task sets are different cells.

Tables. One per (kind, task, metric, protocol): rows are pre-training datasets, columns methods (the paper's
Fig. 2 layout). Written to ``report.md`` and to ``tables/<kind>__<task>__<metric>[__<protocol>].csv`` (wide),
plus ``summary.csv`` (long: one row per cell).

Scatter (paper Fig. 1b). x: objectness per (dataset, method), by default ``jaccard_void_bug``, the reference
formula's Jaccard (void pixels counted in the union), which is the paper's number; y: manipulation success
averaged over all tasks (all suites) and seeds for the same (dataset, method), from the manipulation protocol
with the most tasks. The void-correct ``jaccard`` (ours) is written beside x in the CSV. Pearson's r over the
matched points. Written once manipulation results exist (``objectness_vs_success.png`` and ``.csv``).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Optional

import numpy as np

from evals.errors import EvalInputError
from evals.results import UNKNOWN, load_all_records

MANIPULATION_KIND = "manipulation"
METRIC_ORDER = ("jaccard", "jaccard_void_bug", "instance_jaccard", "instance_jaccard_void_bug", "kbar", "top1", "top5",
                "success_rate", "success_rate_last")
MEAN_OVER_TASKS = "mean over tasks"


def _mean_std(values: list[float]) -> tuple[float, float, int]:
    arr = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=float)
    if arr.size == 0:
        return float("nan"), float("nan"), 0
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0, int(arr.size)


# Fields that define a protocol, per kind: numbers that differ in any of them are never averaged together.
PROTOCOL_FIELDS: dict[str, tuple[str, ...]] = {
    "objectness": ("map_kind", "fraction"),
    "robot-objectness": ("map_kind", "fraction"),
    "kbar": ("kbar_stage",),
    "knn": ("k", "pool", "temperature"),
    MANIPULATION_KIND: ("suite", "success_rule_setting", "success_rule", "preset", "pool_head", "mlp",
                        "action_repeat", "frames", "steps", "num_demos", "num_episodes", "input"),
}
# The manipulation mean over tasks spans suites, whose own rules, clocks and cameras differ by design.
MEAN_PROTOCOL_FIELDS = ("success_rule_setting", "preset", "pool_head", "mlp", "steps", "num_demos", "num_episodes",
                        "input")
METRIC_LABELS = {"jaccard": "jaccard (void-correct, ours)",
                 "jaccard_void_bug": "jaccard_void_bug (reference formula: void in the union; the paper's)",
                 "instance_jaccard": "instance_jaccard (void-correct, ours)",
                 "instance_jaccard_void_bug": "instance_jaccard_void_bug (reference formula)",
                 "kbar": "kbar (eval-time K̄; the paper's Tables 3/5 K̄ is training-time: slotmim-train logs it)"}


def protocol_of(record: dict, fields: Optional[tuple[str, ...]] = None) -> str:
    """``field=value, ...`` of the protocol fields a record carries (empty when it carries none)."""
    fields = PROTOCOL_FIELDS.get(record["kind"], ()) if fields is None else fields
    if record["kind"] == MANIPULATION_KIND and "success_rule_setting" not in record and "success_rule" in record:
        record = {**record, "success_rule_setting": record["success_rule"]}  # results from before the setting
    return ", ".join(f"{f}={record[f]}" for f in fields if record.get(f) is not None)


def method_label(record: dict) -> str:
    """The method column of a record: the method its weights state; a record whose method is unknown is its own
    column, labelled by the encoder (its weights file), so it is never averaged with another encoder's."""
    method = record.get("method") or UNKNOWN
    return f"{UNKNOWN}: {record['encoder']}" if method == UNKNOWN else str(method)


def sample_key(record: dict, index: int) -> tuple:
    """Records that measure one encoder (same encoder_id) with one seed are one sample (a run and its export, a
    checkpoint and its backbone-only copy, a rerun); records from before encoder ids are each their own."""
    if record.get("encoder_id"):
        return ("encoder", record["encoder_id"], record.get("seed"))
    return ("record", index)


def _samples(members: list[tuple[int, dict]]) -> list[float]:
    per: dict[tuple, list[float]] = defaultdict(list)
    for index, m in members:
        if m["value"] is not None and not math.isnan(m["value"]):
            per[sample_key(m, index)].append(m["value"])
    return [float(np.mean(v)) for v in per.values()]


def aggregate(records: list[dict]) -> list[dict]:
    """One cell per (kind, task, metric, protocol, pretrain_dataset, method): mean, std, n (samples: distinct
    encoders x seeds), records (how many records went in), unit."""
    groups: dict[tuple, list[tuple[int, dict]]] = defaultdict(list)
    for index, r in enumerate(records):
        groups[(r["kind"], r["task"], r["metric"], protocol_of(r), r["pretrain_dataset"], method_label(r))].append(
            (index, r))
    cells = []
    for (kind, task, metric, protocol, dataset, method), members in groups.items():
        mean, std, n = _mean_std(_samples(members))
        cells.append(dict(kind=kind, task=task, metric=metric, protocol=protocol, pretrain_dataset=dataset,
                          method=method, mean=mean, std=std, n=n, records=len(members),
                          unit=members[0][1].get("unit", ""), encoders=sorted({m["encoder"] for _, m in members})))
    # manipulation: average over tasks per (dataset, method, encoder, seed, metric, protocol), then over samples
    per_seed: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    suites_of: dict[str, str] = {}
    for index, r in enumerate(records):
        if r["kind"] == MANIPULATION_KIND and r["value"] is not None:
            key = (r["metric"], protocol_of(r, MEAN_PROTOCOL_FIELDS), r["pretrain_dataset"], method_label(r),
                   r.get("encoder_id") or r["encoder"], r["seed"])
            per_seed[key][r["task"]].append(r["value"])
            suites_of[r["task"]] = str(r.get("suite", "metaworld"))
    by_group: dict[tuple, list[float]] = defaultdict(list)
    for (metric, protocol, dataset, method, _encoder, _seed), tasks in per_seed.items():
        counts = defaultdict(int)
        for task in tasks:
            counts[suites_of[task]] += 1
        coverage = f"{len(tasks)} tasks: " + " + ".join(f"{s} {n}" for s, n in sorted(counts.items()))
        full = f"{coverage}, {protocol}" if protocol else coverage
        mean_over_tasks = float(np.mean([np.mean(v) for v in tasks.values()]))
        by_group[(metric, full, dataset, method, len(tasks))].append(mean_over_tasks)
    for (metric, protocol, dataset, method, num_tasks), values in by_group.items():
        mean, std, n = _mean_std(values)
        cells.append(dict(kind=MANIPULATION_KIND, task=MEAN_OVER_TASKS, metric=metric, protocol=protocol,
                          pretrain_dataset=dataset, method=method, mean=mean, std=std, n=n, records=n,
                          unit="percent", num_tasks=num_tasks, encoders=[]))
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
    """Group cells into (kind, task, metric, protocol) tables: rows datasets, columns methods."""
    grouped: dict[tuple, list[dict]] = defaultdict(list)
    for cell in cells:
        grouped[(cell["kind"], cell["task"], cell["metric"], cell["protocol"])].append(cell)
    kind_order = {"objectness": 0, "kbar": 1, "knn": 2, MANIPULATION_KIND: 3}
    out = []
    def metric_rank(metric: str) -> tuple:
        return (METRIC_ORDER.index(metric) if metric in METRIC_ORDER else len(METRIC_ORDER), metric)

    for key in sorted(grouped, key=lambda k: (kind_order.get(k[0], 9), k[0], k[1] == MEAN_OVER_TASKS, k[1],
                                              metric_rank(k[2]), k[3])):
        members = grouped[key]
        datasets = sorted({c["pretrain_dataset"] for c in members}, key=_sort_key)
        methods = sorted({c["method"] for c in members}, key=_sort_key)
        lookup = {(c["pretrain_dataset"], c["method"]): c for c in members}
        out.append(dict(kind=key[0], task=key[1], metric=key[2], protocol=key[3], datasets=datasets,
                        methods=methods, lookup=lookup, unit=members[0]["unit"]))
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


DEFAULT_OBJECTNESS_PROTOCOLS = ("map_kind=attention, fraction=0.9", "map_kind=prototypes, fraction=0.99")


def pair_key(record: dict) -> str:
    """What the scatter pairs objectness and success on: the training run's config digest (so the pre-training
    seeds of one recipe are one point), else the encoder identity, else (records from before encoder ids) the
    encoder spec with its labels -- never the (dataset, method) labels alone, which two encoders can share."""
    if record.get("run_config"):
        return f"run:{record['run_config']}"
    if record.get("encoder_id"):
        return f"encoder:{record['encoder_id']}"
    return f"spec:{record['encoder']}|{record['pretrain_dataset']}|{method_label(record)}"


def _per_key(records: list[dict], choose_default: bool) -> dict[str, dict]:
    """key -> {"mean", "protocol", "label"}: per pairing key, one protocol (the default objectness protocols
    first, then the most records), the mean over its distinct encoders."""
    by_key: dict[str, dict[str, list[tuple[int, dict]]]] = defaultdict(lambda: defaultdict(list))
    for index, r in enumerate(records):
        by_key[pair_key(r)][protocol_of(r)].append((index, r))
    out = {}
    for key, protocols in by_key.items():
        protocol = sorted(protocols, key=lambda p: (choose_default and p not in DEFAULT_OBJECTNESS_PROTOCOLS,
                                                    -len(protocols[p]), p))[0]
        members = protocols[protocol]
        out[key] = {"mean": float(np.mean(_samples(members))), "protocol": protocol,
                    "label": (members[0][1]["pretrain_dataset"], method_label(members[0][1]))}
    return out


def scatter_points(records: list[dict], objectness_metric: str, success_metric: str) -> tuple[list[dict], dict]:
    """(points, unpaired). One point per training recipe (run config digest) or encoder (identity) with both an
    objectness and a manipulation number; y comes from ONE manipulation protocol, the one with the most tasks
    (then the most points), so the points never mix protocols. ``unpaired`` counts what found no partner:
    {"objectness": [labels], "manipulation": [labels], "no_identity": records paired by spec for lack of an id}."""
    def usable(r: dict) -> bool:
        return r["value"] is not None and not math.isnan(r["value"])

    x_records = [r for r in records if r["kind"] == "objectness" and r["metric"] == objectness_metric and usable(r)]
    ours_records = [r for r in records if r["kind"] == "objectness" and r["metric"] == "jaccard" and usable(r)]
    y_records = [r for r in records if r["kind"] == MANIPULATION_KIND and r["metric"] == success_metric and usable(r)]
    unpaired: dict = {"objectness": [], "manipulation": [],
                      "no_identity": sum(1 for r in x_records + y_records if pair_key(r).startswith("spec:"))}
    objectness = _per_key(x_records, True)
    ours = _per_key(ours_records, True)
    # manipulation: per (protocol, key, encoder, seed) the mean over tasks; then per (coverage protocol, key)
    per_seed: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    suites_of: dict[str, str] = {}
    labels: dict[str, tuple] = {}
    for r in y_records:
        key = pair_key(r)
        per_seed[(protocol_of(r, MEAN_PROTOCOL_FIELDS), key, r.get("encoder_id"), r["seed"])][r["task"]].append(
            r["value"])
        suites_of[r["task"]] = str(r.get("suite", "metaworld"))
        labels.setdefault(key, (r["pretrain_dataset"], method_label(r)))
    success_samples: dict[tuple, list[float]] = defaultdict(list)
    tasks_of: dict[str, int] = {}
    for (protocol, key, _encoder, _seed), tasks in per_seed.items():
        counts: dict[str, int] = defaultdict(int)
        for task in tasks:
            counts[suites_of[task]] += 1
        coverage = f"{len(tasks)} tasks: " + " + ".join(f"{s} {n}" for s, n in sorted(counts.items()))
        full = f"{coverage}, {protocol}" if protocol else coverage
        tasks_of[full] = len(tasks)
        success_samples[(full, key)].append(float(np.mean([np.mean(v) for v in tasks.values()])))
    if not success_samples:
        unpaired["objectness"] = sorted("/".join(v["label"]) for v in objectness.values())
        return [], unpaired
    paired_per_protocol: dict[str, int] = defaultdict(int)
    for full, key in success_samples:
        paired_per_protocol[full] += key in objectness
    chosen = max(paired_per_protocol, key=lambda p: (tasks_of[p], paired_per_protocol[p], p))
    success = {key: values for (full, key), values in success_samples.items() if full == chosen}
    points = []
    for key in sorted(set(objectness) & set(success), key=lambda k: (objectness[k]["label"], k)):
        mean, std, n = _mean_std(success[key])
        dataset, method = objectness[key]["label"]
        points.append(dict(pretrain_dataset=dataset, method=method, key=key, objectness=objectness[key]["mean"],
                           jaccard_ours=ours[key]["mean"] if key in ours else float("nan"), success=mean,
                           success_std=std, seeds=n, num_tasks=tasks_of[chosen], protocol=chosen))
    unpaired["objectness"] = sorted("/".join(objectness[k]["label"]) for k in set(objectness) - set(success))
    unpaired["manipulation"] = sorted("/".join(labels[k]) for k in set(success) - set(objectness))
    return points, unpaired


def unpaired_note(unpaired: dict) -> str:
    def names(labels: list[str]) -> str:
        return ", ".join(labels[:4]) + (" ..." if len(labels) > 4 else "")

    parts = []
    if unpaired.get("objectness"):
        parts.append(f"{len(unpaired['objectness'])} objectness point(s) without manipulation results "
                     f"({names(unpaired['objectness'])})")
    if unpaired.get("manipulation"):
        parts.append(f"{len(unpaired['manipulation'])} manipulation point(s) without objectness results "
                     f"({names(unpaired['manipulation'])})")
    if unpaired.get("no_identity"):
        parts.append(f"{unpaired['no_identity']} record(s) without an encoder identity paired by their encoder spec")
    return "unpaired: " + "; ".join(parts) if parts else "unpaired: none"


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
    objectness_metric: str = "jaccard_void_bug",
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
        writer.writerow(["kind", "task", "metric", "protocol", "unit", "pretrain_dataset", "method", "mean", "std",
                         "n"])
        for c in sorted(cells, key=lambda c: (c["kind"], c["task"], c["metric"], c["protocol"], c["pretrain_dataset"],
                                              c["method"])):
            writer.writerow([c["kind"], c["task"], c["metric"], c["protocol"], c["unit"], c["pretrain_dataset"],
                             c["method"], f"{c['mean']:.4f}", f"{c['std']:.4f}", c["n"]])
    protocols_per_table: dict[tuple, int] = defaultdict(int)
    for table in all_tables:
        protocols_per_table[(table["kind"], table["task"], table["metric"])] += 1
    for table in all_tables:
        name = f"{_safe(table['kind'])}__{_safe(table['task'])}__{_safe(table['metric'])}"
        if protocols_per_table[(table["kind"], table["task"], table["metric"])] > 1 and table["protocol"]:
            name += f"__{_safe(table['protocol'])[:80]}"
        name += ".csv"
        with open(out_dir / "tables" / name, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["pretrain_dataset", *table["methods"]])
            for d in table["datasets"]:
                row = []
                for m in table["methods"]:
                    cell = table["lookup"].get((d, m))
                    row.append("" if cell is None or cell["n"] == 0 else f"{cell['mean']:.4f}")
                writer.writerow([d, *row])

    points, unpaired = scatter_points(records, objectness_metric, success_metric)
    r = pearson_r([p["objectness"] for p in points], [p["success"] for p in points])
    scatter_png = None
    has_manipulation = any(c["kind"] == MANIPULATION_KIND for c in cells)
    if points:
        scatter_png = plot_scatter(points, r, out_dir / "objectness_vs_success.png", objectness_metric, success_metric)
        with open(out_dir / "objectness_vs_success.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["pretrain_dataset", "method", objectness_metric, "jaccard_ours_void_correct",
                             f"{success_metric}_mean", "std", "seeds", "num_tasks", "protocol"])
            for p in points:
                writer.writerow([p["pretrain_dataset"], p["method"], f"{p['objectness']:.4f}",
                                 f"{p['jaccard_ours']:.4f}", f"{p['success']:.4f}", f"{p['success_std']:.4f}",
                                 p["seeds"], p["num_tasks"], p["protocol"]])
        notes.append((f"objectness vs success: Pearson r = {r:.3f} over {len(points)} points paired by encoder"
                      if not math.isnan(r) else f"objectness vs success: {len(points)} point(s), r undefined")
                     + f"; {unpaired_note(unpaired)}")
    elif has_manipulation:
        notes.append(f"scatter skipped: no encoder (or training recipe) has both objectness {objectness_metric!r} "
                     f"and manipulation {success_metric!r} results; {unpaired_note(unpaired)}")
    else:
        notes.append("scatter skipped: no manipulation results yet")

    lines = ["# Evaluation report", "",
             f"{len(records)} records from {len({r['source_file'] for r in records})} result files. "
             "Cells: mean over samples, one per distinct encoder and seed (± std, n when more than one). "
             "Objectness and k-NN in %, K̄ in prototypes.",
             ""]
    merged = sum(c["records"] - c["n"] for c in cells if c["task"] != MEAN_OVER_TASKS and c["n"])
    if merged:
        lines += [f"{merged} records repeat an encoder already counted under the same protocol (a run and its "
                  "export, a copy of the same weights, a rerun): each encoder and seed is one sample.", ""]
    if skipped:
        lines += [f"Skipped {len(skipped)} files that are not result files: " + ", ".join(skipped[:5])
                  + (" ..." if len(skipped) > 5 else ""), ""]
    current_kind = None
    for table in all_tables:
        if table["kind"] != current_kind:
            current_kind = table["kind"]
            lines += [f"## {current_kind}", ""]
        lines += [f"### {table['task']} — {METRIC_LABELS.get(table['metric'], table['metric'])}", ""]
        if table["protocol"]:
            lines += [f"protocol: {table['protocol']}", ""]
        lines += [_table_markdown(table), ""]
    lines += ["## Objectness vs. manipulation success", ""]
    if scatter_png is not None:
        r_text = "undefined" if math.isnan(r) else f"{r:.3f}"
        lines += [f"Pearson r = {r_text} over {len(points)} encoders (paired by training run config or encoder "
                  f"identity; {unpaired_note(unpaired)}) "
                  f"(x: objectness {METRIC_LABELS.get(objectness_metric, objectness_metric)}; y: {success_metric} "
                  f"averaged over tasks, then seeds; manipulation protocol: {points[0]['protocol']}).", "",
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
        "unpaired": unpaired,
        "notes": notes,
        "tables": [(t["kind"], t["task"], t["metric"]) for t in all_tables],
    }
