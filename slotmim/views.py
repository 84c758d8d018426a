"""Two overlapping augmented views per image, with their crop boxes and flips tracked.

iBOT's global-crop pipeline without multi-crop (appendix A.1): RandomResizedCrop(scale 0.08-1,
ratio 3/4-4/3, bicubic), horizontal flip, colour jitter (0.4, 0.4, 0.2, 0.1) with p=0.8, grayscale
p=0.2, Gaussian blur p=1.0 / 0.1, solarisation p=0 / 0.2. The second crop is resampled until it
overlaps the first (the cross-view loss needs a common region). Every random choice comes from the
`random.Random` passed in, so a sample's views are a function of its seed.

The JPEG is decoded at the smallest DCT scale that still gives both crops at least the output
resolution (PIL `draft`), which is most of the loader's speed on large images.
"""

from __future__ import annotations

import io
import math
import random
from dataclasses import dataclass

import numpy as np
import torch
import torchvision.transforms.functional as TF
from PIL import Image, ImageFilter, ImageOps

from slotmim.config import ViewConfig
from slotmim.masking import BlockMasking

Box = tuple[float, float, float, float]  # x0, y0, x1, y1 in pixels


def random_resized_crop(width: int, height: int, scale: tuple[float, float], ratio: tuple[float, float],
                        rng: random.Random) -> Box:
    """torchvision RandomResizedCrop.get_params, drawing from `rng`."""
    area = width * height
    log_ratio = (math.log(ratio[0]), math.log(ratio[1]))
    for _ in range(10):
        target_area = area * rng.uniform(*scale)
        aspect = math.exp(rng.uniform(*log_ratio))
        w = int(round(math.sqrt(target_area * aspect)))
        h = int(round(math.sqrt(target_area / aspect)))
        if 0 < w <= width and 0 < h <= height:
            top = rng.randint(0, height - h)
            left = rng.randint(0, width - w)
            return (left, top, left + w, top + h)
    in_ratio = width / height
    if in_ratio < min(ratio):
        w, h = width, int(round(width / min(ratio)))
    elif in_ratio > max(ratio):
        w, h = int(round(height * max(ratio))), height
    else:
        w, h = width, height
    top, left = (height - h) // 2, (width - w) // 2
    return (left, top, left + w, top + h)


def overlap_fraction(a: Box, b: Box) -> float:
    """Intersection area over the smaller box's area."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    smaller = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return iw * ih / max(smaller, 1e-12)


def overlapping_crops(width: int, height: int, cfg: ViewConfig, rng: random.Random, attempts: int = 100) -> tuple[Box, Box]:
    first = random_resized_crop(width, height, cfg.crop_scale, cfg.crop_ratio, rng)
    for _ in range(attempts):
        second = random_resized_crop(width, height, cfg.crop_scale, cfg.crop_ratio, rng)
        if overlap_fraction(first, second) >= cfg.min_overlap:
            return first, second
    return first, first


def color_jitter(img: Image.Image, strength: tuple[float, float, float, float], rng: random.Random) -> Image.Image:
    """torchvision ColorJitter: brightness/contrast/saturation/hue in a random order."""
    brightness, contrast, saturation, hue = strength
    ops = [
        lambda im: TF.adjust_brightness(im, rng.uniform(1 - brightness, 1 + brightness)),
        lambda im: TF.adjust_contrast(im, rng.uniform(1 - contrast, 1 + contrast)),
        lambda im: TF.adjust_saturation(im, rng.uniform(1 - saturation, 1 + saturation)),
        lambda im: TF.adjust_hue(im, rng.uniform(-hue, hue)),
    ]
    order = list(range(4))
    rng.shuffle(order)
    for i in order:
        img = ops[i](img)
    return img


def photometric(img: Image.Image, cfg: ViewConfig, view: int, rng: random.Random) -> Image.Image:
    if rng.random() < cfg.jitter_p:
        img = color_jitter(img, cfg.jitter, rng)
    if rng.random() < cfg.grayscale_p:
        img = img.convert("L").convert("RGB")
    if rng.random() < cfg.blur_p[view]:
        img = img.filter(ImageFilter.GaussianBlur(radius=rng.uniform(0.1, 2.0)))
    if rng.random() < cfg.solarize_p[view]:
        img = ImageOps.solarize(img, threshold=128)
    return img


def to_uint8_tensor(img: Image.Image) -> torch.Tensor:
    return torch.from_numpy(np.asarray(img, dtype=np.uint8).copy()).permute(2, 0, 1)


@dataclass
class TwoViews:
    views: tuple[torch.Tensor, torch.Tensor]  # 3 x S x S uint8 each
    crops: tuple[Box, Box]  # normalised to [0, 1] by the image size
    flips: tuple[bool, bool]
    masks: tuple[np.ndarray, np.ndarray] | None  # grid bool masks


class TwoViewTransform:
    def __init__(self, cfg: ViewConfig, size: int, masking: BlockMasking | None = None, draft: bool = True):
        self.cfg = cfg
        self.size = size
        self.masking = masking
        self.draft = draft

    def __call__(self, jpeg: bytes, rng: random.Random) -> TwoViews:
        img = Image.open(io.BytesIO(jpeg))
        width, height = img.size
        crops = overlapping_crops(width, height, self.cfg, rng)
        if self.draft and img.format == "JPEG":
            # largest reduction that keeps every crop side >= the output size
            reduce = min(min(c[2] - c[0], c[3] - c[1]) for c in crops) / self.size
            if reduce >= 2:
                img.draft("RGB", (math.ceil(width / reduce), math.ceil(height / reduce)))
        img = img.convert("RGB")
        sx, sy = img.size[0] / width, img.size[1] / height
        views, flips = [], []
        for v, (x0, y0, x1, y1) in enumerate(crops):
            view = img.resize((self.size, self.size), Image.BICUBIC, box=(x0 * sx, y0 * sy, x1 * sx, y1 * sy))
            flip = rng.random() < self.cfg.flip_p
            if flip:
                view = view.transpose(Image.FLIP_LEFT_RIGHT)
            views.append(to_uint8_tensor(photometric(view, self.cfg, v, rng)))
            flips.append(flip)
        masks = (self.masking(rng), self.masking(rng)) if self.masking is not None else None
        norm = tuple((c[0] / width, c[1] / height, c[2] / width, c[3] / height) for c in crops)
        return TwoViews(views=(views[0], views[1]), crops=norm, flips=(flips[0], flips[1]), masks=masks)
