"""builders.records: rows from catalog data and the bounded file read."""

from __future__ import annotations

import stat

from builders.records import Record, Reject


def test_record_from_row_parses_meta_json_or_keeps_a_dict():
    row = {"id": "x/1", "source": "x", "source_split": "train", "source_path": "x/1.jpg", "meta": '{"a": 1}'}
    assert Record.from_row(row).meta == {"a": 1}
    assert Record.from_row({**row, "meta": {"b": 2}}).meta == {"b": 2}
    assert Record.from_row({**row, "meta": None}).meta is None


def test_read_file_refuses_a_file_over_the_limit_and_names_kinds(tmp_path):
    from builders.records import _kind, read_file

    p = tmp_path / "big.jpg"
    p.write_bytes(b"x" * 100)
    got = read_file(p, max_bytes=99)
    assert isinstance(got, Reject) and got.reason == "file too large" and "100 bytes (limit 99)" in got.detail
    assert read_file(p, max_bytes=100) == b"x" * 100
    assert _kind(stat.S_IFIFO) == "a FIFO" and _kind(stat.S_IFLNK) == "not a regular file"


def test_read_file_of_a_file_shorter_than_its_size_reads_what_is_there():
    """fstat's size is an upper bound: a file that ends early (a sysfs file says 4096 bytes and holds a line; a file
    truncated meanwhile) gives the bytes it has, not a hang or an error."""
    from pathlib import Path

    import pytest

    from builders.records import read_file

    path = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    if not path.is_file() or path.stat().st_size <= len(path.read_bytes()):
        pytest.skip("no sysfs file that reports more bytes than it holds here")
    got = read_file(path)
    assert got == path.read_bytes() and 0 < len(got) < path.stat().st_size
