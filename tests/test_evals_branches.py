"""Edge branches of the evaluation package, each checked by value: catalog reading and the eval transform,
VOC tree checks, result files and the report's helpers, the CLI's option checks, k-NN inputs, and the
objectness maps (a duck-typed colour-detector encoder and tiny catalogs: no real network but one ViT-Tiny)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import typer
from PIL import Image
from typer.testing import CliRunner

from evals.catalogs import CatalogImages, CatalogRows, read_catalog, resize_center_crop
from evals.cli import app
from evals.cli_common import check_values, friendly
from evals.errors import EvalInputError
from evals.knn import evaluate_knn, weighted_knn
from evals.objectness import (
    best_object_ious,
    compute_maps,
    evaluate_objectness,
    kbar_over_catalog,
    mass_threshold,
    patch_label_counts,
    pixel_jaccard_reference,
    resolve_map_kind,
)
from evals.report import _mean_std, protocol_of
from evals.results import collect_result_files, infer_method, write_result
from evals.voc import VOCSegmentation, load_label_png, read_split_ids
from tests.helpers.voc_trees import ORACLE_SCENES, separable_images, write_toy_catalog, write_voc_tree

torch.set_num_threads(2)


def _message(exc_type, fn, *args, **kwargs) -> str:
    with pytest.raises(exc_type) as info:
        fn(*args, **kwargs)
    assert "\n" not in str(info.value)
    return str(info.value)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    images, labels = separable_images(3, [(200, 30, 30), (30, 200, 30)], size=40)
    return write_toy_catalog(tmp_path_factory.mktemp("toy"), images, labels)


# ------------------------------------------------------------------------------------- catalogs
def test_read_catalog_limit_and_columns(toy, tmp_path):
    assert _message(EvalInputError, read_catalog, toy, limit=0) == \
        "limit must be a positive number of images, got 0; leave it out to use every image"
    assert len(read_catalog(toy, limit=2).ids) == 2
    bare = tmp_path / "bare" / "catalog.parquet"
    bare.parent.mkdir()
    pq.write_table(pa.table({"id": ["a"], "shard": ["x.tar"]}), bare)
    assert _message(EvalInputError, read_catalog, bare) == \
        f"catalog {bare} lacks columns offset, size; rebuild it with `builders build`"


def test_resize_center_crop_sizes():
    rng = np.random.default_rng(0)
    exact = Image.fromarray(rng.integers(0, 256, (256, 256, 3), dtype=np.uint8))
    # already at the resize size (256 for 224): only the centre crop, the pixels untouched
    assert np.array_equal(np.array(resize_center_crop(exact, 224)), np.array(exact)[16:240, 16:240])
    flat = Image.new("RGB", (100, 60), (10, 200, 30))
    small = resize_center_crop(flat, 64, resize_ratio=0.5)  # shorter side 32 < 64: resized up to the crop
    assert small.size == (64, 64) and np.all(np.array(small) == (10, 200, 30))


def test_catalog_images_errors_and_unlabelled_rows(toy, tmp_path):
    rows = read_catalog(toy)
    unlabelled = CatalogRows(rows.path, rows.ids, rows.shards, rows.offsets, rows.sizes, labels=None)
    ds = CatalogImages(unlabelled, img_size=32)
    index, image, label = ds[1]
    assert index == 1 and image.shape == (3, 32, 32) and image.dtype == torch.uint8 and label == -1
    ds._pid = -1  # as in a forked DataLoader worker: descriptors are opened again there
    assert ds.read_bytes(0)[:2] == b"\xff\xd8" and ds._pid == os.getpid()
    missing = CatalogRows(rows.path, rows.ids, ["gone.tar"] * len(rows.ids), rows.offsets, rows.sizes, None)
    assert _message(EvalInputError, CatalogImages, missing) == \
        f"catalog {rows.path}: 1 shard(s) missing under {rows.path.parent / 'shards'} (first: gone.tar)"
    # a truncated copy of the shard
    copy = tmp_path / "copy"
    (copy / "shards").mkdir(parents=True)
    shard = rows.path.parent / "shards" / rows.shards[0]
    (copy / "shards" / rows.shards[0]).write_bytes(shard.read_bytes()[: int(rows.offsets[-1]) + 10])
    (copy / "catalog.parquet").write_bytes(rows.path.read_bytes())
    cut = CatalogImages(read_catalog(copy), img_size=32)
    assert _message(EvalInputError, cut.read_bytes, len(rows.ids) - 1) == \
        f"shard {copy / 'shards' / rows.shards[0]} is truncated at image {rows.ids[-1]}"


# ------------------------------------------------------------------------------------- VOC
def test_voc_tree_checks(tmp_path):
    root = write_voc_tree(tmp_path / "d", {"a": ORACLE_SCENES["2007_000001"]}, size=(64, 64), void_width=1)
    voc = root / "voc" / "VOCdevkit" / "VOC2012"
    assert _message(EvalInputError, read_split_ids, voc, "train") == (
        f"VOC split file {voc / 'ImageSets/Segmentation/train.txt'} is missing; "
        "the VOC2012 tree needs ImageSets/Segmentation/train.txt")
    (voc / "ImageSets/Segmentation/empty.txt").write_text("\n\n")
    assert _message(EvalInputError, read_split_ids, voc, "empty") == \
        f"VOC split file {voc / 'ImageSets/Segmentation/empty.txt'} lists no image ids"
    assert _message(EvalInputError, VOCSegmentation, root, size=0) == \
        "image size must be a positive number of pixels, got 0"
    assert _message(EvalInputError, VOCSegmentation, root, limit=0) == \
        "limit must be a positive number of images, got 0; leave it out to use every image"
    labels = load_label_png(voc / "SegmentationClass" / "a.png", 64)  # already that size: not resampled
    assert labels.shape == (64, 64) and set(np.unique(labels)) <= {0, 8, 255}
    (voc / "SegmentationObject" / "a.png").rename(voc / "a.png")
    (voc / "SegmentationObject").rmdir()
    assert _message(EvalInputError, read_split_ids, voc) == \
        f"VOC tree {voc} lacks SegmentationObject/; expected the VOCdevkit/VOC2012 layout"


# ------------------------------------------------------------------------------------- results and report
def test_write_result_converts_arrays_and_paths(tmp_path):
    path = write_result(tmp_path / "r.json", "kbar", [], details={"where": Path("/data/x"), "one": np.array([2.5])})
    assert json.loads(path.read_text())["details"] == {"where": "/data/x", "one": 2.5}
    with pytest.raises(TypeError) as info:
        write_result(tmp_path / "s.json", "kbar", [], details={"tags": {"a"}})
    assert str(info.value) == "not JSON serialisable: set"


def test_infer_method_and_result_files(tmp_path):
    # never a guess from the file name (issue 24: DINO's and iBOT's files are both checkpoint.pth)
    assert infer_method({"kind": "timm", "weights": "/w/dino_vitb16.pth"}) == "unknown"
    assert infer_method({"kind": "timm", "weights": "/w/checkpoint.pth", "method": "ibot"}) == "ibot"
    assert infer_method({"kind": "timm", "weights": None}) == "random-init"
    (tmp_path / "sub").mkdir()
    for name in ("a.json", "sub/b.jsonl", "sub/c.txt"):
        (tmp_path / name).write_text("{}")
    assert collect_result_files([tmp_path / "a.json", tmp_path / "sub"]) == [tmp_path / "a.json",
                                                                             tmp_path / "sub" / "b.jsonl"]


def test_report_helpers():
    assert all(math.isnan(v) for v in _mean_std([None, math.nan])[:2]) and _mean_std([])[2] == 0
    assert _mean_std([1.0, 3.0]) == (2.0, pytest.approx(math.sqrt(2)), 2)
    old = {"kind": "manipulation", "suite": "metaworld", "success_rule": "any", "steps": 10}
    assert protocol_of(old) == "suite=metaworld, success_rule_setting=any, success_rule=any, steps=10"


# ------------------------------------------------------------------------------------- CLI and k-NN
def test_knn_cli_pool_and_unseen_labels(toy, tmp_path):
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


def test_check_values_and_friendly_import_errors(capsys):
    assert _message(EvalInputError, check_values, {"score_threshold": -0.5}) == \
        "--score-threshold must be a finite number of 0 or more, got -0.5"
    check_values({"score_threshold": 0.0, "flag": True, "limit": None})

    @friendly
    def needs_slotmim():
        raise ImportError("No module named 'slotmim.checkpoint'")

    @friendly
    def needs_other():
        raise ImportError("No module named 'leftpad'")

    with pytest.raises(typer.Exit) as info:
        needs_slotmim()
    assert info.value.exit_code == 2
    assert " ".join(capsys.readouterr().err.split()) == \
        "error: the slotmim package is not importable (No module named 'slotmim.checkpoint')"
    with pytest.raises(ImportError, match="leftpad"):  # not ours: a bug, with its traceback
        needs_other()


def test_knn_inputs():
    empty = torch.zeros(0, 4)
    assert _message(EvalInputError, weighted_knn, empty, torch.zeros(0, dtype=torch.long), torch.ones(1, 4),
                    torch.zeros(1, dtype=torch.long), 2) == "k-NN needs at least one train and one test image"
    rows = CatalogRows(Path("c.parquet"), ["a"], ["s.tar"], np.zeros(1), np.ones(1), labels=None)
    assert _message(EvalInputError, evaluate_knn, None, rows, rows) == \
        "k-NN needs labelled catalogs (read them with require_labels=True)"


# ------------------------------------------------------------------------------------- objectness
class ColourEncoder:
    """Duck-typed encoder (the OracleEncoder idea of test_evals_objectness): prototype k scores 1 on patches of
    colour k, attention heads are the same detectors; 32 px images, 8 px patches."""

    spec = "colours"
    img_size, patch_size, grid_size = 32, 8, (4, 4)
    colors = torch.tensor([[128, 128, 128], [230, 20, 20], [20, 230, 20]], dtype=torch.float32) / 255
    num_prototypes = 3

    def __init__(self, prototypes: bool = True) -> None:
        self.has_prototypes = prototypes
        self.attention_checked = 0

    def require_attention(self) -> None:
        self.attention_checked += 1

    def _match(self, images):
        means = torch.nn.functional.avg_pool2d(images.float(), 8)
        return (((means[:, None] - self.colors[None, :, :, None, None]) ** 2).sum(2) < 0.05).float()

    def last_attention(self, images):
        return self._match(images)[:, 1:].flatten(2)

    def prototype_scores(self, images):
        return self._match(images)


def _two_colour_images() -> torch.Tensor:
    images = torch.full((2, 3, 32, 32), 128 / 255)
    images[:, :, :16, :16] = torch.tensor([230, 20, 20]).view(1, 3, 1, 1) / 255
    images[1, :, 16:, 16:] = torch.tensor([20, 230, 20]).view(3, 1, 1) / 255
    return images


def test_map_kinds_and_maps():
    enc = ColourEncoder()
    assert _message(EvalInputError, resolve_map_kind, enc, "heads") == \
        "unknown map kind 'heads'; expected auto, attention or prototypes"
    assert resolve_map_kind(enc, "prototypes") == "prototypes" and enc.attention_checked == 0
    assert resolve_map_kind(enc, "attention") == "attention" and enc.attention_checked == 1
    images = _two_colour_images()
    attention = compute_maps(enc, images, "attention")  # float images: used as they are
    assert attention.maps.shape == (2, 2, 16) and attention.candidates.all()
    assert attention.maps[0, 0].sum() == 4 and attention.maps[1, 1].sum() == 4 and attention.maps[0, 1].sum() == 0
    # no prototype carries more than 100 patches of mass: each image keeps its heaviest one
    fallback = compute_maps(enc, (images * 255).to(torch.uint8), "prototypes", score_threshold=100.0)
    assert fallback.fallbacks == 2 and fallback.candidates.sum(dim=1).tolist() == [1, 1]
    assert fallback.candidates[:, 0].all()  # grey background: the most patches
    assert fallback.active.tolist() == [2, 3]
    with pytest.raises(ValueError) as info:
        mass_threshold(attention.maps, 0.0)
    assert str(info.value) == "mass fraction must be in (0, 1], got 0.0"


def test_object_ious_without_objects():
    labels = np.zeros((32, 32), dtype=np.uint8)
    labels[:2] = 255
    result = best_object_ious(np.ones((1, 16), dtype=bool), labels, (4, 4), 8)
    assert result.labels.size == 0 and result.best.size == 0 and result.best_void_bug.size == 0
    fixed, bug = pixel_jaccard_reference(torch.ones(1, 16), torch.from_numpy(labels).long(), (4, 4), 8, 1.0)
    assert math.isnan(fixed) and math.isnan(bug)
    with pytest.raises(ValueError) as info:
        patch_label_counts(labels[:20], (4, 4), 8)
    assert str(info.value) == "label map (20, 32) is smaller than the 4×4 grid of 8px patches"


def test_evaluate_objectness_argument_checks(tmp_path):
    root = write_voc_tree(tmp_path / "d", {"a": ORACLE_SCENES["2007_000001"]}, size=(64, 64), void_width=1)
    enc = ColourEncoder()
    at_32 = VOCSegmentation(root, size=32)
    assert _message(EvalInputError, evaluate_objectness, enc, at_32, fraction=1.5) == \
        "fraction is the share of map mass kept: a number in (0, 1], got 1.5"
    assert _message(EvalInputError, evaluate_objectness, enc, at_32, batch_size=0) == \
        "batch_size must be >= 1 and workers >= 0, got 0 and 0"
    assert _message(EvalInputError, evaluate_objectness, enc, VOCSegmentation(root, size=64)) == \
        "VOC images are read at 64px but the encoder expects 32px; use the same size"


def test_kbar_over_a_catalog(tmp_path):
    assert _message(EvalInputError, kbar_over_catalog, ColourEncoder(prototypes=False), None) == \
        "K̄ needs prototypes; encoder colours has none (use a slotmim:<checkpoint> encoder)"
    grey = np.full((32, 32, 3), 128, dtype=np.uint8)
    half = grey.copy()
    half[:, :16] = (230, 20, 20)
    catalog = write_toy_catalog(tmp_path, [grey, half, half], [None] * 3)
    result = kbar_over_catalog(ColourEncoder(), read_catalog(catalog), batch_size=2)
    assert (result["kbar"], result["kbar_min"], result["kbar_max"], result["num_images"]) == \
        (pytest.approx(5 / 3), 1, 2, 3)
