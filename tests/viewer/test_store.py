"""viewer.store: the byte-bounded LRU, SQL limits, image byte ranges and the thumbnail cache."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def store(demo_build, tmp_path_factory):
    """A Store over a copy of the demo build (the tests add files to it)."""
    import shutil

    from viewer.store import Store

    out = tmp_path_factory.mktemp("serve")
    shutil.copytree(demo_build, out / "demo")
    return Store(out, location_cache=2)


def test_lru_bytes_replacing_a_key_keeps_the_byte_count():
    from viewer.store import LRUBytes

    lru = LRUBytes(10)
    lru.put("a", b"123")
    lru.put("a", b"12345")
    lru.put("b", b"xx")
    assert (lru.bytes, len(lru), lru.get("a")) == (7, 2, b"12345")
    lru.put("c", b"abcdef")  # 13 > 10: the least recently used go ("b", then "a", read after "b")
    assert (lru.bytes, len(lru), lru.get("b"), lru.get("a"), lru.get("c")) == (6, 1, None, None, b"abcdef")


def test_store_sql_without_limit_location_cap_and_reports(store):
    tbl, more = store.sql("SELECT 41 + 1 AS x")
    assert tbl.to_pylist() == [{"x": 42}] and more is False
    ids = [r["id"] for r in store.select(f"SELECT id FROM {store.view('demo')} ORDER BY id LIMIT 3")]
    found = store.locate_many(ids, ["demo"] * 3)
    assert sorted(found) == [0, 1, 2] and [found[i].id for i in range(3)] == ids
    assert len(store._locations) == 2 and {k[2] for k in store._locations} < set(ids)  # capped at 2
    assert store.report_table("demo", "rejects") == ([], 0)  # the demo build rejects nothing: an empty table
    (store.build_dir("demo") / "rejects.parquet").unlink()
    assert store.report_table("demo", "rejects") == (None, 0)


def test_store_image_bytes_refuses_bad_ranges_and_non_files(store):
    from viewer.store import BadRow, Location

    row = store.select(f"SELECT id, shard, \"offset\", size, sha256 FROM {store.view('demo')} LIMIT 1")[0]
    good = Location("demo", row["id"], row["shard"], row["offset"], row["size"], row["sha256"])
    assert len(store.image_bytes(good)) == row["size"]
    for off, size in ((-1, 10), (0, 0), ("3", 10)):
        with pytest.raises(BadRow, match="is not valid"):
            store.image_bytes(Location("demo", "x", row["shard"], off, size, None))
    (store.build_dir("demo") / "shards" / "a-folder").mkdir(exist_ok=True)
    with pytest.raises(BadRow, match="shard a-folder is not a regular file"):
        store.image_bytes(Location("demo", "x", "a-folder", 0, 10, None))


def test_store_thumbnail_from_cache_and_from_a_request_already_making_it(store):
    from concurrent.futures import Future

    from viewer.store import Location

    row = store.select(f"SELECT id, shard, \"offset\", size, sha256 FROM {store.view('demo')} LIMIT 1 OFFSET 5")[0]
    loc = Location("demo", row["id"], row["shard"], row["offset"], row["size"], row["sha256"])
    first = store.thumbnail(loc)
    assert first[:2] == b"\xff\xd8" and store.thumbnail(loc) is first  # the second is the cached bytes
    other = Location("demo", row["id"], row["shard"], row["offset"], row["size"], "another-sha")
    fut: Future = Future()
    fut.set_result(b"made elsewhere")
    store._inflight[store._thumb_key(other)] = fut
    try:
        assert store.thumbnail(other) == b"made elsewhere"  # joins the request in flight, makes nothing
    finally:
        store._inflight.clear()


def test_store_refuses_what_the_pages_never_ask(store):
    from builders.query import QueryError
    from viewer.store import MAX_OFFSET, NotFound

    for limit, offset in ((10, MAX_OFFSET + 1), (0, 0), (10_001, 0)):
        with pytest.raises(QueryError, match="page out of range"):
            store.sql("SELECT 1", limit=limit, offset=offset)
    with pytest.raises(QueryError, match="one statement at a time"):
        store.grouped("SELECT 1; SELECT 2", {})
    for call in (store.build_dir, store.view, store.ident):
        with pytest.raises(NotFound, match="no catalog named 'nope'"):
            call("nope")


def test_store_sql_errors_are_one_line_with_a_hint(store):
    from builders.query import QueryError

    with pytest.raises(QueryError) as info:
        store.sql("SELECT * FROM nope", limit=10)
    assert str(info.value).endswith("does not exist! (views: demo, plus 'catalogs')")
    with pytest.raises(QueryError, match=r"^Conversion Error: Could not convert string 'x' to INT32$"):
        store.sql("SELECT CAST('x' AS INT) AS v", limit=10)
    total, groups = store.grouped("SELECT range AS n FROM range(7)", {"odd": "n % 2 = 1"})
    assert total == 7 and sorted(groups["odd"]) == [(False, 4), (True, 3)]


def test_store_runaway_statements_are_stopped(demo_build, tmp_path):
    import shutil

    from builders.query import QueryError
    from viewer.store import Store

    shutil.copytree(demo_build, tmp_path / "demo")
    s = Store(tmp_path, sql_timeout_s=0.3)
    huge = "SELECT count(*) AS n FROM range(1000000000000) a, range(1000) b"
    with pytest.raises(QueryError, match="ran longer than 0.3 s and was stopped"):
        s.sql(huge, limit=10)
    with pytest.raises(QueryError, match="ran longer than 0.3 s and was stopped"):
        s.grouped("SELECT range AS n FROM range(1000000000000)", {"n": "n % 2"})
    assert s.sql("SELECT 1 AS x")[0].to_pylist() == [{"x": 1}]  # the cursor is usable again


def test_store_build_record_that_no_longer_reads(demo_build, tmp_path, caplog):
    """build.json rewritten while the generation that found it is still current: an empty record and one
    warning naming the file, not an exception on the page."""
    import shutil

    from slotmim_core.catalogs import BuildInfo
    from viewer.store import Store

    shutil.copytree(demo_build, tmp_path / "demo")
    s = Store(tmp_path)
    assert s.build_info("demo").recipe == "demo"
    (tmp_path / "demo" / "build.json").write_text("{ not json")
    with caplog.at_level("WARNING", logger="viewer.store"):
        assert s.build_info("demo") == BuildInfo()
    assert any("build.json" in r.getMessage() for r in caplog.records)


def test_store_warnings_are_said_once_across_reopenings(demo_build, tmp_path):
    import json
    import shutil

    from viewer.store import Store

    shutil.copytree(demo_build, tmp_path / "demo")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "build.json").write_text(json.dumps({"recipe": "x"}))
    (tmp_path / "broken" / "catalog.parquet").write_bytes(b"not parquet")
    said: list[str] = []
    s = Store(tmp_path, on_warning=said.append)
    assert len(said) == 1 and "skipping catalog" in said[0] and "broken" in said[0]
    shutil.copytree(demo_build, tmp_path / "second")
    assert s.refresh().cats.views.keys() == {"demo", "second"}  # a new generation, the broken one still there
    assert len(said) == 1 and s.warnings == said  # not said again, still listed for the front page


def test_store_starts_over_a_catalog_whose_rows_do_not_read(demo_build, tmp_path, caplog):
    """A catalog.parquet whose footer reads but whose data pages are garbage: the view is made, the warm-up
    query fails, the store starts and says which view."""
    import shutil
    import struct

    from viewer.store import Store

    shutil.copytree(demo_build, tmp_path / "demo")
    path = tmp_path / "demo" / "catalog.parquet"
    data = bytearray(path.read_bytes())
    footer = struct.unpack("<i", data[-8:-4])[0]
    end = len(data) - 8 - footer
    data[4:end] = b"\xff" * (end - 4)
    path.write_bytes(bytes(data))
    with caplog.at_level("WARNING", logger="viewer.store"):
        s = Store(tmp_path)
    assert s.names == ["demo"]
    assert [r.getMessage().split(":")[0] for r in caplog.records] == ["view demo does not read"]
