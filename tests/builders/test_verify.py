"""Every kind of mismatch `builders verify` promises to find, each made by hand in a copy of a real build."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from builders.verify import verify


def _copy(demo_build, tmp_path, name):
    copy = tmp_path / name
    shutil.copytree(demo_build, copy)
    return copy


def _edit_catalog(folder, column, index, value):
    tbl = pq.read_table(folder / "catalog.parquet")
    values = tbl.column(column).to_pylist()
    values[index] = value
    i = tbl.schema.get_field_index(column)
    pq.write_table(tbl.set_column(i, tbl.schema.field(i), pa.array(values, type=tbl.schema.field(i).type)),
                   folder / "catalog.parquet")
    return tbl.slice(index, 1).to_pylist()[0]


def _edit_info(folder, edit):
    info = json.loads((folder / "build.json").read_text())
    edit(info)
    (folder / "build.json").write_text(json.dumps(info))
    return info


def test_a_clean_build_has_no_problems(demo_build):
    assert verify(demo_build) == []


def test_row_count(demo_build, tmp_path):
    folder = _copy(demo_build, tmp_path, "rows")
    info = _edit_info(folder, lambda i: i.update(images=i["images"] + 1))
    assert verify(folder) == [f"catalog has {info['images'] - 1} rows, build.json says {info['images']}"]


def test_shard_absent_from_build_json(demo_build, tmp_path):
    folder = _copy(demo_build, tmp_path, "absent")
    info = _edit_info(folder, lambda i: i.update(shards=i["shards"][1:]))
    dropped = json.loads((demo_build / "build.json").read_text())["shards"][0]["name"]
    problems = verify(folder)
    assert f"catalog rows point to shard {dropped}, which build.json does not list" in problems
    assert len(info["shards"]) >= 1


def test_per_shard_count(demo_build, tmp_path):
    folder = _copy(demo_build, tmp_path, "count")
    info = _edit_info(folder, lambda i: i["shards"][0].update(count=i["shards"][0]["count"] + 2))
    shard = info["shards"][0]
    assert any(f"catalog has {shard['count'] - 2} rows, build.json says {shard['count']}" in p for p in verify(folder))


def test_member_missing(demo_build, tmp_path):
    folder = _copy(demo_build, tmp_path, "member")
    row = _edit_catalog(folder, "key", 3, "no_such_key")
    assert any(f"member no_such_key.jpg of {row['id']} is missing" in p for p in verify(folder))


@pytest.mark.parametrize("column", ["offset", "size"])
def test_offset_and_size(demo_build, tmp_path, column):
    folder = _copy(demo_build, tmp_path, column)
    original = pq.read_table(demo_build / "catalog.parquet").slice(4, 1).to_pylist()[0]
    _edit_catalog(folder, column, 4, original[column] + 512)
    offset = original["offset"] + (512 if column == "offset" else 0)
    size = original["size"] + (512 if column == "size" else 0)
    problems = verify(folder)
    assert any(f"{original['key']}.jpg is at {original['offset']}+{original['size']}, catalog says {offset}+{size}"
               in p for p in problems), problems


def test_shard_bytes_changed(demo_build, tmp_path):
    folder = _copy(demo_build, tmp_path, "bytes")
    shard = sorted((folder / "shards").iterdir())[0]
    with open(shard, "ab") as f:
        f.write(b"\0" * 1024)  # tar padding: members unchanged, the checksum is not
    assert any("size/sha256 differ from build.json" in p for p in verify(folder))


def test_verify_reports_a_missing_json_member(demo_build, tmp_path):
    import shutil

    from builders.verify import verify

    build = tmp_path / "demo"
    shutil.copytree(demo_build, build)
    row = pq.read_table(build / "catalog.parquet").sort_by("id").slice(0, 1).to_pylist()[0]
    shard = build / "shards" / row["shard"]
    raw = bytearray(shard.read_bytes())
    name = f"{row['key']}.json".encode() if "key" in row else None
    if name is None:
        name = f"{Path(row['id']).name}.json".encode()
    at = raw.find(name + b"\0")
    assert at >= 0 and at % 512 == 0
    raw[at:at + len(name)] = name[:-4] + b"jsox"  # the same member renamed: offsets stay as they are
    raw[at + 148:at + 156] = b" " * 8
    raw[at + 148:at + 156] = f"{sum(raw[at:at + 512]):06o}\0 ".encode()
    shard.write_bytes(bytes(raw))
    problems = verify(build)
    assert f"{shard}: member {name.decode()[:-5]}.json of {row['id']} is missing" in problems
    assert problems == [f"{shard}: size/sha256 differ from build.json", problems[1]]  # nothing else found
