"""Weighted k-NN over catalogs (webdataset shards + Parquet rows), DINO voting."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from typer.testing import CliRunner

from evals.catalogs import CatalogImages, CatalogRows, read_catalog
from evals.cli import app
from evals.encoders import load_encoder
from evals.errors import EvalInputError
from evals.knn import evaluate_knn, weighted_knn
from slotmim_core.catalogs import CatalogNotFound
from tests.helpers import one_line_error as _message
from tests.helpers.voc_trees import separable_images, write_toy_catalog

torch.set_num_threads(2)
COLORS = [(200, 30, 30), (30, 200, 30), (30, 30, 200), (200, 200, 30), (30, 200, 200), (120, 120, 120)]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("knn")
    train = write_toy_catalog(root, *separable_images(4, COLORS, seed=0), name="toy-train")
    test = write_toy_catalog(root, *separable_images(2, COLORS, seed=1), name="toy-test")
    images, labels = separable_images(2, COLORS[:2], seed=2)
    unlabelled = write_toy_catalog(root, images, [None] * len(images), name="toy-unlabelled")
    return train, test, unlabelled


def test_weights_follow_dino_voting():
    # two neighbours of class 0 at similarity 0.5 lose to one of class 1 at 0.9: exp(0.9/T) > 2 exp(0.5/T)
    train = F.normalize(torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), dim=1)
    labels = torch.tensor([0, 0, 1])
    test = F.normalize(torch.tensor([[0.5, 0.9]]), dim=1)  # closer to the class-1 direction
    out = weighted_knn(train, labels, test, torch.tensor([1]), num_classes=2, k=3, temperature=0.07)
    sims = (test @ train.t())[0]
    assert 2 * math.exp(sims[0] / 0.07) < math.exp(sims[2] / 0.07)
    assert out["predictions"].tolist() == [1] and out["top1"] == 100.0
    # with a high temperature the vote is nearly a plain majority: class 0 wins
    flat = weighted_knn(train, labels, test, torch.tensor([1]), 2, k=3, temperature=100.0)
    assert flat["predictions"].tolist() == [0]


def test_small_sets_and_k_clipping():
    generator = torch.Generator().manual_seed(0)
    train = F.normalize(torch.randn(7, 16, generator=generator), dim=1)
    labels = torch.arange(7) % 3
    test = train[:3] + 0.01  # 3 test images (< 100: DINO's chunking would divide by zero-size chunks)
    out = weighted_knn(train, labels, F.normalize(test, dim=1), labels[:3], num_classes=3, k=20)
    assert out["k"] == 7 and out["top5"] == 100.0  # top-5 over 3 classes is top-3
    # k = 20 clipped to all 7 train images: the vote, written out independently
    sims = F.normalize(test, dim=1) @ train.t()
    votes = torch.zeros(3, 3).index_add_(1, labels, (sims / 0.07).exp())
    assert out["predictions"].tolist() == votes.argmax(1).tolist()
    assert out["top1"] == 100.0 * (votes.argmax(1) == labels[:3]).sum().item() / 3
    big = weighted_knn(train, labels, F.normalize(test, dim=1), labels[:3], num_classes=3, k=1)
    assert big["top1"] == 100.0  # the nearest neighbour of a near-copy is itself


def test_top1_and_top5_differ_and_chunks_keep_their_labels():
    """Five test images, each nearest to a train image of the wrong class but with its own class second: top-1
    is 0 %, top-2 (top-5 over 2 classes) 100 %; chunked by 2, every chunk is scored against its own labels."""
    train = F.normalize(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), dim=1)
    train_labels = torch.tensor([0, 1])
    test = F.normalize(torch.tensor([[1.0, 0.1], [0.1, 1.0], [1.0, 0.2], [0.2, 1.0], [1.0, 0.3]]), dim=1)
    wrong = torch.tensor([1, 0, 1, 0, 1])  # the label of the *other* train image
    for chunk in (256, 2):
        out = weighted_knn(train, train_labels, test, wrong, num_classes=2, k=2, chunk_size=chunk)
        assert (out["top1"], out["top5"], out["k"]) == (0.0, 100.0, 2)
        assert out["predictions"].tolist() == [0, 1, 0, 1, 0]
        right = weighted_knn(train, train_labels, test, 1 - wrong, num_classes=2, k=2, chunk_size=chunk)
        assert (right["top1"], right["top5"]) == (100.0, 100.0)
    mixed = torch.tensor([0, 1, 1, 0, 0])  # right, right, wrong, wrong, right: chunks of 2 differ
    assert weighted_knn(train, train_labels, test, mixed, 2, k=1, chunk_size=2)["top1"] == 60.0


def test_catalog_reader_reads_tar_members(toy):
    train, _, _ = toy
    rows = read_catalog(train, require_labels=True)
    dataset = CatalogImages(rows, img_size=64)
    index, image, label = dataset[7]
    assert image.shape == (3, 64, 64) and image.dtype == torch.uint8 and label == -1  # no class map given
    assert abs(image.float().mean(dim=(1, 2)) - torch.tensor(COLORS[1], dtype=torch.float)).max() < 10
    subset = read_catalog(train, require_labels=True, where="label = 'n00000002'")
    assert len(subset.ids) == 4 and set(subset.labels) == {"n00000002"}


def test_separable_toy_catalog_reaches_100(toy):
    train, test, _ = toy
    encoder = load_encoder("timm:vit_tiny_patch16_224", img_size=64)
    result = evaluate_knn(encoder, read_catalog(train, require_labels=True), read_catalog(test, require_labels=True),
                          pool="cls", batch_size=16)  # the CLI test below covers the default, pool="mean"
    assert result.top1 == 100.0 and result.top5 == 100.0
    assert (result.num_train, result.num_test, result.num_classes, result.k) == (24, 12, 6, 20)


def test_catalog_errors(toy, tmp_path):
    _, _, unlabelled = toy
    with pytest.raises(EvalInputError, match="has no labels"):
        read_catalog(unlabelled, require_labels=True)
    with pytest.raises(CatalogNotFound, match="has no catalog.parquet"):  # the core's error, passed through
        read_catalog(tmp_path)
    with pytest.raises(EvalInputError, match="bad --where clause"):
        read_catalog(unlabelled, where="no_such_column = 1")
    with pytest.raises(EvalInputError, match="selects no images"):
        read_catalog(unlabelled, where="label = 'zzz'")


def test_knn_cli(toy, tmp_path):
    train, test, unlabelled = toy
    out = tmp_path / "knn.json"
    args = ["knn", "-e", "timm:vit_tiny_patch16_224", "--train", str(train), "--test", str(test), "--img-size", "64",
            "--method", "random-init", "--pretrain-dataset", "none", "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    payload = json.loads(out.read_text())
    records = {r["metric"]: r for r in payload["records"]}
    assert records["top1"]["value"] == 100.0 and records["top1"]["task"] == "toy-test" and records["top1"]["k"] == 20
    assert records["top1"]["pool"] == "mean"  # the reference's features by default
    assert payload["details"]["num_classes"] == 6
    bad = CliRunner().invoke(app, ["knn", "-e", "timm:vit_tiny_patch16_224", "--train", str(unlabelled),
                                   "--test", str(test)])
    assert bad.exit_code == 2 and "has no labels" in bad.output and "Traceback" not in bad.output


def test_resize_center_crop_matches_torchvision():
    """Resize(256) + CenterCrop(224), bicubic: the same pixels as torchvision on odd sizes and JPEGs."""
    import io

    from PIL import Image
    from torchvision import transforms as T

    from evals.catalogs import resize_center_crop

    reference = T.Compose([T.Resize(256, interpolation=T.InterpolationMode.BICUBIC), T.CenterCrop(224)])
    rng = np.random.default_rng(0)
    for w, h in [(500, 375), (333, 500), (641, 427), (257, 900), (1024, 683), (300, 300)]:
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(buf, "JPEG", quality=90)
        ours = np.asarray(resize_center_crop(Image.open(io.BytesIO(buf.getvalue())), 224))
        theirs = np.asarray(reference(Image.open(io.BytesIO(buf.getvalue())).convert("RGB")))
        assert np.array_equal(ours, theirs), (w, h)


def test_knn_cli_pool_and_unseen_labels(two_colour_catalog, tmp_path):
    toy = two_colour_catalog
    runner = CliRunner()
    result = runner.invoke(app, ["knn", "-e", "timm:vit_tiny_patch16_224", "--train", str(toy), "--test", str(toy),
                                 "--pool", "max", "--out", str(tmp_path / "x.json")])
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1  # CliRunner's program is "root"
    assert result.output.startswith("error: Invalid value for '--pool': 'max' is not one of 'mean', 'cls' (see `")
    for flag, value, message in (
            ("--k", "0", "error: --k must be a positive integer, got 0"),
            ("--temperature", "0", "error: --temperature must be a finite number above 0, got 0.0")):
        result = runner.invoke(app, ["knn", "-e", "timm:vit_tiny_patch16_224", "--train", str(toy), "--test", str(toy),
                                     flag, value, "--out", str(tmp_path / "x.json")])
        assert result.exit_code == 2 and result.output.strip() == message
    assert not (tmp_path / "x.json").exists()
    images, labels = separable_images(1, [(30, 30, 200), (200, 30, 30)], seed=1, size=40)
    other = write_toy_catalog(tmp_path / "cats", images, labels, name="other")  # label n00000000 is blue here
    out = tmp_path / "knn.json"
    result = runner.invoke(app, ["knn", "-e", "timm:vit_tiny_patch16_224", "--img-size", "32", "--train", str(toy),
                                 "--test", str(other), "--k", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    details = json.loads(out.read_text())["details"]
    assert details["num_test"] == 2 and details["test_unseen_labels"] == 0
    images, labels = separable_images(1, [(30, 30, 200)], seed=2, size=40)
    unseen = write_toy_catalog(tmp_path / "cats", images, ["n99999999"], name="unseen")
    result = runner.invoke(app, ["knn", "-e", "timm:vit_tiny_patch16_224", "--img-size", "32", "--train", str(toy),
                                 "--test", str(unseen), "--k", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "note: 1 test images carry labels absent from the train catalog (counted wrong)" in \
        " ".join(result.output.split())
    assert json.loads(out.read_text())["details"]["test_unseen_labels"] == 1


def test_knn_inputs():
    empty = torch.zeros(0, 4)
    assert _message(EvalInputError, weighted_knn, empty, torch.zeros(0, dtype=torch.long), torch.ones(1, 4),
                    torch.zeros(1, dtype=torch.long), 2) == "k-NN needs at least one train and one test image"
    rows = CatalogRows(Path("c.parquet"), ["a"], ["s.tar"], np.zeros(1), np.ones(1), labels=None)
    assert _message(EvalInputError, evaluate_knn, None, rows, rows) == \
        "k-NN needs labelled catalogs (read them with require_labels=True)"
