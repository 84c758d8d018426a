"""builders.shards: member offsets, fixed headers and the temporary file of an aborted shard."""

from __future__ import annotations

import hashlib
import json
import tarfile

from builders import shards


def test_shard_offsets_point_at_the_image_bytes_and_headers_are_fixed(tmp_path):
    payloads = [(f"{i:09d}", bytes([i]) * (100 + 37 * i), json.dumps({"i": i}).encode()) for i in range(5)]

    def write(path):
        w = shards.ShardWriter(path)
        offsets = [w.add(*p) for p in payloads]
        assert w.count == 5
        return offsets, w.finish()

    offsets, (size, digest) = write(tmp_path / "a.tar")
    data = (tmp_path / "a.tar").read_bytes()
    assert size == len(data) and digest == hashlib.sha256(data).hexdigest()
    for offset, (_, image, _) in zip(offsets, payloads):
        assert data[offset:offset + len(image)] == image
    with tarfile.open(tmp_path / "a.tar") as tar:
        members = tar.getmembers()
    assert [m.name for m in members] == [f"{k}.{ext}" for k, _, _ in payloads for ext in ("jpg", "json")]
    assert {(m.mtime, m.mode, m.uname, m.gname) for m in members} == {(shards.MTIME, 0o644, "", "")}
    assert write(tmp_path / "b.tar")[1] == (size, digest)  # byte-identical
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.tar", "b.tar"]  # no temporary left


def test_abort_removes_the_temporary_file(tmp_path):
    w = shards.ShardWriter(tmp_path / "x.tar")
    w.add("000000000", b"abc", b"{}")
    assert w.tmp.exists()
    w.abort()
    assert list(tmp_path.iterdir()) == []
