"""Objectness (VOC Jaccard, K̄) on generated VOC trees with known masks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from evals.catalogs import read_catalog
from evals.errors import EvalInputError
from evals.objectness import (
    ObjectIoU,
    ObjectnessAccumulator,
    best_object_ious,
    compute_maps,
    evaluate_objectness,
    kbar_over_catalog,
    mass_threshold,
    patch_label_counts,
    pixel_jaccard_reference,
    resolve_map_kind,
)
from evals.voc import VOCSegmentation
from tests.helpers import one_line_error as _message
from tests.helpers.voc_trees import (
    ORACLE_SCENES,
    random_scenes,
    save_palette_png,
    write_toy_catalog,
    write_voc_tree,
)

torch.set_num_threads(2)
GRID, PATCH = (14, 14), 16


@pytest.fixture(scope="module")
def oracle_voc(tmp_path_factory):
    return write_voc_tree(tmp_path_factory.mktemp("oracle"), ORACLE_SCENES)


@pytest.fixture(scope="module")
def random_voc(tmp_path_factory):
    return write_voc_tree(tmp_path_factory.mktemp("random"), random_scenes(6), size=(480, 360), void_width=3)


def oracle_keep(labels: np.ndarray) -> np.ndarray:
    """One kept-patch mask per object: the patches holding its pixels (= its patch-aligned box, void ring included)."""
    counts = patch_label_counts(labels, GRID, PATCH)
    objects = [c for c in np.unique(labels) if c not in (0, 255)]
    return np.stack([counts[:, c] > 0 for c in objects])


class OracleEncoder:
    """Duck-typed encoder whose 'heads' / 'prototypes' are colour detectors matching the fixture's fills."""

    spec = "oracle"
    img_size, patch_size, grid_size = 224, PATCH, GRID
    colors = torch.tensor([[128, 128, 128], [230, 20, 20], [20, 230, 20], [20, 20, 230]], dtype=torch.float32) / 255

    def __init__(self, prototypes: bool = False) -> None:
        self.has_prototypes = prototypes

    def require_attention(self) -> None:
        pass

    def _patch_colour_match(self, images: torch.Tensor) -> torch.Tensor:
        means = torch.nn.functional.avg_pool2d(images.float(), PATCH)  # B×3×14×14
        dist = ((means[:, None] - self.colors[None, :, :, None, None]) ** 2).sum(2)  # B×4×14×14
        return (dist < 0.05).float()

    def last_attention(self, images):
        return self._patch_colour_match(images)[:, 1:].flatten(2)  # 3 heads: red, green, blue

    def prototype_scores(self, images):
        return self._patch_colour_match(images)  # cosine 1 for the matching prototype, 0 otherwise


def test_mass_threshold_keeps_top_mass():
    maps = torch.tensor([[0.5, 0.3, 0.15, 0.05], [0.05, 0.15, 0.3, 0.5]])
    # sorted ascending 0.05, 0.15, 0.3, 0.5 -> cumulative 0.05, 0.2, 0.5, 1.0
    assert mass_threshold(maps, 0.9).tolist() == [[True, True, True, False], [False, True, True, True]]
    assert mass_threshold(maps, 0.6).tolist() == [[True, True, False, False], [False, False, True, True]]
    assert mass_threshold(maps * 7.0, 0.6).tolist() == mass_threshold(maps, 0.6).tolist()  # scale-free
    assert mass_threshold(torch.tensor([[0.0, 0.0, 2.0, 2.0]]), 1.0).tolist() == [[False, False, True, True]]


def test_oracle_map_scores_one(oracle_voc):
    ds = VOCSegmentation(oracle_voc)
    for i in range(len(ds)):
        sample = ds.sample(i)
        labels = sample.classes.numpy()
        result = best_object_ious(oracle_keep(labels), labels, GRID, PATCH)
        np.testing.assert_allclose(result.best, 1.0)
        # the void-buggy script penalises a perfect map by the void ring it covers: |G| / |G ∪ ring|
        assert np.all(result.best_void_bug < 1.0)
        if i == 0:  # cat: 80×96 px box at 224, 2 px void ring inside it
            assert result.best_void_bug[0] == pytest.approx(76 * 92 / (80 * 96))
        instances = sample.instances.numpy()
        np.testing.assert_allclose(best_object_ious(oracle_keep(instances), instances, GRID, PATCH).best, 1.0)


