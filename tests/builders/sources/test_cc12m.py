"""Scale features of the builder: the CC12M tar index cache."""

from __future__ import annotations

import io
import os
import shutil
import tarfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from builders.records import Record, Reject
from builders.sources import get_source
from tests.helpers.sources_raw import Painter, write_cc12m


@pytest.fixture()
def cc_root(tmp_path):
    root = tmp_path / "data"
    write_cc12m(root, Painter(7), {}, shards=((6, 1), (5, 2), (4, 0)), incomplete=0)
    return root


def _records(root: Path, index_dir: Path | None):
    src = get_source("cc12m", index_dir=index_dir)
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
    from tests.helpers import run_cli

    out = tmp_path / "out"
    bad = run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--ray-address", "auto",
                  check=False)
    assert bad.returncode == 2 and "--ray-address auto needs --engine ray" in bad.stderr
    bad = run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--engine", "spark",
                  check=False)
    assert bad.returncode == 2 and len(bad.stderr.splitlines()) == 1
    assert "Invalid value for '--engine': 'spark' is not one of 'local', 'serial', 'processes', 'ray'" in bad.stderr
    assert not out.exists()


def _tar(path: Path, members: dict[str, bytes], fmt: int, dirs: tuple[str, ...] = (), pax: dict | None = None,
         global_pax: dict | None = None) -> None:
    with tarfile.open(path, "w", format=fmt, pax_headers=global_pax or {}) as tf:
        for d in dirs:
            info = tarfile.TarInfo(d)
            info.type = tarfile.DIRTYPE
            tf.addfile(info)
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            if pax:
                info.pax_headers = dict(pax)
            tf.addfile(info, io.BytesIO(data))


def _read_members(path: Path) -> dict[str, bytes]:
    from builders.sources.cc12m import tar_members

    raw = path.read_bytes()
    return {name: raw[off:off + size] for name, off, size in tar_members(path)}


def test_tar_members_reads_gnu_long_names_ustar_prefixes_and_pax_records(tmp_path):
    long = "d" * 60 + "/" + "k" * 120 + ".jpg"  # > 100 bytes: a GNU 'L' record / a pax path / a ustar prefix
    members = {long: b"\xff\xd8jpeg", "000001.txt": b"a caption"}
    _tar(tmp_path / "gnu.tar", members, tarfile.GNU_FORMAT, dirs=("sub",))
    assert _read_members(tmp_path / "gnu.tar") == members  # the directory entry is not a member
    _tar(tmp_path / "pax.tar", members, tarfile.PAX_FORMAT, pax={"comment": "x"}, global_pax={"comment": "g"})
    assert _read_members(tmp_path / "pax.tar") == members
    prefixed = {"p" * 90 + "/" + "n" * 60 + ".jpg": b"data"}  # fits ustar's 155-byte prefix + 100-byte name
    _tar(tmp_path / "ustar.tar", prefixed, tarfile.USTAR_FORMAT)
    assert _read_members(tmp_path / "ustar.tar") == prefixed


def test_tar_members_reads_pax_sizes_and_base256_sizes(tmp_path):
    # A pax 'size' record overrides the header's size field (how tar stores members over 8 GiB).
    _tar(tmp_path / "pax.tar", {"a.jpg": b"12345"}, tarfile.PAX_FORMAT, pax={"size": "5"})
    raw = bytearray((tmp_path / "pax.tar").read_bytes())
    at = raw.find(b"a.jpg\0", 512)  # the member's own header, after the pax record
    raw[at + 124:at + 136] = b"00000000000\0"  # its size field says 0: only the pax record has the size
    raw[at + 148:at + 156] = b" " * 8
    raw[at + 148:at + 156] = f"{sum(raw[at:at + 512]):06o}\0 ".encode()
    (tmp_path / "pax.tar").write_bytes(bytes(raw))
    assert tarfile.open(tmp_path / "pax.tar").extractfile("a.jpg").read() == b"12345"  # tar itself agrees
    assert _read_members(tmp_path / "pax.tar") == {"a.jpg": b"12345"}
    # GNU base-256 size field: 0x80 then the size big-endian (patched into a plain header, checksum redone).
    _tar(tmp_path / "b256.tar", {"b.jpg": b"abcdefg"}, tarfile.GNU_FORMAT)
    raw = bytearray((tmp_path / "b256.tar").read_bytes())
    raw[124:136] = b"\x80" + (7).to_bytes(11, "big")
    raw[148:156] = b" " * 8
    raw[148:156] = f"{sum(raw[:512]):06o}\0 ".encode()
    (tmp_path / "b256.tar").write_bytes(bytes(raw))
    assert tarfile.open(tmp_path / "b256.tar").getmember("b.jpg").size == 7  # tar itself agrees
    assert _read_members(tmp_path / "b256.tar") == {"b.jpg": b"abcdefg"}


