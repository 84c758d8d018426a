"""Scale features of the builder: the CC12M tar index cache."""

from __future__ import annotations

import io
import os
import shutil
import tarfile
from pathlib import Path

import pytest

from builders.sources import get_source
from tests.helpers.sources_raw import Painter, write_cc12m


@pytest.fixture()
def cc_root(tmp_path):
    root = tmp_path / "data"
    write_cc12m(root, Painter(7), {}, shards=((6, 1), (5, 2), (4, 0)), incomplete=0)
    return root


def _records(root: Path, index_dir: Path | None):
    src = get_source("cc12m")
    src.index_dir = index_dir
    src.check(root / "cc12m", ["train"])
    return src, [(r.id, r.meta["member"], r.meta["member_offset"], r.meta["member_size"])
                 for r in src.records(root / "cc12m", ["train"])]


def test_cc12m_index_is_cached_per_tar_and_rebuilt_only_for_a_changed_tar(cc_root, tmp_path):
    index = tmp_path / "index"
    plain_src, plain = _records(cc_root, None)
    assert plain_src.details["tar_index"] == {"cached": 0, "indexed": 3}
    first_src, first = _records(cc_root, index)
    assert first == plain and first_src.details["tar_index"] == {"cached": 0, "indexed": 3}
    assert sorted(p.name for p in index.iterdir()) == ["00000.tar.parquet", "00001.tar.parquet", "00002.tar.parquet"]
    again_src, again = _records(cc_root, index)
    assert again == plain and again_src.details["tar_index"] == {"cached": 3, "indexed": 0}

    # Rewrite 00001.tar with its members in another order and an extra member first: the offsets move.
    tar = cc_root / "cc12m" / "00001.tar"
    with tarfile.open(tar) as tf:
        members = [(m, tf.extractfile(m).read()) for m in tf.getmembers()]
    with tarfile.open(tar, "w", format=tarfile.USTAR_FORMAT) as tf:
        pad = tarfile.TarInfo("padding.bin")
        pad.size = 5000
        tf.addfile(pad, io.BytesIO(b"\0" * 5000))
        for m, data in reversed(members):
            tf.addfile(m, io.BytesIO(data))
    st = tar.stat()
    os.utime(tar, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    changed_src, changed = _records(cc_root, index)
    assert changed_src.details["tar_index"] == {"cached": 2, "indexed": 1}
    assert changed == _records(cc_root, None)[1] != plain
    loaded = dict((r.id, data) for r, data in changed_src.load(cc_root / "cc12m", list(
        changed_src.records(cc_root / "cc12m", ["train"]))))
    with tarfile.open(tar) as tf:
        for rid, name, _, _ in changed:
            if rid.startswith("cc12m/00001"):
                assert loaded[rid] == tf.extractfile(name).read()

    # A damaged index file is rebuilt (with a warning), not trusted.
    (index / "00002.tar.parquet").write_bytes(b"not parquet")
    damaged_src, damaged = _records(cc_root, index)
    assert damaged == changed and damaged_src.details["tar_index"] == {"cached": 2, "indexed": 1}
    shutil.rmtree(index)


def test_engine_options_are_checked_before_anything_is_written(sample_root, tmp_path):
    from conftest import run_cli

    out = tmp_path / "out"
    bad = run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--ray-address", "auto",
                  check=False)
    assert bad.returncode == 2 and "--ray-address auto needs --engine ray" in bad.stderr
    bad = run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--engine", "spark",
                  check=False)
    assert bad.returncode == 2 and len(bad.stderr.splitlines()) == 1
    assert "Invalid value for '--engine': 'spark' is not one of 'local', 'serial', 'processes', 'ray'" in bad.stderr
    assert not out.exists()
