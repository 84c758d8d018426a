"""Open Images (v4-v7 share the image ids): `openimages/train/<image_id>.jpg` (also `validation/`, `test/`),
with object counts from the optional box annotations `openimages/*<split>-annotations-bbox.csv`
(`oidv6-train-annotations-bbox.csv`: 14.6M boxes over the 1,743,042 "boxable" train images; columns
ImageID, Source, LabelName, Confidence, XMin, ...). Images not in the box file get `num_objects` null.

Options:
* `require_boxes = true`: only images that have boxes (the 1,743,042-image detection subset, which is
  what DetSoup counts), even when the full 9M train set is on disk; needs the box CSV.
* `listing = "FILE"`: file names from a listing (paths relative to `openimages/`, e.g.
  `train/000002b66c9c498e.jpg`) instead of a directory walk.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path

from ..listing import image_names, listing_path, read_listing
from .base import LayoutError, Record, Source, register


def box_files(root: Path, split: str) -> list[Path]:
    found = []
    for folder in (root, root / "annotations"):
        if folder.is_dir():
            found += sorted(folder.glob(f"*{split}-annotations-bbox.csv"))
    return found[:1]  # oidv6-train-... and train-... hold the same boxes; read one


def count_boxes(path: Path) -> Counter:
    """ImageID -> number of box rows, read as a stream of the ImageID column only."""
    import pyarrow.csv as pacsv

    counts: Counter = Counter()
    try:
        reader = pacsv.open_csv(path, convert_options=pacsv.ConvertOptions(include_columns=["ImageID"]),
                                read_options=pacsv.ReadOptions(block_size=64 << 20))
        for batch in reader:
            vc = batch.column(0).value_counts()
            counts.update(dict(zip(vc.field("values").to_pylist(), vc.field("counts").to_pylist())))
    except Exception as exc:  # pyarrow raises ArrowInvalid / KeyError variants for a bad header
        raise LayoutError(f"source 'openimages': {path} is not an Open Images box CSV with an ImageID column "
                          f"({str(exc).splitlines()[0]})") from None
    return counts


@register
class OpenImages(Source):
    name = "openimages"
    dirname = "openimages"
    splits = ("train", "validation", "test")
    default_splits = ("train",)
    layout = "openimages/train/<image_id>.jpg, optional openimages/*train-annotations-bbox.csv (object counts)"
    kind = "Scene"
    known_options = ("listing", "require_boxes")

    def check(self, root: Path, splits: Iterable[str]) -> None:
        super().check(root, splits)
        listing = listing_path(root, self.options, self.name)
        for split in splits:
            if not listing and not (root / split).is_dir():
                raise LayoutError(f"source 'openimages': image folder {root / split} is missing; "
                                  f"expected {self.layout}")
            if self.options.get("require_boxes") and not box_files(root, split):
                raise LayoutError(
                    f"source 'openimages': option require_boxes needs the box annotations "
                    f"{root}/oidv6-{split}-annotations-bbox.csv (or {split}-annotations-bbox.csv), which is missing; "
                    "download it or set require_boxes = false")

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        listing = listing_path(root, self.options, self.name)
        require = bool(self.options.get("require_boxes"))
        for split in splits:
            files = box_files(root, split)
            counts = count_boxes(files[0]) if files else None
            names = read_listing(listing, split) if listing else image_names(root / split)
            prefix = f"{self.dirname}/{split}/"
            id_prefix = f"openimages/{split}/"
            for fname in names:
                if "/" in fname:
                    continue
                image_id = fname.rsplit(".", 1)[0]
                n = counts.get(image_id) if counts is not None else None
                if require and not n:
                    continue
                yield Record(id_prefix + image_id, "openimages", split, prefix + fname, num_objects=n)
