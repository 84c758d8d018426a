"""COCO 2017: `coco/train2017/*.jpg` (118,287), `coco/unlabeled2017/*.jpg` (123,403), `coco/val2017/`
(5,000); object counts from `coco/annotations/instances_{train,val}2017.json` (null where an image has
no annotation file, i.e. unlabeled2017). COCO+ of the paper is train2017 + unlabeled2017."""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path

from . import register
from .base import LayoutError, Record, Source

ANNOTATION_FILES = {"train2017": "instances_train2017.json", "val2017": "instances_val2017.json"}


def coco_object_counts(path: Path) -> dict[str, int]:
    """file_name -> number of instance annotations (crowd included: 860,001 / 118,287 = 7.3 per image,
    the paper's Table 1 figure for COCO)."""
    with open(path, "rb") as f:
        data = json.load(f)
    per_image = Counter(a["image_id"] for a in data.get("annotations", []))
    return {img["file_name"]: per_image.get(img["id"], 0) for img in data["images"]}


@register
class Coco(Source):
    name = "coco"
    dirname = "coco"
    splits = ("train2017", "unlabeled2017", "val2017")
    default_splits = ("train2017", "unlabeled2017")
    layout = "coco/{train2017,unlabeled2017,val2017}/*.jpg and coco/annotations/instances_train2017.json"
    kind = "Scene"

    def check(self, root: Path, splits: Iterable[str]) -> None:
        super().check(root, splits)
        for split in splits:
            if not (root / split).is_dir():
                raise LayoutError(f"source 'coco': {root / split} is missing; expected {self.layout}")
            ann = ANNOTATION_FILES.get(split)
            if ann and not (root / "annotations" / ann).is_file():
                raise LayoutError(
                    f"source 'coco': {root / 'annotations' / ann} is missing (object counts for {split}); "
                    "unpack annotations_trainval2017.zip into coco/"
                )

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        for split in splits:
            ann = ANNOTATION_FILES.get(split)
            counts = coco_object_counts(root / "annotations" / ann) if ann else {}
            names = sorted(
                e.name for e in os.scandir(root / split) if e.name.lower().endswith((".jpg", ".jpeg", ".png"))
            )
            for fname in names:
                stem = fname.rsplit(".", 1)[0]
                yield Record(
                    id=f"coco/{split}/{stem}",
                    source="coco",
                    source_split=split,
                    source_path=f"{self.dirname}/{split}/{fname}",
                    num_objects=counts.get(fname) if ann else None,
                    meta={"coco_image_id": int(stem)} if stem.isdigit() else None,
                )
