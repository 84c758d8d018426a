"""ROI alignment of the two views, the two-view transform's crop/flip tracking, and blockwise masks."""

import io
import random

import numpy as np
import pytest
import torch
from PIL import Image

from slotmim.config import MaskConfig, ViewConfig
from slotmim.masking import BlockMasking
from slotmim.methods.alignment import align_to_overlap
from slotmim.views import TwoViewTransform, overlap_fraction, overlapping_crops, random_resized_crop

torch.set_num_threads(1)


def _flags(b, value):
    return torch.full((b,), value, dtype=torch.bool)


def test_identical_crops_give_the_identity_map():
    scores = torch.randn(2, 3, 4, 4)
    crop = torch.tensor([[0.1, 0.2, 0.7, 0.9], [0.0, 0.0, 1.0, 1.0]])
    aligned = align_to_overlap(scores, crop, _flags(2, False), crop, out_size=4)
    assert torch.allclose(aligned, scores, atol=1e-6)


def test_known_crop_pair_maps_known_cells():
    # view 1 is the whole image, view 2 its top-left quadrant; both on a 4x4 grid
    full = torch.tensor([[0.0, 0.0, 1.0, 1.0]])
    quad = torch.tensor([[0.0, 0.0, 0.5, 0.5]])
    map1 = torch.arange(16.0).view(1, 1, 4, 4)
    map2 = torch.arange(16.0).view(1, 1, 4, 4) * 10
    a1 = align_to_overlap(map1, full, _flags(1, False), quad, out_size=2)
    a2 = align_to_overlap(map2, quad, _flags(1, False), full, out_size=2)
    # the overlap is view 1's cells [0:2, 0:2], one cell per output bin
    assert a1[0, 0].tolist() == [[0.0, 1.0], [4.0, 5.0]]
    # in view 2 the overlap is the whole grid: each output bin averages a 2x2 block of cells
    blocks = map2[0, 0].view(2, 2, 2, 2).permute(0, 2, 1, 3).mean(dim=(2, 3))
    assert torch.allclose(a2[0, 0], blocks)


def test_flipped_view_is_mirrored_back():
    scores = torch.randn(1, 2, 4, 4)
    crop = torch.tensor([[0.2, 0.0, 0.8, 1.0]])
    other = torch.tensor([[0.0, 0.0, 0.6, 0.7]])
    plain = align_to_overlap(scores, crop, _flags(1, False), other, out_size=3)
    flipped = align_to_overlap(scores.flip(-1), crop, _flags(1, True), other, out_size=3)
    assert torch.allclose(plain, flipped, atol=1e-6)
    # and a flip without the flag does give a different (mirrored) answer
    assert not torch.allclose(plain, align_to_overlap(scores.flip(-1), crop, _flags(1, False), other, out_size=3))


def _coordinate_jpeg(width=400, height=300) -> bytes:
    """R encodes x, G encodes y, so a view's pixels tell which image region it shows."""
    xs = np.linspace(0, 255, width)[None, :].repeat(height, 0)
    ys = np.linspace(0, 255, height)[:, None].repeat(width, 1)
    img = np.stack([xs, ys, np.full_like(xs, 128)], axis=-1).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=98)
    return buf.getvalue()


@pytest.mark.parametrize("draft", [False, True])
def test_two_views_report_their_crops_and_flips(draft):
    cfg = ViewConfig(jitter_p=0.0, grayscale_p=0.0, blur_p=(0.0, 0.0), solarize_p=(0.0, 0.0))
    transform = TwoViewTransform(cfg, size=32, draft=draft)
    jpeg = _coordinate_jpeg()
    seen_flip = set()
    for seed in range(12):
        out = transform(jpeg, random.Random(seed))
        assert overlap_fraction(*out.crops) >= cfg.min_overlap
        for view, crop, flip in zip(out.views, out.crops, out.flips):
            seen_flip.add(flip)
            red = view[0].float().mean(0)  # left-to-right profile of x
            green = view[1].float().mean(1)
            x_left, x_right = crop[0] * 255, crop[2] * 255
            if flip:
                x_left, x_right = x_right, x_left
            assert red[0].item() == pytest.approx(x_left, abs=14)
            assert red[-1].item() == pytest.approx(x_right, abs=14)
            assert green[0].item() == pytest.approx(crop[1] * 255, abs=14)
            assert green[-1].item() == pytest.approx(crop[3] * 255, abs=14)
    assert seen_flip == {False, True}


def test_views_are_a_function_of_the_seed():
    transform = TwoViewTransform(ViewConfig(), size=32, masking=BlockMasking((4, 4), min_patches=2))
    jpeg = _coordinate_jpeg()
    a, b = transform(jpeg, random.Random(5)), transform(jpeg, random.Random(5))
    assert all(torch.equal(x, y) for x, y in zip(a.views, b.views))
    assert a.crops == b.crops and a.flips == b.flips
    assert all(np.array_equal(x, y) for x, y in zip(a.masks, b.masks))


def test_mask_ratio_statistics():
    cfg = MaskConfig()
    masking = BlockMasking((14, 14), cfg.ratio_min, cfg.ratio_max, cfg.min_patches, cfg.aspect_min)
    rng = random.Random(0)
    ratios = np.array([masking(rng).mean() for _ in range(1000)])
    # r ~ U(0.1, 0.5): blocks are added until r*N patches are masked; the last block may not fit
    assert 0.26 < ratios.mean() < 0.31
    assert ratios.min() >= 0.05 and ratios.max() <= 0.5 + 1e-9
    assert np.quantile(ratios, 0.1) < 0.16 and np.quantile(ratios, 0.9) > 0.42
    assert np.corrcoef(np.sort(ratios), np.linspace(0.1, 0.5, 1000))[0, 1] > 0.97  # close to uniform


def test_masks_are_blocks_of_about_min_patches_or_more():
    masking = BlockMasking((14, 14), min_patches=16, aspect_min=0.3)
    rng = random.Random(1)
    aspects = []
    for _ in range(200):
        mask = np.zeros((14, 14), dtype=bool)
        added = masking._add_block(mask, 40, rng)
        if not added:
            continue
        rows, cols = np.where(mask)
        h, w = rows.max() - rows.min() + 1, cols.max() - cols.min() + 1
        assert added == h * w == mask.sum()  # one filled rectangle
        assert 12 <= added <= 40  # min block 16 patches, up to rounding of its sides
        aspects.append(h / w)
    assert min(aspects) < 0.6 and max(aspects) > 1.6  # log-uniform aspect in (0.3, 1/0.3)


@pytest.mark.parametrize("width, height, scale, ratio, box", [
    (100, 100, (1.0, 1.0), (2.0, 3.0), (0, 25, 100, 75)),  # image narrower than every ratio: full width
    (300, 100, (1.0, 1.0), (0.5, 1.0), (100, 0, 200, 100)),  # wider than every ratio: full height, centred
    (100, 100, (1.2, 1.3), (0.9, 1.1), (0, 0, 100, 100)),  # no crop of that area fits: the whole image
])
def test_random_resized_crop_falls_back_to_the_centre(width, height, scale, ratio, box):
    assert random_resized_crop(width, height, scale, ratio, random.Random(0)) == box


def test_overlapping_crops_give_up_on_one_crop_twice():
    cfg = ViewConfig(crop_scale=(0.0001, 0.0001), crop_ratio=(1.0, 1.0), min_overlap=0.5)
    first, second = overlapping_crops(10_000, 10_000, cfg, random.Random(0), attempts=3)
    assert first == second and first[2] - first[0] == 100
