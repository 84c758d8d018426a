"""Class names and boxes for the pages, read at serve time from the raw tree the build recorded
(`build.json` params.data_root); nothing is downloaded and the catalog schema is unchanged.

- ImageNet: the WordNet id -> name mapping file where the raw tree carries one (`LOC_synset_mapping.txt`
  of the ILSVRC Kaggle release, `synset_words.txt`, or the devkit's `words.txt`, lines `n01440764 tench,
  Tinca tinca`) in `<data_root>/imagenet/`.
- COCO-format sources (COCO, LVIS, Objects365): category names and the boxes of each image from the
  annotation file of the row's split, read once as a stream (`_cocoformat.iter_top_level`) and kept as
  arrays sorted by image id (about 20 bytes a box: COCO train2017's 860k boxes in ~17 MB).
- Open Images: the boxes of the split's `*<split>-annotations-bbox.csv` (the file the builder counts objects
  from; coordinates are fractions of the image size, turned into original-image pixels with the row's
  `orig_width`/`orig_height`), named by the class-descriptions file beside it (`LabelName,DisplayName`,
  e.g. `/m/01g317,Person`). Kept as sorted arrays, about 36 bytes a box (the 14.6M train boxes in ~0.5 GB,
  read on the first image page that needs them).

A raw tree that is gone, moved or unreadable gives no names (the pages show the bare labels); a file that
does not parse is one warning in the log.
"""

from __future__ import annotations

import csv
import logging
import threading
from pathlib import Path

import numpy as np
import pyarrow.csv as pacsv

from builders.records import LayoutError
from builders.sources._cocoformat import iter_top_level
from builders.sources.coco import ANNOTATION_FILES as COCO_FILES
from builders.sources.lvis import ANNOTATION_FILES as LVIS_FILES
from builders.sources.objects365 import ANNOTATIONS as O365_FILES
from builders.sources.objects365 import find_annotation
from builders.sources.openimages import box_files

log = logging.getLogger(__name__)

SYNSET_FILES = ("LOC_synset_mapping.txt", "synset_words.txt", "words.txt")
OI_CLASS_FILES = ("oidv7-class-descriptions-boxable.csv", "class-descriptions-boxable.csv",
                  "oidv7-class-descriptions.csv", "oidv6-class-descriptions.csv")
OI_COLUMNS = ["ImageID", "LabelName", "XMin", "XMax", "YMin", "YMax"]
MAX_SYNSET_FILE = 64 << 20


def read_synsets(path: Path) -> dict[str, str]:
    names = {}
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            wnid, _, name = line.strip().partition(" ") if "\t" not in line else line.strip().partition("\t")
            if len(wnid) == 9 and wnid[0] == "n" and wnid[1:].isdigit() and name.strip():
                names[wnid] = name.strip()
    return names


def annotation_file(data_root: Path, source: str, split: str | None, meta: dict | None) -> Path | None:
    """The COCO-format annotation file a row of `source`/`split` was counted from, if the tree has it."""
    if source == "coco" and split in COCO_FILES:
        return data_root / "coco" / "annotations" / COCO_FILES[split]
    if source == "lvis" and split in LVIS_FILES:
        return data_root / "lvis" / LVIS_FILES[split]
    if source == "objects365" and split in ("train", "val"):
        version = (meta or {}).get("objects365_version", "v2")
        if version in O365_FILES:
            return find_annotation(data_root / "objects365", O365_FILES[version][split])
    return None


IMAGE_ID_KEYS = {"coco": "coco_image_id", "lvis": "coco_image_id", "objects365": "objects365_image_id"}


class Boxes:
    """The boxes of one annotation file: image id -> [(category name, x, y, w, h)]."""

    def __init__(self, path: Path):
        cats: dict[int, str] = {}
        image_ids, cat_ids, xywh = [], [], []
        for key, value in iter_top_level(path, {"annotations", "categories"}):
            if key == "categories" and isinstance(value, dict) and "id" in value:
                cats[int(value["id"])] = str(value.get("name", value["id"]))
            elif key == "annotations" and isinstance(value, dict):
                box = value.get("bbox")
                if isinstance(box, list) and len(box) == 4 and "image_id" in value:
                    image_ids.append(int(value["image_id"]))
                    cat_ids.append(int(value.get("category_id", -1)))
                    xywh.append([float(v) for v in box])
        order = np.argsort(np.asarray(image_ids, np.int64), kind="stable")
        self.image_ids = np.asarray(image_ids, np.int64)[order]
        self.cat_ids = np.asarray(cat_ids, np.int32)[order]
        self.xywh = np.asarray(xywh, np.float32).reshape(-1, 4)[order]
        self.categories = cats

    def of(self, image_id: int) -> list[tuple[str, float, float, float, float]]:
        lo, hi = np.searchsorted(self.image_ids, [image_id, image_id + 1])
        return [(self.categories.get(int(c), str(int(c))), *map(float, b))
                for c, b in zip(self.cat_ids[lo:hi], self.xywh[lo:hi])]


def read_oi_classes(path: Path) -> dict[str, str]:
    """Open Images LabelName -> DisplayName (with or without the v6/v7 header line)."""
    names = {}
    with open(path, encoding="utf-8", errors="replace", newline="") as f:
        for line in csv.reader(f):
            if len(line) >= 2 and line[0].startswith(("/m/", "/g/")):  # the v6/v7 header line is skipped
                names[line[0]] = line[1]
    return names