def test_tar_members_without_end_blocks_and_a_malformed_pax_body(tmp_path):
    from builders.sources.cc12m import _pax_records

    _tar(tmp_path / "t.tar", {"a.jpg": b"A" * 10, "b.jpg": b"B" * 600}, tarfile.GNU_FORMAT)
    raw = (tmp_path / "t.tar").read_bytes()
    (tmp_path / "cut.tar").write_bytes(raw[:512 + 512 + 512 + 1024])  # both members, no zero end blocks
    assert _read_members(tmp_path / "cut.tar") == {"a.jpg": b"A" * 10, "b.jpg": b"B" * 600}
    assert _pax_records(b"12 path=abc\ngarbage") == {"path": "abc"}


def test_cc12m_load_rejects_a_missing_tar_and_a_member_cut_short(tmp_path):
    from builders.sources import get_source

    src = get_source("cc12m")
    (tmp_path / "cc12m").mkdir()
    (tmp_path / "cc12m" / "00000.tar").write_bytes(b"x" * 1000)
    recs = [Record(id="cc12m/1", source="cc12m", source_split="train", source_path="cc12m/00001.tar",
                   meta={"member": "1.jpg", "member_offset": 512, "member_size": 10}),
            Record(id="cc12m/2", source="cc12m", source_split="train", source_path="cc12m/00000.tar",
                   meta={"member": "2.jpg", "member_offset": 900, "member_size": 200})]
    got = {rec.id: pay for rec, pay in src.load(tmp_path / "cc12m", recs)}
    assert got["cc12m/1"].reason == "missing file" and "00001.tar" in got["cc12m/1"].detail
    assert got["cc12m/2"] == Reject("truncated tar", "cc12m/00000.tar: member 2.jpg ends early")


def test_cc12m_refuses_a_shard_table_without_key_and_status(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source

    root = tmp_path / "cc12m"
    root.mkdir()
    _tar(root / "00000.tar", {"000000000.jpg": b"x"}, tarfile.GNU_FORMAT)
    pq.write_table(pa.table({"key": ["000000000"], "caption": ["c"]}), root / "00000.parquet")
    with pytest.raises(LayoutError, match=r"00000.parquet is not an img2dataset shard table \(no key/status"):
        list(get_source("cc12m").records(root, ["train"]))


def test_tar_members_reads_pre_posix_v7_headers(tmp_path):
    _tar(tmp_path / "v7.tar", {"000000001.jpg": b"old-style"}, tarfile.USTAR_FORMAT)
    raw = bytearray((tmp_path / "v7.tar").read_bytes())
    raw[257:265] = b"\0" * 8  # no "ustar" magic: a V7 header (no prefix field)
    raw[345:500] = b"junk-prefix".ljust(155, b"\0")  # would be a prefix in ustar; V7 ignores it
    raw[148:156] = b" " * 8
    raw[148:156] = f"{sum(raw[:512]):06o}\0 ".encode()
    (tmp_path / "v7.tar").write_bytes(bytes(raw))
    assert _read_members(tmp_path / "v7.tar") == {"000000001.jpg": b"old-style"}
