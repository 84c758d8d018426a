"""A real cpu-smoke SlotMIM checkpoint (made by `slotmim-train`) through every evaluation that uses prototypes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from evals.cli import app
from evals.encoders import load_encoder
from evals.objectness import evaluate_objectness
from evals.voc import VOCSegmentation
from tests.helpers.voc_trees import random_scenes, render_scene, write_toy_catalog, write_voc_tree

torch.set_num_threads(2)
SIZE = 64  # the checkpoint's training size; the protocol's 224 works too (tested at 96 below) but costs 12x
pytest.importorskip("slotmim.cli", reason="the training package's CLI (slotmim-train) has not landed")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("slotmim-evals")
    scenes = random_scenes(8, size=(160, 120), seed=3)
    voc = write_voc_tree(root / "raw", scenes, size=(160, 120), void_width=2)
    images = [render_scene(objs, (160, 120), 0)[0] for objs in scenes.values()]
    catalog = write_toy_catalog(root / "catalogs", images, [None] * len(images), name="scenes")
    return root, voc, catalog


@pytest.fixture(scope="module")
def run_dir(data):
    """One training step of the cpu-smoke preset (ViT-Tiny/8 at 64 px, 64 prototypes) via the real CLI."""
    root, _, catalog = data
    out = root / "run"
    exe = shutil.which("slotmim-train") or str(Path(sys.executable).with_name("slotmim-train"))
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    cmd = [exe, "--catalog", str(catalog), "--preset", "cpu-smoke", "--max-steps", "1", "--batch-size", "4",
           "--out", str(out), "--set", "train.num_workers=0"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "checkpoints" / "last.pt").is_file()
    return out


def test_checkpoint_export_and_backbone_only(run_dir, tmp_path):
    from slotmim.export import export_teacher  # what `slotmim-train export` runs

    native = load_encoder(f"slotmim:{run_dir}", img_size=SIZE)
    assert native.has_prototypes and native.num_prototypes == 64 and "trained_img_size" not in native.info
    assert native.patch_size == 8 and native.grid_size == (8, 8)
    assert native.info["pretrain_dataset"] == "scenes"  # recorded by slotmim-train from its catalog
    images = torch.rand(2, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(0))
    scores = native.prototype_scores(images)
    assert scores.shape == (2, 64, 8, 8) and scores.abs().max() <= 1.0 + 1e-5  # cosines
    # evaluated at another size than trained: position embeddings resampled (e.g. the 224 protocol)
    larger = load_encoder(f"slotmim:{run_dir / 'checkpoints' / 'last.pt'}", img_size=96)
    assert larger.info["trained_img_size"] == SIZE
    assert larger.prototype_scores(torch.rand(1, 3, 96, 96)).shape == (1, 64, 12, 12)

    export, heads = export_teacher(run_dir / "checkpoints" / "last.pt", tmp_path / "teacher.safetensors")
    exported = load_encoder(f"slotmim:{export}", img_size=SIZE)
    torch.testing.assert_close(exported.prototype_scores(images), scores)
    heads.unlink()
    backbone_only = load_encoder(f"slotmim:{export}", img_size=SIZE)
    assert not backbone_only.has_prototypes and backbone_only.info["init"] == "slotmim-export"
    assert exported.info["pretrain_dataset"] == backbone_only.info["pretrain_dataset"] == "scenes"
    torch.testing.assert_close(backbone_only.forward_tokens(images), native.forward_tokens(images))


def test_objectness_with_prototypes_and_attention(run_dir, data):
    _, voc, _ = data
    encoder = load_encoder(f"slotmim:{run_dir}", img_size=SIZE)
    dataset = VOCSegmentation(voc, size=SIZE)
    protos = evaluate_objectness(encoder, dataset, batch_size=4)
    assert protos.map_kind == "prototypes" and protos.fraction == 0.99 and protos.score_threshold == 1.0
    assert 0 < protos.jaccard_void_bug <= protos.jaccard < 100 and 0 < protos.instance_jaccard < 100
    assert 1 <= protos.kbar <= 64 and protos.num_images == 8
    heads = evaluate_objectness(encoder, dataset, maps="attention", batch_size=4)
    assert heads.map_kind == "attention" and heads.fraction == 0.9 and heads.kbar is None
    assert 0 < heads.jaccard < 100


def test_cli_objectness_kbar_and_pictures(run_dir, data, tmp_path):
    root, voc, catalog = data
    runner = CliRunner()
    out = tmp_path / "obj.json"
    result = runner.invoke(app, ["objectness", "-e", f"slotmim:{run_dir}", "--voc-root", str(voc), "--batch-size", "4",
                                 "--img-size", str(SIZE), "--pretrain-dataset", "scenes", "--out", str(out)])
    assert result.exit_code == 0, result.output
    records = {r["metric"]: r for r in json.loads(out.read_text())["records"]}
    assert set(records) == {"jaccard", "jaccard_void_bug", "instance_jaccard", "instance_jaccard_void_bug", "kbar"}
    assert records["jaccard"]["method"] == "slotmim" and records["jaccard"]["map_kind"] == "prototypes"

    kbar_out = tmp_path / "kbar.json"
    result = runner.invoke(app, ["kbar", "-e", f"slotmim:{run_dir}", "--catalog", str(catalog), "--img-size", str(SIZE),
                                 "--out", str(kbar_out)])
    assert result.exit_code == 0, result.output
    kbar = json.loads(kbar_out.read_text())
    assert kbar["records"][0]["metric"] == "kbar" and 1 <= kbar["records"][0]["value"] <= 64
    assert kbar["details"]["num_images"] == 8

    maps_png, segments_png = tmp_path / "maps.png", tmp_path / "segments.png"
    result = runner.invoke(app, ["maps", "-e", f"slotmim:{run_dir}", "--voc-root", str(voc), "--num-images", "3",
                                 "--img-size", str(SIZE), "--columns", "4", "--out", str(maps_png)])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["segments", "-e", f"slotmim:{run_dir}", "--catalog", str(catalog),
                                 "--num-images", "8", "--img-size", str(SIZE), "--num-prototypes", "4", "--top", "3",
                                 "--out", str(segments_png)])
    assert result.exit_code == 0, result.output
    grid = np.asarray(Image.open(maps_png).convert("RGB"))
    assert grid.shape[0] > 3 * 100 and grid.shape[1] > 7 * 100  # 3 rows; image, GT, assignment + 4 maps
    assert grid.std() > 20  # not blank
    segments = np.asarray(Image.open(segments_png).convert("RGB"))
    assert segments.shape[0] > 3 * 100 and segments.shape[1] > 4 * 100 and segments.std() > 20
    # keep copies for a human look (tests/_artifacts is not tracked)
    artifacts = Path(os.environ.get("EVALS_TEST_ARTIFACTS", tmp_path / "artifacts"))
    artifacts.mkdir(parents=True, exist_ok=True)
    shutil.copy(maps_png, artifacts / "slotmim_maps.png")
    shutil.copy(segments_png, artifacts / "slotmim_segments.png")
