"""slotmim-eval objectness / maps / encoders from the command line, and its one-line errors."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from evals.cli import app
from tests.helpers.voc_trees import ORACLE_SCENES, random_scenes, write_voc_tree

torch.set_num_threads(2)
VIT = "timm:vit_tiny_patch16_224"


@pytest.fixture(scope="module")
def voc(tmp_path_factory):
    scenes = {**ORACLE_SCENES, **random_scenes(2, size=(448, 448), seed=5)}
    return write_voc_tree(tmp_path_factory.mktemp("cli-voc"), scenes)


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_objectness_command_writes_result(voc, tmp_path):
    out = tmp_path / "o.json"
    result = invoke("objectness", "-e", VIT, "--voc-root", voc, "--method", "random-init", "--pretrain-dataset", "none",
                    "--seed", 0, "--batch-size", 4, "--per-image", "--out", out)
    assert result.exit_code == 0, result.output
    assert "Jaccard" in result.output and "void-buggy" in result.output
    payload = json.loads(out.read_text())
    assert payload["schema"] == "slotmim-eval/result/v1" and payload["kind"] == "objectness"
    records = {r["metric"]: r for r in payload["records"]}
    assert set(records) == {"jaccard", "jaccard_void_bug", "instance_jaccard", "instance_jaccard_void_bug"}
    for record in records.values():
        assert record["encoder"] == VIT and record["task"] == "voc2012-val" and record["seed"] == 0
        assert record["method"] == "random-init" and record["pretrain_dataset"] == "none"
        assert record["unit"] == "percent"
        assert 0 < record["value"] < 100
    assert records["jaccard"]["value"] >= records["jaccard_void_bug"]["value"]
    assert payload["encoder"]["arch"] == "vit_tiny_patch16_224" and payload["config"]["fraction"] == 0.9
    assert len(payload["details"]["per_image"]) == 5 and payload["details"]["num_images"] == 5


@pytest.mark.parametrize(
    "args, message",
    [
        (["objectness", "-e", VIT, "--voc-root", "{tmp}"], "no Pascal VOC 2012 tree under"),
        (["objectness", "-e", "vit_small", "--voc-root", "{voc}"], "bad encoder spec"),
        (["objectness", "-e", VIT, "--voc-root", "{voc}", "--maps", "prototypes"], "has no prototypes"),
        (["objectness", "-e", "timm:resnet18", "--voc-root", "{voc}"], "no CLS self-attention"),
        (["segments", "-e", VIT, "--voc-root", "{voc}"], "has no prototypes"),
        (["kbar", "-e", VIT, "--catalog", "{tmp}"], "has no catalog.parquet"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(voc, tmp_path, args, message):
    result = invoke(*[a.format(tmp=tmp_path, voc=voc) for a in args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert result.output.strip().startswith("error:")


def test_encoders_command_lists_kinds():
    result = invoke("encoders")
    assert result.exit_code == 0 and "timm" in result.output and "slotmim" in result.output


def test_maps_command_draws_attention_grid(voc, tmp_path):
    out = tmp_path / "maps.png"
    result = invoke("maps", "-e", "timm:vit_small_patch16_224", "--voc-root", voc, "--num-images", 3, "--out", out)
    assert result.exit_code == 0, result.output
    grid = np.asarray(Image.open(out).convert("RGB"))
    assert grid.shape[0] > 3 * 100 and grid.shape[1] > 8 * 100  # image, GT and 6 heads per row
    assert grid.std() > 20
    artifacts = Path(os.environ.get("EVALS_TEST_ARTIFACTS", tmp_path / "artifacts"))
    artifacts.mkdir(parents=True, exist_ok=True)
    shutil.copy(out, artifacts / "vit_attention_maps.png")
