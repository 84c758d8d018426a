"""evals.catalogs: reading catalogs (limits, columns, errors, unlabelled rows) and the eval transform's sizes."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from PIL import Image

from evals.catalogs import CatalogImages, CatalogRows, read_catalog, resize_center_crop
from evals.errors import EvalInputError
from slotmim_core.catalogs import BadCatalog, BuildInfo
from tests.helpers import one_line_error as _message


def test_read_catalog_limit_and_columns(two_colour_catalog, tmp_path):
    assert _message(EvalInputError, read_catalog, two_colour_catalog, limit=0) == \
        "limit must be a positive number of images, got 0; leave it out to use every image"
    assert len(read_catalog(two_colour_catalog, limit=2).ids) == 2
    bare = tmp_path / "bare" / "catalog.parquet"
    bare.parent.mkdir()
    pq.write_table(pa.table({"id": ["a"], "shard": ["x.tar"]}), bare)
    BuildInfo(recipe="bare").write(bare.parent)  # a finished build (the core's rule), with too few columns
    assert _message(EvalInputError, read_catalog, bare) == \
        f"catalog {bare} lacks columns offset, size; rebuild it with `builders build`"


def test_resize_center_crop_sizes():
    rng = np.random.default_rng(0)
    exact = Image.fromarray(rng.integers(0, 256, (256, 256, 3), dtype=np.uint8))
    # already at the resize size (256 for 224): only the centre crop, the pixels untouched
    assert np.array_equal(np.array(resize_center_crop(exact, 224)), np.array(exact)[16:240, 16:240])
    flat = Image.new("RGB", (100, 60), (10, 200, 30))
    small = resize_center_crop(flat, 64, resize_ratio=0.5)  # shorter side 32 < 64: resized up to the crop
    assert small.size == (64, 64) and np.all(np.array(small) == (10, 200, 30))


def test_catalog_images_errors_and_unlabelled_rows(two_colour_catalog, tmp_path):
    rows = read_catalog(two_colour_catalog)
    unlabelled = CatalogRows(rows.path, rows.ids, rows.shards, rows.offsets, rows.sizes, labels=None)
    ds = CatalogImages(unlabelled, img_size=32)
    index, image, label = ds[1]
    assert index == 1 and image.shape == (3, 32, 32) and image.dtype == torch.uint8 and label == -1
    ds.catalog._pid = -1  # as in a forked DataLoader worker: descriptors are opened again there
    assert ds.read_bytes(0)[:2] == b"\xff\xd8" and ds.catalog._pid == os.getpid()
    missing = CatalogRows(rows.path, rows.ids, ["gone.tar"] * len(rows.ids), rows.offsets, rows.sizes, None)
    assert _message(EvalInputError, CatalogImages, missing) == \
        f"catalog {rows.path}: 1 shard(s) missing under {rows.path.parent / 'shards'} (first: gone.tar)"
    # a truncated copy of the shard
    copy = tmp_path / "copy"
    (copy / "shards").mkdir(parents=True)
    shard = rows.path.parent / "shards" / rows.shards[0]
    (copy / "shards" / rows.shards[0]).write_bytes(shard.read_bytes()[: int(rows.offsets[-1]) + 10])
    (copy / "catalog.parquet").write_bytes(rows.path.read_bytes())
    shutil.copy(rows.path.parent / "build.json", copy / "build.json")
    cut = CatalogImages(read_catalog(copy), img_size=32)
    assert _message(BadCatalog, cut.read_bytes, len(rows.ids) - 1) == \
        f"shard {copy / 'shards' / rows.shards[0]} is truncated at image {rows.ids[-1]}"
    assert _message(BadCatalog, cut.load, len(rows.ids) - 1) == \
        f"shard {copy / 'shards' / rows.shards[0]} is truncated at image {rows.ids[-1]}"  # the catalog's own error
    # an image whose bytes are not an image any more, and a catalog table that is not Parquet
    data = bytearray(shard.read_bytes())
    start = int(rows.offsets[0])
    data[start:start + int(rows.sizes[0])] = b"\x00" * int(rows.sizes[0])
    (copy / "shards" / rows.shards[0]).write_bytes(bytes(data))
    text = _message(EvalInputError, CatalogImages(read_catalog(copy), img_size=32).load, 0)
    assert text.startswith(f"image {rows.ids[0]} in {rows.shards[0]} does not decode (") and \
        text.endswith("); check offsets with `builders verify`")
    (copy / "catalog.parquet").write_bytes(b"not parquet at all")
    text = _message(EvalInputError, read_catalog, copy)
    assert text.startswith(f"catalog {copy / 'catalog.parquet'} is not a readable Parquet file (")
