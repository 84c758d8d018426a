"""Objects365, v1 or v2, with object counts from the COCO-format annotations.

* v2 (the release distributed today, about 1.74M train images): `objects365/train/patch<N>/*.jpg` (the
  unpacked `patch<N>.tar.gz` archives) and `objects365/zhiyuan_objv2_train.json`, whose `file_name`s
  look like `images/v2/patch16/objects365_v2_00908726.jpg`.
* v1 (608,606 train images): `objects365/train/*.jpg` and `objects365/objects365_train.json`.

The annotation file may also sit in `objects365/annotations/`. The paper's DetSoup total (~4M) fits v1;
option `version = "auto"` (default) uses v1 when its annotation file is present and v2 otherwise, and
the build reports which one it read (build.json: sources.objects365.version). Images are matched to
annotation entries by file name; an entry whose file is not on disk becomes a "missing file" reject.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from ..listing import IMAGE_EXTS
from ._cocoformat import read_images_and_counts
from .base import LayoutError, Record, Source, register

ANNOTATIONS = {
    "v2": {"train": "zhiyuan_objv2_train.json", "val": "zhiyuan_objv2_val.json"},
    "v1": {"train": "objects365_train.json", "val": "objects365_val.json"},
}
VERSIONS = ("auto", "v1", "v2")


def find_annotation(root: Path, name: str) -> Path | None:
    for folder in (root, root / "annotations", root / "Annotations"):
        if (folder / name).is_file():
            return folder / name
    return None


@register
class Objects365(Source):
    name = "objects365"
    dirname = "objects365"
    splits = ("train", "val")
    default_splits = ("train",)
    layout = ("objects365/train/patch*/*.jpg + zhiyuan_objv2_train.json (v2), or objects365/train/*.jpg + "
              "objects365_train.json (v1)")
    kind = "Scene"
    known_options = ("version",)

    def version(self, root: Path, splits: Iterable[str]) -> str:
        wanted = self.options.get("version", "auto")
        if wanted not in VERSIONS:
            raise LayoutError(f"source 'objects365': option version = {wanted!r}; "
                              f"expected one of {', '.join(VERSIONS)}")
        if wanted != "auto":
            return wanted
        splits = list(splits)
        for version in ("v1", "v2"):  # v1 first: the paper's ~4M DetSoup total fits v1
            if all(find_annotation(root, ANNOTATIONS[version][s]) for s in splits):
                return version
        return "v2"

    def check(self, root: Path, splits: Iterable[str]) -> None:
        super().check(root, splits)
        splits = list(splits)
        version = self.version(root, splits)
        for split in splits:
            ann = ANNOTATIONS[version][split]
            if not find_annotation(root, ann):
                other = ANNOTATIONS["v1" if version == "v2" else "v2"][split]
                hint = (f" (found {other}: set option version = \"{'v1' if version == 'v2' else 'v2'}\")"
                        if find_annotation(root, other) else "")
                raise LayoutError(f"source 'objects365': annotation file {root / ann} is missing for {version} "
                                  f"{split}{hint}; expected {self.layout}")
            folder = root / split
            if not folder.is_dir():
                raise LayoutError(f"source 'objects365': image folder {folder} is missing; unpack the "
                                  f"{split} patch archives into it (expected {self.layout})")
            if version == "v2" and not any(e.is_dir() and e.name.startswith("patch") for e in os.scandir(folder)):
                raise LayoutError(f"source 'objects365': {folder} has no patch*/ folders; unpack "
                                  f"{split}/patch*.tar.gz there (v2 layout {split}/patch<N>/*.jpg)")

    @staticmethod
    def _files_on_disk(folder: Path) -> dict[str, str]:
        """basename -> path relative to the split folder, for files in it and in its patch*/ folders."""
        found: dict[str, str] = {}
        for e in os.scandir(folder):
            if e.is_dir():
                for f in os.scandir(e.path):
                    if f.name.lower().endswith(IMAGE_EXTS):
                        found.setdefault(f.name, f"{e.name}/{f.name}")
            elif e.name.lower().endswith(IMAGE_EXTS):
                found.setdefault(e.name, e.name)
        return found

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        splits = list(splits)
        version = self.version(root, splits)
        self.details = {"version": version, "annotations": {}}
        for split in splits:
            path = find_annotation(root, ANNOTATIONS[version][split])
            self.details["annotations"][split] = str(path.relative_to(root.parent))
            images, counts = read_images_and_counts(path, ("id", "file_name"))
            on_disk = self._files_on_disk(root / split)
            rows = []
            for img in images:
                file_name = img["file_name"] or ""
                base = file_name.rsplit("/", 1)[-1]
                rel = on_disk.get(base)
                if rel is None:  # not on disk: keep the path the annotation implies; load rejects it
                    parts = file_name.split("/")
                    rel = "/".join(parts[-2:]) if version == "v2" and len(parts) >= 2 else base
                rows.append((rel, base, int(img["id"])))
            del on_disk
            rows.sort()
            prefix = f"{self.dirname}/{split}/"
            for rel, base, image_id in rows:
                yield Record(
                    id=f"objects365/{split}/{base.rsplit('.', 1)[0]}",
                    source="objects365",
                    source_split=split,
                    source_path=prefix + rel,
                    num_objects=counts.get(image_id, 0),
                    meta={"objects365_image_id": image_id, "objects365_version": version},
                )