def test_shifted_map_scores_formula(oracle_voc):
    labels = VOCSegmentation(oracle_voc).sample(0).classes.numpy()  # cat box x 32..112, y 48..144 at 224
    assert (labels == 8).sum() == 76 * 92 and (labels == 255).sum() == 80 * 96 - 76 * 92
    keep = np.zeros((1, 14, 14), dtype=bool)
    keep[0, 3:9, 3:8] = True  # the oracle shifted right by one patch
    result = best_object_ious(keep.reshape(1, -1), labels, GRID, PATCH)
    intersection = (110 - 48) * 92  # object interior x 34..110 within the kept columns x 48..128
    predicted = 5 * 6 * 16 * 16
    predicted_void = 2 * 2 * 64 + 2 * 92  # top/bottom ring rows over x 48..112, right ring column
    obj = 76 * 92
    assert result.best[0] == pytest.approx(intersection / (predicted - predicted_void + obj - intersection))
    assert result.best_void_bug[0] == pytest.approx(intersection / (predicted + obj - intersection))
    assert result.best[0] == pytest.approx(5704 / 8528)
    fixed, bug = pixel_jaccard_reference(torch.from_numpy(keep.reshape(1, -1)).float(), torch.from_numpy(labels).long(),
                                         GRID, PATCH, 1.0)
    assert (fixed, bug) == pytest.approx((5704 / 8528, 5704 / 8968))


def test_void_excluded_from_intersection_and_union(tmp_path):
    labels = np.zeros((32, 32), dtype=np.uint8)
    labels[:16, :16] = 1  # patch 0: object
    labels[:16, 16:] = 255  # patch 1: void
    keep = np.array([[True, True, False, False], [True, False, False, False], [False, True, False, False]])
    result = best_object_ious(keep, labels, (2, 2), 16)
    assert result.best[0] == 1.0  # covering void costs nothing
    assert result.best_void_bug[0] == 1.0  # the buggy union is right for the exact map...
    per_map = best_object_ious(keep[:1], labels, (2, 2), 16)
    assert per_map.best[0] == 1.0 and per_map.best_void_bug[0] == 0.5  # ...but counts covered void
    assert best_object_ious(keep[2:], labels, (2, 2), 16).best[0] == 0.0  # void never intersects an object
    # void inside the union only through the prediction: an object next to void, predicted exactly
    save_palette_png(labels, tmp_path / "m.png")
    from evals.voc import load_label_png

    np.testing.assert_array_equal(load_label_png(tmp_path / "m.png", None), labels)


def test_patch_counts_equal_pixel_reference(random_voc):
    ds = VOCSegmentation(random_voc)
    generator = torch.Generator().manual_seed(0)
    for i in range(len(ds)):
        labels = ds.sample(i).classes
        maps = torch.rand(5, 196, generator=generator) ** 4
        for fraction in (0.6, 0.9, 0.99):
            keep = mass_threshold(maps, fraction).numpy()
            fast = best_object_ious(keep, labels.numpy(), GRID, PATCH)
            slow = pixel_jaccard_reference(maps, labels.long(), GRID, PATCH, fraction)
            assert (fast.best.mean(), fast.best_void_bug.mean()) == pytest.approx(slow, abs=1e-12)
            assert np.all(fast.best >= fast.best_void_bug)


def test_average_over_objects_then_images():
    acc = ObjectnessAccumulator()
    def no_objects():
        return ObjectIoU(np.array([]), np.array([]), np.array([]))

    acc.add("a", ObjectIoU(np.array([1, 2]), np.array([1.0, 0.5]), np.array([0.8, 0.4])), no_objects())
    acc.add("b", ObjectIoU(np.array([1]), np.array([0.0]), np.array([0.0])), no_objects())
    acc.add("empty", no_objects(), no_objects())
    summary = acc.summary()
    assert summary["jaccard"] == pytest.approx(37.5)  # (0.75 + 0) / 2, not 1.5 / 3
    assert summary["jaccard_void_bug"] == pytest.approx(30.0)
    assert summary["num_images"] == 3 and summary["num_images_scored"] == 2
    assert summary["per_class"]["aeroplane"] == {"jaccard": 50.0, "jaccard_void_bug": 40.0, "count": 2}
    assert math.isnan(summary["instance_jaccard"])


