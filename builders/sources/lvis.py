"""LVIS v1: `lvis/lvis_v1_train.json` (100,170 images) and `lvis/lvis_v1_val.json` (19,809 images),
COCO-format annotations over COCO-2017 images (1,203 categories). LVIS ships no pixels: each image's
`coco_url` (`http://images.cocodataset.org/<coco split>/<file>`) is resolved to `coco/<coco split>/<file>`
under the data root, and `num_objects` counts the LVIS annotations of the image.

Record ids are `lvis/<lvis split>/<12-digit COCO image id>`; `meta.coco_image_id` is the COCO image id
(LVIS image ids are COCO image ids), so a merge can count an image once (see `builders/plan.py`, the same-file merge).
LVIS train images all lie in COCO train2017; LVIS val draws from COCO train2017 and val2017, and only
its val2017 images are new to COCO+ (and they are COCO's detection evaluation set: see the leakage
report).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

from slotmim_core.errors import path_kind

from ._cocoformat import read_images_and_counts
from .base import LayoutError, Record, Source, register

ANNOTATION_FILES = {"train": "lvis_v1_train.json", "val": "lvis_v1_val.json"}
COCO_SPLITS = ("train2017", "val2017")
# Which COCO image folders the images of each LVIS split come from.
COCO_FOLDERS = {"train": ("train2017",), "val": ("train2017", "val2017")}


def coco_relpath(image: dict) -> tuple[str, str] | None:
    """(coco split, file name) of an LVIS image entry, from `coco_url` (v1) or `file_name` (v0.5)."""
    url = image.get("coco_url") or ""
    parts = url.rstrip("/").split("/")
    if len(parts) >= 2 and parts[-2] in COCO_SPLITS:
        return parts[-2], parts[-1]
    name = image.get("file_name") or ""
    parts = name.split("/")
    if len(parts) >= 2 and parts[-2] in COCO_SPLITS:
        return parts[-2], parts[-1]
    return None


@register
class Lvis(Source):
    name = "lvis"
    dirname = "lvis"
    splits = ("train", "val")
    default_splits = ("train", "val")
    layout = ("lvis/lvis_v1_{train,val}.json (COCO-format), images read from coco/train2017 and "
              "coco/val2017 (by coco_url)")
    kind = "Scene"
    reads_dirs = ("coco",)  # its records are COCO files: the merge checks them against coco's by path

    def check(self, root: Path, splits: Iterable[str]) -> None:
        super().check(root, splits)
        coco = root.parent / "coco"
        for split in splits:
            ann = root / ANNOTATION_FILES[split]
            kind = path_kind(ann)
            if kind is not None:
                missing = "is missing" if kind == "does not exist" else kind
                raise LayoutError(f"source 'lvis': {ann} {missing}; unzip lvis_v1_{split}.json.zip into {root}")
            for folder in COCO_FOLDERS[split]:
                if not (coco / folder).is_dir():
                    raise LayoutError(
                        f"source 'lvis': LVIS {split} images are COCO {folder} images, but {coco / folder} is "
                        f"missing; unpack COCO {folder}.zip into {coco}")

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        for split in splits:
            path = root / ANNOTATION_FILES[split]
            images, counts = read_images_and_counts(path, ("id", "coco_url", "file_name"), required=("id", "coco_url"))
            rows = []
            for img in images:
                where = coco_relpath(img)
                if where is None:
                    raise LayoutError(f"source 'lvis': {path}: image {img.get('id')} has no coco_url into "
                                      f"train2017/val2017 ({img.get('coco_url')!r}); is this an LVIS v1 file?")
                rows.append((int(img["id"]), where))
            rows.sort()
            for image_id, (coco_split, fname) in rows:
                yield Record(
                    id=f"lvis/{split}/{image_id:012d}",
                    source="lvis",
                    source_split=split,
                    source_path=f"coco/{coco_split}/{fname}",
                    num_objects=counts.get(image_id, 0),
                    meta={"coco_image_id": image_id, "coco_split": coco_split},
                )
