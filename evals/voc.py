"""Pascal VOC 2012 segmentation reader (the objectness benchmark's data).

Layout read (under the raw-data root, see DESIGN.md)::

    voc/VOCdevkit/VOC2012/JPEGImages/<id>.jpg
    voc/VOCdevkit/VOC2012/SegmentationClass/<id>.png     palette PNG: 0 background, 1..20 classes, 255 void
    voc/VOCdevkit/VOC2012/SegmentationObject/<id>.png    palette PNG: 0 background, 1..N instances, 255 void
    voc/VOCdevkit/VOC2012/ImageSets/Segmentation/val.txt one id per line (1,449 ids in the real set)

Preprocessing is the protocol of Burns et al. 2024 and the SlotMIM reference ``eval_voc.py``: the image and the
masks are resized to ``size × size`` without keeping the aspect ratio; the image bilinearly, the masks by
nearest neighbour (PIL resizes palette images by nearest neighbour), so every label stays a label.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from PIL import Image

from evals.errors import EvalInputError
from slotmim_core.voc import voc_palette

VOC_CLASSES = (
    "background", "aeroplane", "bicycle", "bird", "boat", "bottle", "bus", "car", "cat", "chair", "cow",
    "diningtable", "dog", "horse", "motorbike", "person", "pottedplant", "sheep", "sofa", "train", "tvmonitor",
)  # fmt: skip
VOID_LABEL = 255
BACKGROUND_LABEL = 0


def voc_colormap(n: int = 256) -> np.ndarray:
    """The VOC palette as an (n, 3) array: class index -> RGB; 255 is void (one definition, in
    slotmim_core.voc, shared with builders.sample_data, which writes the sample's palette PNGs)."""
    return np.asarray(voc_palette(), dtype=np.uint8).reshape(256, 3)[:n]


def find_voc_root(path: Path | str) -> Path:
    """Resolve the VOC2012 folder from the data root, ``voc/``, ``VOCdevkit/`` or ``VOC2012/`` itself."""
    path = Path(path)
    for candidate in (path, path / "VOC2012", path / "VOCdevkit" / "VOC2012", path / "voc" / "VOCdevkit" / "VOC2012"):
        if (candidate / "ImageSets" / "Segmentation").is_dir() or (candidate / "SegmentationClass").is_dir():
            return candidate
    raise EvalInputError(
        f"no Pascal VOC 2012 tree under {path}: expected {path}/voc/VOCdevkit/VOC2012/{{JPEGImages,"
        "SegmentationClass,SegmentationObject,ImageSets/Segmentation/val.txt}; pass --voc-root pointing at it"
    )


def read_split_ids(voc_root: Path, split: str = "val") -> list[str]:
    split_file = voc_root / "ImageSets" / "Segmentation" / f"{split}.txt"
    if not split_file.is_file():
        raise EvalInputError(f"VOC split file {split_file} is missing; "
                             f"the VOC2012 tree needs ImageSets/Segmentation/{split}.txt")
    ids = [line.split()[0] for line in split_file.read_text().splitlines() if line.strip()]
    if not ids:
        raise EvalInputError(f"VOC split file {split_file} lists no image ids")
    for sub in ("JPEGImages", "SegmentationClass", "SegmentationObject"):
        if not (voc_root / sub).is_dir():
            raise EvalInputError(f"VOC tree {voc_root} lacks {sub}/; expected the VOCdevkit/VOC2012 layout")
    missing = [
        f"{sub}/{i}{ext}"
        for i in ids
        for sub, ext in (("JPEGImages", ".jpg"), ("SegmentationClass", ".png"), ("SegmentationObject", ".png"))
        if not (voc_root / sub / f"{i}{ext}").is_file()
    ]
    if missing:
        raise EvalInputError(
            f"VOC tree {voc_root}: {len(missing)} files listed by {split_file.name} are missing (first: {missing[0]})"
        )
    return ids


def load_label_png(path: Path, size: Optional[int]) -> np.ndarray:
    """A palette/greyscale label PNG as uint8 indices, optionally nearest-resized to size×size."""
    try:
        with Image.open(path) as img:
            if img.mode not in ("P", "L"):
                raise EvalInputError(
                    f"label image {path} has mode {img.mode}; VOC masks are palette PNGs holding class/instance indices"
                )
            if size is not None and img.size != (size, size):
                img = img.resize((size, size), Image.NEAREST)
            return np.array(img, dtype=np.uint8)
    except EvalInputError:
        raise
    except Exception as exc:  # PIL raises OSError, SyntaxError, ValueError, ... for damaged files
        raise EvalInputError(f"label image {path} does not decode ({type(exc).__name__}: {exc}); "
                             "replace it with the VOC2012 original") from None


def load_rgb(path: Path, size: Optional[int]) -> np.ndarray:
    try:
        with Image.open(path) as img:
            img = img.convert("RGB")
            if size is not None and img.size != (size, size):
                img = img.resize((size, size), Image.BILINEAR)
            return np.array(img, dtype=np.uint8)
    except Exception as exc:  # PIL raises OSError, SyntaxError, ValueError, ... for damaged files
        raise EvalInputError(f"image {path} does not decode ({type(exc).__name__}: {exc}); "
                             "replace it with the VOC2012 original") from None


@dataclass
class VOCSample:
    image_id: str
    image: torch.Tensor  # uint8 3×S×S
    classes: torch.Tensor  # uint8 S×S, SegmentationClass indices
    instances: torch.Tensor  # uint8 S×S, SegmentationObject indices


class VOCSegmentation(torch.utils.data.Dataset):
    """VOC2012 segmentation split at a fixed square size; items are (index, image u8, classes u8, instances u8)."""

    def __init__(self, root: Path | str, split: str = "val", size: int = 224, limit: Optional[int] = None) -> None:
        if int(size) < 1:
            raise EvalInputError(f"image size must be a positive number of pixels, got {size}")
        if limit is not None and int(limit) < 1:
            raise EvalInputError(f"limit must be a positive number of images, got {limit}; "
                                 "leave it out to use every image")
        self.root = find_voc_root(root)
        self.split = split
        self.size = int(size)
        self.ids = read_split_ids(self.root, split)
        if limit is not None:
            self.ids = self.ids[: int(limit)]

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, index: int):
        image_id = self.ids[index]
        image = load_rgb(self.root / "JPEGImages" / f"{image_id}.jpg", self.size)
        classes = load_label_png(self.root / "SegmentationClass" / f"{image_id}.png", self.size)
        instances = load_label_png(self.root / "SegmentationObject" / f"{image_id}.png", self.size)
        return (
            index,
            torch.from_numpy(image).permute(2, 0, 1).contiguous(),
            torch.from_numpy(classes),
            torch.from_numpy(instances),
        )

    def sample(self, index: int) -> VOCSample:
        _, image, classes, instances = self[index]
        return VOCSample(self.ids[index], image, classes, instances)
