"""Issue 15, evaluation side: damaged inputs and bad values are one `error:` line and exit 2, no traceback,
no result file (through `slotmim-eval`, in-process and as a real subprocess with DataLoader workers)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from evals.cli import app
from tests.helpers.voc_trees import ORACLE_SCENES, write_voc_tree

VIT = "timm:vit_tiny_patch16_224"
BIN = Path(sys.executable).parent


def _one_line(output: str) -> str:
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in output, output[-3000:]
    return lines[0]


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture()
def voc(tmp_path):
    return write_voc_tree(tmp_path / "data", ORACLE_SCENES)


@pytest.mark.parametrize("damaged", ["JPEGImages/2007_000002.jpg", "SegmentationClass/2007_000002.png",
                                     "SegmentationObject/2007_000002.png"])
def test_garbage_voc_files_are_one_line(voc, tmp_path, damaged):
    target = voc / "voc" / "VOCdevkit" / "VOC2012" / damaged
    target.write_bytes(target.read_bytes()[:60])  # the header survives, the data does not
    out = tmp_path / "o.json"
    result = invoke("objectness", "-e", VIT, "--voc-root", voc, "--img-size", 32, "--out", out)
    assert result.exit_code == 2, result.output
    assert "does not decode" in _one_line(result.output) and damaged.split("/")[1] in result.output
    assert not out.exists()
    # the same from a DataLoader worker process, in a real subprocess
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "300"}
    proc = subprocess.run([str(BIN / "slotmim-eval"), "objectness", "-e", VIT, "--voc-root", str(voc), "--img-size",
                           "32", "--workers", "1", "--out", str(out)], capture_output=True, text=True, env=env,
                          timeout=300)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "does not decode" in _one_line(proc.stderr) and damaged.split("/")[1] in proc.stderr
    assert not out.exists()


@pytest.mark.parametrize("args, message", [
    (["--img-size", 0], "--img-size must be a positive integer, got 0"),
    (["--batch-size", 0], "--batch-size must be a positive integer, got 0"),
    (["--limit", 0], "--limit must be a positive integer, got 0"),
    (["--fraction", 2], "--fraction is the share"),
    (["--fraction", "nan"], "--fraction is the share"),
    (["--workers", -1], "--workers must be 0 or more"),
    (["--temperature", 0], "--temperature must be a finite number above 0"),
])
def test_out_of_range_values_are_one_line_and_write_nothing(voc, tmp_path, args, message):
    out = tmp_path / "o.json"
    result = invoke("objectness", "-e", VIT, "--voc-root", voc, *args, "--out", out)
    assert result.exit_code == 2, result.output
    assert message in _one_line(result.output)
    assert not out.exists()


def test_limit_zero_on_catalog_commands(tmp_path):
    from tests.helpers.voc_trees import separable_images, write_toy_catalog

    images, labels = separable_images(2, [(200, 30, 30), (30, 200, 30)])
    catalog = write_toy_catalog(tmp_path / "cat", images, labels)
    for args in (["kbar", "-e", VIT, "--catalog", catalog, "--limit", 0],
                 ["knn", "-e", VIT, "--train", catalog, "--test", catalog, "--limit-train", 0]):
        out = tmp_path / "r.json"
        result = invoke(*args, "--out", out)
        assert result.exit_code == 2, result.output
        assert "must be a positive integer, got 0" in _one_line(result.output)
        assert not out.exists()


def test_result_files_are_strict_json(tmp_path):
    import json
    import math

    import numpy as np

    from evals.results import make_record, write_result

    record = make_record("kbar", VIT, "kbar", math.nan, unit="count", method="m", pretrain_dataset="none", task="t")
    path = write_result(tmp_path / "r.json", "kbar", [record],
                        details={"kbar": float("nan"), "spread": np.float32("inf"), "ok": np.float64(1.5)})

    def refuse(constant):
        raise AssertionError(f"{constant} is not JSON")

    payload = json.loads(path.read_text(), parse_constant=refuse)
    assert payload["records"][0]["value"] is None
    assert payload["details"] == {"kbar": None, "spread": None, "ok": 1.5}
