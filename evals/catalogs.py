"""Images from a built catalog (``catalogs/<recipe>/catalog.parquet`` + ``shards/*.tar``).

Rows point at the JPEG bytes inside their webdataset tar (``shard``, ``offset``, ``size``), so an image is
one ``pread``; tars are opened lazily, once per worker process. An optional SQL ``where`` clause (DuckDB over
the Parquet file) selects rows, e.g. ``source = 'imagenet' AND source_split = 'val'``.

The evaluation transform is DINO's k-NN one: resize the shorter side to ``img_size · 256/224`` (bicubic),
centre-crop ``img_size``.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import pyarrow.parquet as pq
import torch
from PIL import Image

from evals.errors import EvalInputError
from slotmim_core.catalogs import LOCATION_COLUMNS, Catalog
from slotmim_core.errors import UserError

REQUIRED_COLUMNS = LOCATION_COLUMNS


@dataclass
class CatalogRows:
    path: Path
    ids: list[str]
    shards: list[str]
    offsets: np.ndarray
    sizes: np.ndarray
    labels: Optional[list[Optional[str]]]
    skipped_unlabelled: int = 0


def read_catalog(
    path: Path | str, *, require_labels: bool = False, where: Optional[str] = None, limit: Optional[int] = None
) -> CatalogRows:
    if limit is not None and int(limit) < 1:
        raise EvalInputError(f"limit must be a positive number of images, got {limit}; leave it out to use every image")
    catalog = Catalog.open(path)  # the one finished-build rule; its one-line errors pass through
    parquet = catalog.path
    try:
        schema = pq.read_schema(parquet)
    except Exception as exc:
        raise EvalInputError(f"catalog {parquet} is not a readable Parquet file ({exc})") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in schema.names]
    if missing:
        raise EvalInputError(f"catalog {parquet} lacks columns {', '.join(missing)}; rebuild it with `builders build`")
    has_label = "label" in schema.names
    columns = list(REQUIRED_COLUMNS) + (["label"] if has_label else [])
    if where:
        import duckdb

        quoted = ", ".join(f'"{c}"' for c in columns)
        query = f"SELECT {quoted} FROM read_parquet(?) WHERE {where}"
        try:
            relation = duckdb.connect().sql(query, params=[str(parquet)])
            table = relation.to_arrow_table() if hasattr(relation, "to_arrow_table") else relation.arrow()
        except duckdb.Error as exc:
            raise EvalInputError(f"bad --where clause {where!r} for {parquet}: {str(exc).splitlines()[0]}") from None
    else:
        table = pq.read_table(parquet, columns=columns)
    if limit is not None:
        table = table.slice(0, int(limit))
    data = table.to_pydict()
    labels = data.get("label")
    skipped = 0
    if require_labels:
        if labels is None or all(v is None for v in labels):
            raise EvalInputError(
                f"catalog {parquet} has no labels (column 'label' {'missing' if labels is None else 'empty'}); "
                "k-NN needs labelled train and test catalogs, e.g. an ImageNet-style recipe"
            )
        keep = [i for i, v in enumerate(labels) if v is not None]
        skipped = len(labels) - len(keep)
        data = {k: [v[i] for i in keep] for k, v in data.items()}
        labels = data["label"]
    if not data["id"]:
        raise EvalInputError(f"catalog {parquet} selects no images{' with --where ' + repr(where) if where else ''}")
    return CatalogRows(
        path=parquet,
        ids=data["id"],
        shards=data["shard"],
        offsets=np.asarray(data["offset"], dtype=np.int64),
        sizes=np.asarray(data["size"], dtype=np.int64),
        labels=labels,
        skipped_unlabelled=skipped,
    )


def resize_center_crop(img: Image.Image, img_size: int, resize_ratio: float = 256 / 224) -> Image.Image:
    """torchvision's ``Resize(S) + CenterCrop(img_size)`` (bicubic) on a PIL image, with its rounding:
    S = round(img_size · resize_ratio) (256 for 224); the shorter side becomes S and the longer
    ``int(S · long / short)`` (truncated); the crop starts at ``int(round((side - img_size) / 2))`` (Python's
    round, half to even). The reference evaluations (DINO/iBOT/SlotMIM k-NN) preprocess exactly so; the
    tests compare against torchvision itself. No JPEG draft mode: it would change the pixels."""
    short = int(round(img_size * resize_ratio))
    img = img.convert("RGB")
    w, h = img.size
    if w <= h:
        new_w, new_h = short, int(short * h / w)
    else:
        new_w, new_h = int(short * w / h), short
    if (new_w, new_h) != (w, h):
        img = img.resize((new_w, new_h), Image.BICUBIC)
    if new_w < img_size or new_h < img_size:  # only when resize_ratio < 1: torchvision pads; we resize up
        img = img.resize((max(new_w, img_size), max(new_h, img_size)), Image.BICUBIC)
        new_w, new_h = img.size
    top, left = int(round((new_h - img_size) / 2.0)), int(round((new_w - img_size) / 2.0))
    return img.crop((left, top, left + img_size, top + img_size))


class CatalogImages(torch.utils.data.Dataset):
    """Items: (index, uint8 3×S×S image, label index or -1)."""

    def __init__(self, rows: CatalogRows, img_size: int = 224, class_to_index: Optional[dict[str, int]] = None) -> None:
        self.rows = rows
        self.img_size = int(img_size)
        self.catalog = Catalog.open(rows.path)  # bytes by the core's rules (finished build, shards inside shards/)
        self.shard_dir = self.catalog.shard_dir
        for shard in set(rows.shards):  # the core's containment rule: a one-line BadCatalog passes through
            self.catalog.shard_path(shard)
        self.class_to_index = class_to_index or {}
        missing = sorted({s for s in rows.shards if not (self.shard_dir / s).is_file()})
        if missing:
            raise EvalInputError(
                f"catalog {rows.path}: {len(missing)} shard(s) missing under {self.shard_dir} (first: {missing[0]})"
            )

    def __len__(self) -> int:
        return len(self.rows.ids)

    def read_bytes(self, index: int) -> bytes:
        return self.catalog.read_image({"id": self.rows.ids[index], "shard": self.rows.shards[index],
                                        "offset": int(self.rows.offsets[index]), "size": int(self.rows.sizes[index])})

    def load(self, index: int) -> Image.Image:
        try:
            return resize_center_crop(Image.open(io.BytesIO(self.read_bytes(index))), self.img_size)
        except UserError:
            raise
        except Exception as exc:  # PIL raises OSError, SyntaxError, ValueError, NotImplementedError, ...
            raise EvalInputError(
                f"image {self.rows.ids[index]} in {self.rows.shards[index]} does not decode ({exc}); "
                "check offsets with `builders verify`"
            ) from None

    def __getitem__(self, index: int):
        image = torch.from_numpy(np.array(self.load(index), dtype=np.uint8)).permute(2, 0, 1).contiguous()
        label = -1
        if self.rows.labels is not None:
            label = self.class_to_index.get(self.rows.labels[index], -1)
        return index, image, label
