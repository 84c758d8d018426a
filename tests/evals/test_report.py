"""slotmim-eval report: result JSONs -> Markdown/CSV tables and the objectness-vs-success scatter."""

from __future__ import annotations

import csv
import json
import math
import re

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from evals.cli import app
from evals.errors import EvalInputError
from evals.report import _mean_std, build_report, pearson_r, protocol_of
from evals.results import SCHEMA, make_record, read_records, write_result

# (method, dataset) -> (Jaccard %, per-task success % for seeds 0..2)
FAKE = {
    ("dino", "inet-241k"): (48.0, [70, 72, 74]),
    ("dino", "coco-plus"): (40.0, [60, 61, 65]),
    ("ibot", "coco-plus"): (43.0, [64, 66, 62]),
    ("mae", "ego-241k"): (30.0, [50, 55, 45]),
    ("slotmim", "coco-plus"): (52.0, [80, 78, 82]),
}
TASKS = ("hammer", "door-open")


def write_fake_results(root):
    for (method, dataset), (jaccard, successes) in FAKE.items():
        enc = f"timm:vit_small_patch16_224@/w/{method}-{dataset}.pth"
        records = [
            make_record("objectness", enc, "jaccard", jaccard, method=method, pretrain_dataset=dataset,
                        task="voc2012-val"),
            make_record("objectness", enc, "jaccard_void_bug", jaccard - 1.0, method=method,
                        pretrain_dataset=dataset, task="voc2012-val"),
        ]
        write_result(root / "objectness" / f"{method}-{dataset}.json", "objectness", records)
        # manipulation results in the documented schema, one file per (task, seed), as the MW engineer writes them
        for seed, success in enumerate(successes):
            for offset, task in enumerate(TASKS):
                rec = {"kind": "manipulation", "encoder": enc, "method": method, "pretrain_dataset": dataset,
                       "task": task, "seed": seed, "metric": "success_rate", "value": success + (2 if offset else -2),
                       "unit": "percent", "episodes": 100}
                (root / "mw").mkdir(parents=True, exist_ok=True)
                (root / "mw" / f"{method}-{dataset}-{task}-{seed}.json").write_text(
                    json.dumps({"schema": SCHEMA, "kind": "manipulation", "records": [rec]}))
    (root / "build.json").write_text(json.dumps({"recipe": "demo", "schema": "builders/build/v1"}))


