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
