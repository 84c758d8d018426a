"""ILSVRC-2012: `imagenet/train/<wnid>/*.JPEG` (1,281,167 images, 1,000 classes); `val/<wnid>/*.JPEG`
optional (the usual class-folder layout of the 50,000 validation images)."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from . import register
from .base import LayoutError, Record, Source

IMAGE_EXTS = (".jpeg", ".jpg", ".png")


def _is_dir(entry: os.DirEntry) -> bool:
    try:
        return entry.is_dir()
    except OSError:  # a symlink loop: keep it, the build records it as unreadable
        return False


@register
class ImageNet(Source):
    name = "imagenet"
    dirname = "imagenet"
    splits = ("train", "val")
    default_splits = ("train",)
    layout = "imagenet/train/<wnid>/*.JPEG (ILSVRC-2012 class folders), optional imagenet/val/<wnid>/*.JPEG"
    kind = "Object"

    def check(self, root: Path, splits: Iterable[str]) -> None:
        super().check(root, splits)
        for split in splits:
            split_dir = root / split
            if not split_dir.is_dir():
                raise LayoutError(f"source 'imagenet': {split_dir} is missing; expected {self.layout}")
            if not any(e.is_dir() for e in os.scandir(split_dir)):
                raise LayoutError(
                    f"source 'imagenet': {split_dir} has no class folders; expected {split_dir}/<wnid>/*.JPEG"
                )

    @staticmethod
    def class_names(root: Path) -> list[str]:
        # Class index = position in sorted train wnids (the torchvision ImageFolder convention), so
        # train and val agree even if val lacks a class.
        base = root / "train" if (root / "train").is_dir() else root / "val"
        return sorted(e.name for e in os.scandir(base) if e.is_dir())

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        index = {wnid: i for i, wnid in enumerate(self.class_names(root))}
        for split in splits:
            split_dir = root / split
            for wnid in sorted(e.name for e in os.scandir(split_dir) if e.is_dir()):
                names = sorted(
                    e.name for e in os.scandir(split_dir / wnid)
                    if e.name.lower().endswith(IMAGE_EXTS) and not _is_dir(e)
                )
                for fname in names:
                    stem = fname.rsplit(".", 1)[0]
                    yield Record(
                        id=f"imagenet/{split}/{stem}",
                        source="imagenet",
                        source_split=split,
                        source_path=f"{self.dirname}/{split}/{wnid}/{fname}",
                        label=wnid,
                        label_index=index.get(wnid),
                    )
