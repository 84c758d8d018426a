"""Batched, per-sample photometric ops against torchvision's functional ops applied one image at a time."""

import random

import pytest
import torch
import torchvision.transforms.v2.functional as TF

from slotmim import photometric as P
from slotmim.config import ViewConfig

torch.set_num_threads(1)


@pytest.fixture
def images():
    g = torch.Generator().manual_seed(0)
    smooth = torch.nn.functional.interpolate(torch.rand(4, 3, 4, 4, generator=g), size=24, mode="bilinear")
    return (0.7 * smooth + 0.3 * torch.rand(4, 3, 24, 24, generator=g)).clamp(0, 1)


@pytest.mark.parametrize("ours, theirs, factors", [
    (P.adjust_brightness, TF.adjust_brightness, [0.6, 1.0, 1.2, 1.4]),
    (P.adjust_contrast, TF.adjust_contrast, [0.6, 1.0, 1.3, 1.4]),
    (P.adjust_saturation, TF.adjust_saturation, [0.8, 0.9, 1.0, 1.2]),
    (P.adjust_hue, TF.adjust_hue, [-0.1, -0.03, 0.0, 0.1]),
])
def test_colour_ops_match_torchvision_per_image(images, ours, theirs, factors):
    got = ours(images, torch.tensor(factors))
    for i, f in enumerate(factors):
        assert torch.allclose(got[i], theirs(images[i], f), atol=1e-5), (ours.__name__, f)


def test_blur_grayscale_and_solarize_match_torchvision(images):
    sigma = torch.tensor([0.0, 0.5, 1.2, 2.0])
    got = P.gaussian_blur(images, sigma)
    assert torch.equal(got[0], images[0])
    for i in range(1, 4):
        ref = TF.gaussian_blur(images[i], kernel_size=[P.KERNEL_SIZE, P.KERNEL_SIZE], sigma=[sigma[i].item()] * 2)
        assert torch.allclose(got[i], ref, atol=1e-5)
    params = torch.zeros(4, P.NUM_PARAMS)
    params[:, P.ORDER] = torch.arange(4.0)
    params[:, P.BRIGHTNESS:P.HUE] = 1.0
    params[1, P.GRAY] = 1
    params[2, P.SOLARIZE] = 1
    out = P.apply(images, params)
    assert torch.allclose(out[0], images[0], atol=1e-6) and torch.allclose(out[3], images[3], atol=1e-6)
    assert torch.allclose(out[1], TF.rgb_to_grayscale(images[1], num_output_channels=3), atol=1e-5)
    assert torch.allclose(out[2], TF.solarize(images[2], threshold=0.5), atol=1e-6)


def test_jitter_order_is_per_image(images):
    params = torch.zeros(2, P.NUM_PARAMS)
    params[0, P.ORDER] = torch.tensor([0.0, 3, 1, 2])  # brightness, hue, contrast, saturation
    params[1, P.ORDER] = torch.tensor([2.0, 1, 3, 0])
    params[:, P.BRIGHTNESS:P.HUE + 1] = torch.tensor([1.3, 0.7, 1.15, 0.08])
    out = P.apply(images[:2], params)
    steps = {0: lambda x: TF.adjust_brightness(x, 1.3), 1: lambda x: TF.adjust_contrast(x, 0.7),
             2: lambda x: TF.adjust_saturation(x, 1.15), 3: lambda x: TF.adjust_hue(x, 0.08)}
    for i in range(2):
        ref = images[i]
        for op in params[i, P.ORDER].long().tolist():
            ref = steps[op](ref)
        assert torch.allclose(out[i], ref, atol=1e-5)


def test_sampled_probabilities_follow_the_config():
    cfg = ViewConfig()
    rng = random.Random(0)
    rows = torch.tensor([P.sample_params(cfg, view, rng) for view in (0, 1) for _ in range(2000)]).view(2, 2000, -1)
    jittered = (rows[..., P.BRIGHTNESS] != 1.0).float().mean(1)
    assert jittered.tolist() == pytest.approx([0.8, 0.8], abs=0.03)
    assert rows[..., P.GRAY].mean(1).tolist() == pytest.approx([0.2, 0.2], abs=0.03)
    assert (rows[..., P.SIGMA] > 0).float().mean(1).tolist() == pytest.approx([1.0, 0.1], abs=0.03)
    assert rows[..., P.SOLARIZE].mean(1).tolist() == pytest.approx([0.0, 0.2], abs=0.03)
    hue = rows[..., P.HUE][rows[..., P.BRIGHTNESS] != 1.0]
    assert hue.abs().max() <= 0.1 and hue.min() < -0.09