def test_report_tables_and_scatter(tmp_path):
    write_fake_results(tmp_path / "runs")
    summary = build_report([tmp_path / "runs"], tmp_path / "report")
    expected_x = [FAKE[k][0] for k in sorted(FAKE, key=lambda k: (k[1], k[0]))]
    expected_y = [np.mean(FAKE[k][1]) for k in sorted(FAKE, key=lambda k: (k[1], k[0]))]
    assert summary["pearson_r"] == pytest.approx(np.corrcoef(expected_x, expected_y)[0, 1])
    assert summary["pearson_r"] > 0.9
    assert len(summary["points"]) == 5
    assert summary["num_records"] == 5 * 2 + 5 * 3 * 2
    assert any("build.json" in s for s in summary["skipped"])

    markdown = (tmp_path / "report" / "report.md").read_text()
    assert "### voc2012-val — jaccard" in markdown and "### mean over tasks — success_rate" in markdown
    assert "| coco-plus | 40.0 | 43.0 | – | 52.0 |" in markdown  # dataset × method, missing cells dashed
    assert "Pearson r = " in markdown and "objectness_vs_success.png" in markdown
    with open(tmp_path / "report" / "tables" / "objectness__voc2012-val__jaccard.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["pretrain_dataset", "dino", "ibot", "mae", "slotmim"]
    assert rows[1][0] == "coco-plus" and float(rows[1][1]) == 40.0 and rows[1][3] == ""
    with open(tmp_path / "report" / "summary.csv") as f:
        long_rows = list(csv.DictReader(f))
    hammer = [r for r in long_rows if r["task"] == "hammer" and r["method"] == "slotmim"][0]
    assert float(hammer["mean"]) == pytest.approx(78.0) and hammer["n"] == "3"
    png = Image.open(tmp_path / "report" / "objectness_vs_success.png")
    assert png.size[0] > 400 and png.size[1] > 300


def test_report_without_manipulation_notes_missing_scatter(tmp_path):
    write_result(tmp_path / "r.json", "knn", [make_record("knn", "timm:vit_tiny_patch16_224", "top1", 12.5,
                                                          method="random-init", pretrain_dataset="none", task="toy")])
    summary = build_report([tmp_path], tmp_path / "out")
    assert summary["scatter"] is None and "no manipulation results" in summary["notes"][-1]
    assert "| none | 12.5 |" in (tmp_path / "out" / "report.md").read_text()


def test_record_readers_and_errors(tmp_path):
    lines = tmp_path / "x.jsonl"
    lines.write_text(json.dumps({"kind": "manipulation", "encoder": "e", "metric": "success_rate", "value": 5}) + "\n")
    assert read_records(lines)[0]["method"] == "unknown"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema": SCHEMA, "records": [{"kind": "knn", "encoder": "e", "value": 1}]}))
    with pytest.raises(EvalInputError, match="lacks metric"):
        read_records(bad)
    with pytest.raises(EvalInputError, match="does not exist"):
        build_report([tmp_path / "missing"], tmp_path / "o")
    assert np.isnan(pearson_r([1.0], [2.0]))


@pytest.mark.parametrize("text, message", [
    ("{not json\n{nor lines", r"neither JSON nor JSON Lines \(.* at line 1\)"),
    (json.dumps({"schema": SCHEMA, "records": {"kind": "knn"}}), "'records' must be a list"),
    (json.dumps("a string"), "expected a result object, a list of records or JSON Lines"),
    (json.dumps([7]), "a result record must be a JSON object, got int"),
    (json.dumps({"kind": "knn", "encoder": "e", "metric": "top1", "value": "high"}),
     "record value for 'top1' must be a number or null, got 'high'"),
    (json.dumps({"kind": "knn", "encoder": "e", "metric": "top1", "value": 1, "seed": 1.5}),
     "record seed must be an integer or null, got 1.5"),
])
def test_result_file_parser_errors_are_one_line(tmp_path, text, message):
    from evals.results import load_all_records

    path = tmp_path / "r.json"
    path.write_text(text)
    with pytest.raises(EvalInputError, match=message) as info:
        read_records(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    if SCHEMA in text:  # a result file with a malformed record: skipped with the reason, never fatal to a report
        records, skipped = load_all_records([tmp_path])
        assert records == [] and len(skipped) == 1 and skipped[0].startswith(f"{path} (")
        assert re.search(message, skipped[0])
    else:  # a .json without the schema may be any JSON (build.json): skipped and named
        assert load_all_records([tmp_path]) == ([], [f"{path} (not a result file)"])


def test_report_cli(tmp_path):
    write_fake_results(tmp_path / "runs")
    result = CliRunner().invoke(app, ["report", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")])
    assert result.exit_code == 0, result.output
    assert "Pearson r" in result.output
    empty = tmp_path / "empty"
    empty.mkdir()
    result = CliRunner().invoke(app, ["report", str(empty), "--out", str(tmp_path / "rep2")])
    assert result.exit_code == 2 and "no result records" in result.output


def test_report_never_mixes_protocols(tmp_path):
    """Same (dataset, method, task) under two success rules / suites: separate cells, separate means."""
    enc = "timm:vit_small_patch16_224"
    records = [make_record("objectness", enc, "jaccard_void_bug", 40.0, method="m", pretrain_dataset="d",
                           task="voc2012-val", map_kind="attention", fraction=0.9),
               make_record("objectness", enc, "jaccard_void_bug", 10.0, method="m", pretrain_dataset="d",
                           task="voc2012-val", map_kind="attention", fraction=0.5)]
    for task, suite, rule, value in [("hammer-v3", "metaworld", "more_than_10", 80.0),
                                     ("door-open-v3", "metaworld", "more_than_10", 60.0),
                                     ("micro", "kitchen", "more_than_5", 40.0),
                                     ("hammer-v3", "metaworld", "any", 10.0)]:
        setting = "any" if rule == "any" else "hu"
        records.append(make_record("manipulation", enc, "success_rate", value, method="m", pretrain_dataset="d",
                                   task=task, seed=0, suite=suite, success_rule=rule,
                                   success_rule_setting=setting, preset="paper"))
    write_result(tmp_path / "r.json", "mixed", records)
    summary = build_report([tmp_path], tmp_path / "out")
    with open(tmp_path / "out" / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    hammer = sorted(float(r["mean"]) for r in rows if r["task"] == "hammer-v3")
    assert hammer == [10.0, 80.0]  # two protocols, never (10 + 80) / 2
    means = {r["protocol"]: float(r["mean"]) for r in rows if r["task"] == "mean over tasks"}
    assert means == {"3 tasks: kitchen 1 + metaworld 2, success_rule_setting=hu, preset=paper": 60.0,
                     "1 tasks: metaworld 1, success_rule_setting=any, preset=paper": 10.0}
    objectness = sorted(float(r["mean"]) for r in rows if r["kind"] == "objectness")
    assert objectness == [10.0, 40.0]
    # the scatter takes y from the protocol with the most tasks (all suites), x from the reference formula
    (point,) = summary["points"]
    assert point["success"] == 60.0 and point["num_tasks"] == 3
    assert point["objectness"] == 40.0  # the default mass fraction (0.9) of attention maps, not 0.5
    assert "protocol: map_kind=attention, fraction=0.9" in (tmp_path / "out" / "report.md").read_text()


def test_report_helpers():
    assert all(math.isnan(v) for v in _mean_std([None, math.nan])[:2]) and _mean_std([])[2] == 0
    assert _mean_std([1.0, 3.0]) == (2.0, pytest.approx(math.sqrt(2)), 2)
    old = {"kind": "manipulation", "suite": "metaworld", "success_rule": "any", "steps": 10}
    assert protocol_of(old) == "suite=metaworld, success_rule_setting=any, success_rule=any, steps=10"


def test_cells_leave_missing_and_nan_values_out_of_their_samples():
    """A record without a value (None) or with NaN (e.g. robot objectness with no frame scored) is counted in the
    cell's records but is no sample: the mean and n are those of the numbers."""
    from evals.report import aggregate

    enc = "timm:vit_small_patch16_224"
    base = make_record("objectness", enc, "jaccard", 40.0, method="m", pretrain_dataset="d", task="voc2012-val")
    records = [dict(base, encoder=f"{enc}@{i}", encoder_id=f"e{i}", value=value)
               for i, value in enumerate([40.0, None, math.nan, 50.0])]
    (cell,) = aggregate(records)
    assert (cell["mean"], cell["n"], cell["records"]) == (45.0, 2, 4)
    (empty,) = aggregate(records[1:3])
    assert math.isnan(empty["mean"]) and (empty["n"], empty["records"]) == (0, 2)
