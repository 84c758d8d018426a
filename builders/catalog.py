"""The catalog: one Parquet row per stored image (schema below), written per shard as a part file and
merged in shard order at the end of a build."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

CATALOG_SCHEMA = pa.schema([
    ("id", pa.string()),  # "<source>/<source key>"
    ("source", pa.string()),
    ("source_split", pa.string()),
    ("source_path", pa.string()),  # relative to the data root
    ("label", pa.string()),
    ("label_index", pa.int32()),
    ("video_uid", pa.string()),
    ("frame_time_s", pa.float64()),
    ("frame_index", pa.int64()),
    ("orig_width", pa.int32()),
    ("orig_height", pa.int32()),
    ("width", pa.int32()),
    ("height", pa.int32()),
    ("num_objects", pa.int32()),
    ("sha256", pa.string()),  # of the stored JPEG bytes
    ("shard", pa.string()),  # file name under shards/
    ("key", pa.string()),  # webdataset key: <key>.jpg and <key>.json in the shard
    ("offset", pa.int64()),  # byte offset of the JPEG data inside the tar
    ("size", pa.int32()),  # byte size of the JPEG data
    ("meta", pa.string()),  # JSON object of source-specific metadata, or null
])

REJECT_SCHEMA = pa.schema([
    ("id", pa.string()),
    ("source", pa.string()),
    ("source_path", pa.string()),
    ("reason", pa.string()),
    ("detail", pa.string()),
])

WRITE_OPTIONS = dict(compression="zstd", compression_level=9, use_dictionary=["source", "source_split",
                     "label", "video_uid", "shard"], write_statistics=True)


def table(rows: list[dict], schema: pa.Schema) -> pa.Table:
    return pa.Table.from_pylist(rows, schema=schema)


def write_atomic(tbl: pa.Table, path: Path, row_group_size: int = 128 * 1024) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(tbl, tmp, row_group_size=row_group_size, **WRITE_OPTIONS)
    os.replace(tmp, path)


def merge(parts: Iterable[Path], schema: pa.Schema, out: Path) -> int:
    """Concatenate part files in the given order into `out` without holding them all in memory."""
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    rows = 0
    with pq.ParquetWriter(tmp, schema, **WRITE_OPTIONS) as writer:
        pending: list[pa.Table] = []
        pending_rows = 0
        for part in parts:
            tbl = pq.read_table(part, schema=schema)
            pending.append(tbl)
            pending_rows += tbl.num_rows
            if pending_rows >= 128 * 1024:
                writer.write_table(pa.concat_tables(pending), row_group_size=128 * 1024)
                rows += pending_rows
                pending, pending_rows = [], 0
        if pending:
            writer.write_table(pa.concat_tables(pending), row_group_size=128 * 1024)
            rows += pending_rows
    os.replace(tmp, out)
    return rows