@pytest.mark.parametrize("prototypes", [False, True])
def test_pipeline_with_oracle_encoder(oracle_voc, prototypes):
    ds = VOCSegmentation(oracle_voc)
    result = evaluate_objectness(OracleEncoder(prototypes), ds, fraction=None if prototypes else 1.0, batch_size=2)
    assert result.map_kind == ("prototypes" if prototypes else "attention")
    assert result.fraction == (0.99 if prototypes else 1.0)
    assert result.jaccard == pytest.approx(100.0)
    assert result.instance_jaccard == pytest.approx(100.0)
    # buggy number: mean over images of mean over objects of |G| / |G ∪ void ring| (the boxes' void rings)
    expected_bug = []
    for i in range(len(ds)):
        labels = ds.sample(i).classes.numpy()
        expected_bug.append(best_object_ious(oracle_keep(labels), labels, GRID, PATCH).best_void_bug.mean())
    assert result.jaccard_void_bug == pytest.approx(100 * np.mean(expected_bug))
    assert result.jaccard_void_bug < 95
    assert result.num_images == 3 and result.num_class_objects == 5 and result.num_instances == 5
    if prototypes:
        assert result.kbar == pytest.approx((2 + 3 + 3) / 3)  # background + one prototype per object
        assert result.fallback_images == 0
    else:
        assert result.kbar is None


def test_random_init_vit_gives_valid_numbers(random_voc):
    from evals.encoders import load_encoder

    encoder = load_encoder("timm:vit_small_patch16_224")
    result = evaluate_objectness(encoder, VOCSegmentation(random_voc), batch_size=4)
    assert result.map_kind == "attention" and result.fraction == 0.9
    for value in (result.jaccard, result.jaccard_void_bug, result.instance_jaccard, result.instance_jaccard_void_bug):
        assert 0.0 < value < 100.0
    assert result.jaccard >= result.jaccard_void_bug
    assert result.num_images == 6 and result.images_per_s > 0
    assert set(result.per_class) <= set(__import__("evals.voc", fromlist=["VOC_CLASSES"]).VOC_CLASSES)


def test_bad_voc_layouts_give_one_line_errors(tmp_path, oracle_voc):
    with pytest.raises(EvalInputError, match="no Pascal VOC 2012 tree under"):
        VOCSegmentation(tmp_path)
    broken = write_voc_tree(tmp_path / "broken", {"x1": ORACLE_SCENES["2007_000001"]})
    (broken / "voc/VOCdevkit/VOC2012/SegmentationObject/x1.png").unlink()
    with pytest.raises(EvalInputError, match="missing.*SegmentationObject/x1.png"):
        VOCSegmentation(broken)
    rgb_masks = write_voc_tree(tmp_path / "rgb", {"x2": ORACLE_SCENES["2007_000001"]})
    from PIL import Image

    path = rgb_masks / "voc/VOCdevkit/VOC2012/SegmentationClass/x2.png"
    Image.open(path).convert("RGB").save(path)
    with pytest.raises(EvalInputError, match="mode RGB"):
        VOCSegmentation(rgb_masks)[0]
    # every accepted entry point resolves to the same tree
    for root in (oracle_voc, oracle_voc / "voc", oracle_voc / "voc/VOCdevkit", oracle_voc / "voc/VOCdevkit/VOC2012"):
        assert len(VOCSegmentation(root)) == 3


def test_on_the_projects_sample_voc_tree(tmp_path):
    """The VOC tree of `builders sample-data` (unaligned multi-object scenes, void bands on outlines)."""
    sample_data = pytest.importorskip("builders.sample_data")
    sample_data.write_voc(tmp_path, np.random.default_rng(0), count=8, val_count=6)
    dataset = VOCSegmentation(tmp_path)
    assert len(dataset) == 6
    generator = torch.Generator().manual_seed(1)
    for i in range(len(dataset)):
        labels = dataset.sample(i).classes
        assert (labels == 255).any()  # the sample marks object outlines as void
        maps = torch.rand(4, 196, generator=generator) ** 3
        fast = best_object_ious(mass_threshold(maps, 0.9).numpy(), labels.numpy(), GRID, PATCH)
        slow = pixel_jaccard_reference(maps, labels.long(), GRID, PATCH, 0.9)
        assert (fast.best.mean(), fast.best_void_bug.mean()) == pytest.approx(slow, abs=1e-12)
        # a patch-level oracle (patches mostly covered by the object) beats random maps but is not perfect:
        # the sample's objects are not aligned to the patch grid
        counts = patch_label_counts(labels.numpy(), GRID, PATCH)
        objects = [c for c in np.unique(labels.numpy()) if c not in (0, 255)]
        oracle = best_object_ious(np.stack([counts[:, c] > PATCH * PATCH / 2 for c in objects]), labels.numpy(),
                                  GRID, PATCH)
        assert fast.best.mean() < oracle.best.mean() < 1.0 and np.all(oracle.best >= oracle.best_void_bug)
    from evals.encoders import load_encoder

    result = evaluate_objectness(load_encoder("timm:vit_tiny_patch16_224"), dataset, batch_size=6)
    assert 0 < result.jaccard_void_bug < result.jaccard < 100 and result.num_images_scored == 6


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
