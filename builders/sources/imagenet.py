"""ILSVRC-2012: `imagenet/train/<wnid>/*.JPEG` (1,281,167 images, 1,000 classes); `val/<wnid>/*.JPEG`
optional (the usual class-folder layout of the 50,000 validation images).

Options: `listing = "FILE"` reads the file names from a listing (paths relative to `imagenet/`, e.g.
`train/n01440764/n01440764_10026.JPEG`) instead of walking the class folders.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from ..listing import class_folders, image_names, listing_path, read_listing
from .base import LayoutError, Record, Source, register


@register
class ImageNet(Source):
    name = "imagenet"
    dirname = "imagenet"
    splits = ("train", "val")
    default_splits = ("train",)
    layout = "imagenet/train/<wnid>/*.JPEG (ILSVRC-2012 class folders), optional imagenet/val/<wnid>/*.JPEG"
    kind = "Object"
    known_options = ("listing",)

    def check(self, root: Path, splits: Iterable[str]) -> None:
        super().check(root, splits)
        if listing_path(root, self.options, self.name):
            return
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
        return class_folders(base, warn=False)  # the walk of each split warns

    def _files(self, root: Path, split: str, listed: list[str] | None) -> Iterator[tuple[str, str, str]]:
        """(wnid, file stem, "<wnid>/<file name>") of a split, sorted."""
        if listed is not None:
            wnids: dict[str, str] = {}
            for rel in listed:
                wnid, _, fname = rel.partition("/")
                if fname and "/" not in fname:
                    yield wnids.setdefault(wnid, wnid), fname[:fname.rfind(".")], rel  # one str per class
            return
        split_dir = root / split
        for wnid in class_folders(split_dir):
            stems: set[str] = set()
            for fname in image_names(split_dir / wnid):
                stem = fname.rsplit(".", 1)[0]
                # Same stem, other extension (anim.JPEG + anim.png): the id keeps the extension, so ids stay
                # unique by construction (the first in name order keeps the bare stem, as in every earlier build).
                key = stem if stem not in stems else fname
                stems.add(key)
                yield wnid, key, f"{wnid}/{fname}"

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        splits = list(splits)
        listing = listing_path(root, self.options, self.name)
        listed: dict[str, list[str]] = {}
        if listing:
            for split in {*splits, "train"}:
                listed[split] = read_listing(listing, split)
            base = listed["train"] or listed.get("val") or []
            wnids = sorted({rel.partition("/")[0] for rel in base})
        else:
            wnids = self.class_names(root)
        index = {wnid: i for i, wnid in enumerate(wnids)}
        for split in splits:
            prefix = f"{self.dirname}/{split}/"
            id_prefix = f"imagenet/{split}/"
            for wnid, stem, rel in self._files(root, split, listed.pop(split, None) if listing else None):
                yield Record(id_prefix + stem, "imagenet", split, prefix + rel, wnid, index.get(wnid))
