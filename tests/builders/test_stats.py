"""builders.stats: the summaries of one catalog, and a catalog that does not read."""

from __future__ import annotations

import shutil

import pytest

from slotmim_core.catalogs import BadCatalog


def test_a_catalog_whose_pages_do_not_read_is_one_line(demo_build, tmp_path):
    """The footer (schema, columns) reads, the rows do not: DuckDB's error, first line only, naming the file."""
    from builders.stats import catalog_stats

    copy = tmp_path / "demo"
    copy.mkdir()
    for name in ("catalog.parquet", "build.json"):
        shutil.copy(demo_build / name, copy / name)
    assert catalog_stats(copy)["table1"]["#Image"] == catalog_stats(demo_build)["table1"]["#Image"] > 0
    data = (copy / "catalog.parquet").read_bytes()
    footer = int.from_bytes(data[-8:-4], "little") + 8  # the metadata and its length: the schema stays whole
    (copy / "catalog.parquet").write_bytes(data[:4] + b"\0" * (len(data) - 4 - footer) + data[-footer:])
    with pytest.raises(BadCatalog) as info:
        catalog_stats(copy)
    message = str(info.value)
    assert message.startswith(f"{copy / 'catalog.parquet'}: not a readable catalog (") and "\n" not in message
    assert message.endswith("rerun `builders build` to rewrite it")