class OpenImagesBoxes:
    """The boxes of one Open Images box CSV: ImageID -> [(class name, x, y, w, h)] in original pixels."""

    def __init__(self, path: Path, names: dict[str, str]):
        try:
            tbl = pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(include_columns=OI_COLUMNS))
        except Exception as exc:  # pyarrow's ArrowInvalid / KeyError variants for a bad header
            raise LayoutError(f"{path} is not an Open Images box CSV with columns {', '.join(OI_COLUMNS)} "
                              f"({str(exc).splitlines()[0]})") from None
        tbl = tbl.sort_by("ImageID")
        self.image_ids = tbl.column("ImageID").to_numpy(zero_copy_only=False).astype("S")
        labels = tbl.column("LabelName").dictionary_encode().combine_chunks()
        self.label_index = labels.indices.to_numpy(zero_copy_only=False)
        self.label_names = [names.get(v, v) for v in labels.dictionary.to_pylist()]
        self.frac = np.stack([tbl.column(c).to_numpy().astype(np.float32) for c in OI_COLUMNS[2:]], axis=1)

    def of(self, image_id: str, width: int, height: int) -> list[tuple[str, float, float, float, float]]:
        key = image_id.encode()
        lo = int(np.searchsorted(self.image_ids, key, side="left"))
        hi = int(np.searchsorted(self.image_ids, key, side="right"))
        out = []
        for i in range(lo, hi):
            x0, x1, y0, y1 = (float(v) for v in self.frac[i])
            out.append((self.label_names[self.label_index[i]], x0 * width, y0 * height,
                        (x1 - x0) * width, (y1 - y0) * height))
        return out


class Labels:
    """Names and boxes per raw tree, loaded on first use and kept (keyed on the file's identity)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._synsets: dict[tuple, dict[str, str]] = {}
        self._boxes: dict[tuple, Boxes | OpenImagesBoxes | None] = {}

    @staticmethod
    def _key(path: Path) -> tuple | None:
        try:
            st = path.stat()
        except OSError:
            return None
        return (str(path), st.st_ino, st.st_size, st.st_mtime_ns)

    def names(self, data_root: Path | None) -> dict[str, str]:
        """WordNet id -> class name from the first mapping file found in `<data_root>/imagenet/`."""
        if data_root is None:
            return {}
        for name in SYNSET_FILES:
            path = data_root / "imagenet" / name
            key = self._key(path)
            if key is None:
                continue
            with self._lock:
                if key not in self._synsets:
                    try:
                        if key[2] > MAX_SYNSET_FILE:
                            raise OSError(f"larger than {MAX_SYNSET_FILE >> 20} MiB")
                        self._synsets[key] = read_synsets(path)
                    except OSError as exc:
                        log.warning("%s: does not read (%s)", path, exc)
                        self._synsets[key] = {}
                return self._synsets[key]
        return {}

    def boxes(self, data_root: Path | None, row: dict, meta: dict | None) -> tuple[list, str | None]:
        """(boxes of this row's image in original-image pixels, the annotation file) or ([], None)."""
        if data_root is not None and row.get("source") == "openimages":
            return self._oi_boxes(data_root, row)
        if data_root is None or not isinstance(meta, dict):
            return [], None
        id_key = IMAGE_ID_KEYS.get(row.get("source"))
        image_id = meta.get(id_key) if id_key else None
        if not isinstance(image_id, int) or isinstance(image_id, bool):
            return [], None
        path = annotation_file(data_root, row.get("source"), row.get("source_split"), meta)
        key = self._key(path) if path is not None else None
        if key is None:
            return [], None
        with self._lock:  # one reader per file; other requests wait for it rather than read it again
            if key not in self._boxes:
                try:
                    self._boxes[key] = Boxes(path)
                except (OSError, LayoutError, ValueError, TypeError) as exc:
                    log.warning("%s: does not read (%s)", path, exc)
                    self._boxes[key] = None
            got = self._boxes[key]
        return (got.of(image_id) if got is not None else []), str(path)

    def _oi_boxes(self, data_root: Path, row: dict) -> tuple[list, str | None]:
        width, height = row.get("orig_width"), row.get("orig_height")
        found = box_files(data_root / "openimages", str(row.get("source_split") or ""))
        key = self._key(found[0]) if found and isinstance(width, int) and isinstance(height, int) else None
        if key is None:
            return [], None
        names_file = next((p for p in (data_root / "openimages" / n for n in OI_CLASS_FILES) if p.is_file()), None)
        with self._lock:
            if key not in self._boxes:
                try:
                    names = read_oi_classes(names_file) if names_file is not None else {}
                    self._boxes[key] = OpenImagesBoxes(found[0], names)
                except (OSError, LayoutError, ValueError) as exc:
                    log.warning("%s: does not read (%s)", found[0], exc)
                    self._boxes[key] = None
            got = self._boxes[key]
        if not isinstance(got, OpenImagesBoxes):
            return [], None
        return got.of(str(row["id"]).rsplit("/", 1)[-1], width, height), str(found[0])
