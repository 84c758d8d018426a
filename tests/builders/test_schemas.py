"""builders.schemas: tables written in the catalog's schema."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from builders import schemas


def test_write_table_casts_a_table_to_the_schema(tmp_path):
    from builders.schemas import write_table

    schema = pa.schema([("id", pa.string()), ("n", pa.int64())])
    write_table(pa.table({"id": ["a"], "n": pa.array([1], pa.int32())}), schema, tmp_path / "t.parquet")
    got = pq.read_table(tmp_path / "t.parquet")
    assert got.schema.field("n").type == pa.int64() and got.to_pylist() == [{"id": "a", "n": 1}]


def _catalog_part(path: Path, first: int, n: int) -> None:
    rows = [{"id": f"demo/{first + i}", "source": "demo", "source_split": "train",
             "source_path": f"demo/{first + i}.jpg", "shard": "000000.tar", "key": f"{first + i:09d}",
             "offset": 512 * (first + i), "size": 100} for i in range(n)]
    schemas.write_table(schemas.table(rows, schemas.CATALOG), schemas.CATALOG, path)


@pytest.mark.parametrize("flush_at", [4, 7, 1000])
def test_merge_flushes_every_row_group_and_keeps_order_and_count(tmp_path, monkeypatch, flush_at):
    monkeypatch.setattr(schemas, "ROW_GROUP", flush_at)  # the flush's threshold (131,072 rows in a build)
    sizes = [3, 1, 5, 2, 4, 3]
    parts, first = [], 0
    for n, size in enumerate(sizes):
        parts.append(tmp_path / f"{n}.parquet")
        _catalog_part(parts[-1], first, size)
        first += size
    out = tmp_path / "catalog.parquet"
    assert schemas.merge(parts, schemas.CATALOG, out) == sum(sizes)
    ids = pq.read_table(out, columns=["id"]).column("id").to_pylist()
    assert ids == [f"demo/{i}" for i in range(sum(sizes))]


def test_merge_across_the_real_flush_threshold(tmp_path):
    """Two parts of 70,000 rows: the first flush happens after the second part (140,000 >= 131,072)."""
    n = 70_000
    for k in range(2):
        ids = pa.array([f"demo/{k * n + i}" for i in range(n)])
        cols = {f.name: pa.nulls(n, f.type) for f in schemas.CATALOG}
        cols.update(id=ids, source=pa.array(["demo"] * n), source_split=pa.array(["train"] * n),
                    source_path=ids, shard=pa.array(["000000.tar"] * n), key=ids,
                    offset=pa.array(np.arange(n, dtype=np.int64)), size=pa.array(np.full(n, 100, dtype=np.int64)))
        table = pa.table({f.name: cols[f.name].cast(f.type) for f in schemas.CATALOG}, schema=schemas.CATALOG)
        pq.write_table(table, tmp_path / f"{k}.parquet")
    out = tmp_path / "catalog.parquet"
    assert schemas.merge([tmp_path / "0.parquet", tmp_path / "1.parquet"], schemas.CATALOG, out) == 2 * n
    meta = pq.read_metadata(out)
    assert meta.num_rows == 2 * n
    ids = pq.read_table(out, columns=["id"]).column("id")
    assert [ids[i].as_py() for i in (0, n, 2 * n - 1)] == ["demo/0", f"demo/{n}", f"demo/{2 * n - 1}"]
