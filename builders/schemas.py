"""Every table a build writes, in one place: the column contract other packages read
(`slotmim-train`, `slotmim-eval`, `builders query`) and the writers that keep it.

| file (in the build folder)  | schema               | one row per                                          |
| --------------------------- | -------------------- | ---------------------------------------------------- |
| `catalog.parquet`           | `CATALOG`            | stored image                                         |
| `rejects.parquet`           | `REJECTS`            | record that could not be stored, with the reason     |
| `duplicates.parquet`        | `DUPLICATES`         | record removed as a duplicate (same file/exact/near) |
| `near_duplicates.parquet`   | `NEAR_PAIRS`         | pair of images within the pHash distance             |
| `leakage.parquet`           | `LEAKAGE`            | (pre-training image, evaluation image it equals)     |
| `.content-hashes.parquet`   | `HASH_CACHE`         | hashed file (cache of `hashing.compute_hashes`)      |

Writers go through a temporary name and a rename, so a reader never sees half a file.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from slotmim_core.atomic import atomic_path
from slotmim_core.catalogs import catalog_schema

CATALOG = catalog_schema()  # the catalog's columns: owned by the core (slotmim_core.catalogs)

REJECTS = pa.schema([
    ("id", pa.string()),
    ("source", pa.string()),
    ("source_path", pa.string()),
    ("reason", pa.string()),
    ("detail", pa.string()),
])

DUPLICATES = pa.schema([
    ("id", pa.string()),
    ("source", pa.string()),
    ("source_path", pa.string()),
    ("kind", pa.string()),  # "same file", "exact" or "near"
    ("duplicate_of", pa.string()),  # id of the kept record
    ("duplicate_of_source", pa.string()),
    ("duplicate_of_path", pa.string()),
    ("distance", pa.int32()),  # pHash bits, near duplicates only
])

NEAR_PAIRS = pa.schema([
    ("id", pa.string()),  # the lower-ranked image of the pair
    ("source", pa.string()),
    ("other_id", pa.string()),
    ("other_source", pa.string()),
    ("distance", pa.int32()),
    ("cross_source", pa.bool_()),
])

LEAKAGE = pa.schema([
    ("id", pa.string()),
    ("source", pa.string()),
    ("source_path", pa.string()),
    ("eval_set", pa.string()),
    ("eval_path", pa.string()),  # relative to the data root
    ("sha256", pa.string()),  # hex, of the file bytes both share
])

HASH_CACHE = pa.schema([
    ("id", pa.string()),
    ("path", pa.string()),
    ("file_size", pa.int64()),
    ("mtime_ns", pa.int64()),
    ("member_offset", pa.int64()),  # inside a tar (CC12M), else -1
    ("sha256", pa.binary(32)),
    ("pixels_sha256", pa.binary(32)),
    ("phash", pa.uint64()),
])

# The catalog's (and its parts') Parquet options: dictionary-encoded repeated strings, statistics for
# DuckDB's pruning, zstd.
CATALOG_WRITE_OPTIONS = dict(compression="zstd", compression_level=9, use_dictionary=["source", "source_split",
                             "label", "video_uid", "shard"], write_statistics=True)
ROW_GROUP = 128 * 1024


def table(rows: list[dict], schema: pa.Schema) -> pa.Table:
    return pa.Table.from_pylist(rows, schema=schema)


def write_table(data: pa.Table | list[dict], schema: pa.Schema, path: Path,
                metadata: dict[str, str] | None = None) -> None:
    """Rows (or a table) with this schema to `path`, atomically. Catalog-shaped tables get the
    catalog's write options, the others plain zstd."""
    tbl = data if isinstance(data, pa.Table) else table(data, schema)
    if tbl.schema != schema:
        tbl = tbl.cast(schema)
    if metadata:
        tbl = tbl.replace_schema_metadata(metadata)
    options = CATALOG_WRITE_OPTIONS if schema in (CATALOG, REJECTS) else dict(compression="zstd")
    with atomic_path(path, fsync=False) as tmp:
        pq.write_table(tbl, tmp, row_group_size=ROW_GROUP, **options)


def merge(parts: Iterable[Path], schema: pa.Schema, out: Path) -> int:
    """Concatenate part files in the given order into `out` (atomically) without holding them all in
    memory; returns the number of rows."""
    rows = 0
    with atomic_path(out, fsync=False) as tmp:
        with pq.ParquetWriter(tmp, schema, **CATALOG_WRITE_OPTIONS) as writer:
            pending: list[pa.Table] = []
            pending_rows = 0
            for part in parts:
                tbl = pq.read_table(part, schema=schema)
                pending.append(tbl)
                pending_rows += tbl.num_rows
                if pending_rows >= ROW_GROUP:
                    writer.write_table(pa.concat_tables(pending), row_group_size=ROW_GROUP)
                    rows += pending_rows
                    pending, pending_rows = [], 0
            if pending:
                writer.write_table(pa.concat_tables(pending), row_group_size=ROW_GROUP)
                rows += pending_rows
    return rows
