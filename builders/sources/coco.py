"""COCO 2017: `coco/train2017/*.jpg` (118,287), `coco/unlabeled2017/*.jpg` (123,403), `coco/val2017/`
(5,000); object counts from `coco/annotations/instances_{train,val}2017.json` (null where a split has
no instance annotations, i.e. unlabeled2017). COCO+ of the paper is train2017 + unlabeled2017.

The annotation files are read as a stream (see `_cocoformat`): `instances_train2017.json` is 448 MB
and `json.load` of it peaks near 4 GB.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

from slotmim_core.errors import path_kind

from ..listing import image_names
from ._cocoformat import read_images_and_counts
from .base import LayoutError, Record, Source, register

ANNOTATION_FILES = {"train2017": "instances_train2017.json", "val2017": "instances_val2017.json"}


def coco_object_counts(path: Path) -> dict[str, int]:
    """file_name -> number of instance annotations (crowd included: 860,001 / 118,287 = 7.3 per image,
    the paper's Table 1 figure for COCO). Images listed without annotations count 0."""
    images, per_image = read_images_and_counts(path, ("id", "file_name"))
    return {img["file_name"]: per_image.get(img["id"], 0) for img in images}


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
                raise LayoutError(f"source 'coco': image folder {root / split} is missing; unpack {split}.zip "
                                  f"into {root} (expected {self.layout})")
            ann = ANNOTATION_FILES.get(split)
            kind = path_kind(root / "annotations" / ann) if ann else None
            if kind == "does not exist":
                raise LayoutError(
                    f"source 'coco': {root / 'annotations' / ann} is missing (object counts for {split}); "
                    f"unpack annotations_trainval2017.zip into {root}"
                )
            if kind is not None:
                raise LayoutError(f"source 'coco': annotation file {root / 'annotations' / ann} {kind}; put the "
                                  f"JSON file of annotations_trainval2017.zip there")

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        for split in splits:
            ann = ANNOTATION_FILES.get(split)
            counts = coco_object_counts(root / "annotations" / ann) if ann else {}
            for fname in image_names(root / split):
                stem = fname.rsplit(".", 1)[0]
                yield Record(
                    id=f"coco/{split}/{stem}",
                    source="coco",
                    source_split=split,
                    source_path=f"{self.dirname}/{split}/{fname}",
                    num_objects=counts.get(fname) if ann else None,
                    meta={"coco_image_id": int(stem)} if stem.isdigit() else None,
                )
