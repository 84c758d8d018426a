"""Branches of builders/ the end-to-end tests do not reach: option validation, rare file layouts (tar
flavours, JPEG marker streams, 16-bit images), the frame-table fallbacks of the Ego4D reader, the results
page's edge cases. Each test checks what the code returns or says, on real files where there are files."""

from __future__ import annotations

import io
import json
import os
import stat
import tarfile
from fractions import Fraction
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from builders.records import Record, Reject

# ----------------------------------------------------------------------------------------------- content


def test_dedup_config_rejects_each_bad_option():
    from builders.content import DedupConfig, DedupError

    with pytest.raises(DedupError, match=r"unknown key 'exactly'"):
        DedupConfig.from_recipe({"exactly": "bytes"})
    with pytest.raises(DedupError, match=r"exact = 'sha1'"):
        DedupConfig.from_recipe({"exact": "sha1"})
    with pytest.raises(DedupError, match=r"near duplicates 'drop'"):
        DedupConfig.from_recipe({}, near="drop")
    with pytest.raises(DedupError, match=r"distance 17"):
        DedupConfig.from_recipe({"near_duplicates": "report"}, near_max_distance=17)
    cfg = DedupConfig.from_recipe({"exact": "pixels", "near_max_distance": 5}, near="remove")
    assert (cfg.exact, cfg.near_duplicates, cfg.near_max_distance, cfg.same_file) == ("pixels", "remove", 5, True)


def _rec(i: int, source: str) -> Record:
    return Record(id=f"{source}/{i}", source=source, source_split="train", source_path=f"{source}/{i}.jpg")


def test_exact_duplicates_counts_same_source_pairs_and_removes_cross_source_ones():
    from builders.content import exact_duplicates

    recs = [_rec(0, "a"), _rec(1, "a"), _rec(2, "b"), _rec(3, "b")]
    keys = {"a/0": b"k", "a/1": b"k", "b/2": b"k", "b/3": b"other"}
    removed, within = exact_duplicates(recs, keys)
    assert within == 1  # a/1 is a copy of a/0, same source: kept, counted
    assert [(r["id"], r["duplicate_of"]) for r in removed] == [("b/2", "a/0")]


def test_near_pairs_and_near_duplicates_edge_cases():
    from builders.content import near_duplicates, near_pairs

    assert near_pairs(np.array([5], np.uint64), 3) == []
    assert near_duplicates([_rec(0, "a"), _rec(1, "b")], {"a/0": 7}, 3, True) == ([], [])
    # b/1 is within reach of a/0 (1 bit) and of a/2; c/3 of b/1 only, but b/1 is already gone, and of a/2.
    recs = [_rec(0, "a"), _rec(1, "b"), _rec(2, "a"), _rec(3, "c")]
    ph = {"a/0": 0b0000, "b/1": 0b0001, "a/2": 0b0011, "c/3": 0b0111}
    rows, removed = near_duplicates(recs, ph, 1, True)
    pairs = {(r["id"], r["other_id"], r["distance"], r["cross_source"]) for r in rows}
    assert pairs == {("a/0", "b/1", 1, True), ("b/1", "a/2", 1, True), ("a/2", "c/3", 1, True)}
    assert [(r["id"], r["duplicate_of"]) for r in removed] == [("b/1", "a/0"), ("c/3", "a/2")]
    # Same source within reach: a row, never a removal.
    rows, removed = near_duplicates([_rec(0, "a"), _rec(1, "a")], {"a/0": 0, "a/1": 1}, 2, True)
    assert [(r["cross_source"], r["distance"]) for r in rows] == [(False, 1)] and removed == []


def test_near_duplicates_chain_where_the_first_partner_is_gone(tmp_path):
    from builders.content import near_duplicates

    # c/2's partners are a/0 (kept: 2 bits) ... and b/1 (removed first, 1 bit); partners are walked in rank
    # order, so c/2 goes as a duplicate of a/0 even though b/1 is nearer.
    recs = [_rec(0, "a"), _rec(1, "b"), _rec(2, "c")]
    ph = {"a/0": 0b00, "b/1": 0b01, "c/2": 0b11}
    _, removed = near_duplicates(recs, ph, 2, True)
    assert [(r["id"], r["duplicate_of"]) for r in removed] == [("b/1", "a/0"), ("c/2", "a/0")]
    # With b first in rank order: a/1 (partner b/0) goes; c/2's partners b/0 (kept) -> goes with b/0.
    recs = [_rec(0, "b"), _rec(1, "a"), _rec(2, "c")]
    ph = {"b/0": 0b00, "a/1": 0b01, "c/2": 0b11}
    rows, removed = near_duplicates(recs, ph, 2, False)
    assert len(rows) == 3 and removed == []


def test_eval_hashes_indexes_present_files_and_skips_unreadable_ones(tmp_path):
    import hashlib

    from builders.content import eval_hashes

    (tmp_path / "voc").mkdir()
    (tmp_path / "voc" / "a.jpg").write_bytes(b"one")
    (tmp_path / "voc" / "b.jpg").write_bytes(b"one")
    index = eval_hashes(tmp_path, {"voc2012-val": ["voc/a.jpg", "voc/b.jpg", "voc/gone.jpg"]}, 1, None)
    assert index == {hashlib.sha256(b"one").digest(): [("voc2012-val", "voc/a.jpg"), ("voc2012-val", "voc/b.jpg")]}
    assert eval_hashes(tmp_path, {}, 1, None) == {}


# ----------------------------------------------------------------------------------------------- records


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


# ----------------------------------------------------------------------------------------------- images


def test_to_rgb_scales_32_bit_and_float_images():
    from builders.images import _to_rgb

    wide = Image.fromarray(np.array([[0, 1000], [500, 2000]], np.int32), "I")
    out = np.asarray(_to_rgb(wide))
    assert out.shape == (2, 2, 3) and out[1, 1, 0] == 255 and out[0, 1, 0] == 128 and out[0, 0, 0] == 0
    small = Image.fromarray(np.array([[0.0, 100.4], [200.0, 255.0]], np.float32), "F")
    out = np.asarray(_to_rgb(small))
    assert out[:, :, 1].tolist() == [[0, 100], [200, 255]]  # within 0..255: kept as is, not stretched
    empty = Image.new("F", (0, 0))
    assert _to_rgb(empty).size == (0, 0)


def test_scan_start_walks_standalone_markers_and_refuses_bad_lengths():
    from builders.images import has_end_marker, scan_start

    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (10, 20, 30)).save(buf, "JPEG")
    data = buf.getvalue()
    start = scan_start(data)
    assert start > 0
    # A TEM marker (FF 01) and a restart marker after SOI are standalone (no length): skipped.
    padded = data[:2] + b"\xff\x01\xff\xd0" + data[2:]
    assert scan_start(padded) == start + 4 and has_end_marker(padded)
    # A segment length below 2 cannot be: not a JPEG header stream.
    assert scan_start(data[:2] + b"\xff\xe0\x00\x01" + data[2:]) == -1
    assert not has_end_marker(data[:2] + b"\xff\xe0\x00\x01" + data[2:])


def test_strict_check_falls_back_to_pillow_without_simplejpeg(monkeypatch):
    from slotmim_data import images  # the codec's module (builders.images re-exports it)

    buf = io.BytesIO()
    Image.new("RGB", (16, 16), (1, 2, 3)).save(buf, "JPEG")
    monkeypatch.setattr(images, "simplejpeg", None)
    assert images.strict_jpeg_check(buf.getvalue(), (16, 16)) is None
    with pytest.raises(OSError):
        images.strict_jpeg_check(buf.getvalue()[:200], (16, 16))


# ----------------------------------------------------------------------------------------------- query


def test_query_literals_missing_out_and_explain_rules(tmp_path):
    from builders.query import QueryError, _check_explain, built_catalogs, check_read_only, quote_literal

    assert quote_literal("it's") == "'it''s'"
    with pytest.raises(ValueError, match="NUL byte"):
        quote_literal("a\x00b")
    assert built_catalogs(tmp_path / "nowhere") == {}
    with pytest.raises(QueryError, match="only as EXPLAIN SELECT"):
        _check_explain("SELECT 1")
    assert check_read_only("EXPLAIN SELECT 1") == ["EXPLAIN SELECT 1"]


def test_query_over_an_empty_out_has_no_union_view_and_refuses_file_access(tmp_path):
    from builders.query import UNION_VIEW, QueryError, execute, open_catalogs

    (tmp_path / "out").mkdir()
    cats = open_catalogs(tmp_path / "out")
    assert cats.views == {}
    with pytest.raises(QueryError, match="does not exist"):
        execute(cats, f"SELECT * FROM {UNION_VIEW}", tmp_path / "out")
    secret = tmp_path / "secret.csv"
    secret.write_text("a\n1\n")
    with pytest.raises(QueryError, match="no other files, URLs or extensions"):
        execute(cats, f"SELECT * FROM read_csv('{secret}')")
    with pytest.raises(QueryError) as got:  # any other SQL error: its first line, no hint
        execute(cats, "SELECT 'a' + 1")
    assert "(" not in str(got.value).split("Error", 1)[0] and "views" not in str(got.value)


# ----------------------------------------------------------------------------------------------- recipes


def _recipe(tmp_path: Path, text: str, name: str = "r.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_recipe_rejects_non_string_subdir_and_empty_components(tmp_path):
    from builders.recipes import RecipeError, parse

    with pytest.raises(RecipeError, match="data_subdir must be a string, got 3"):
        parse(_recipe(tmp_path, 'name = "r"\ndata_subdir = 3\n[[components]]\nsource = "coco"\n'))
    with pytest.raises(RecipeError, match="components is empty"):
        parse(_recipe(tmp_path, 'name = "r"\ncomponents = []\n'))


def test_get_recipe_reraises_the_broken_file_of_that_name(tmp_path, monkeypatch):
    from builders import recipes

    good = recipes.parse(_recipe(tmp_path, 'name = "good"\n[[components]]\nsource = "coco"\n', "good.toml"))
    broken_exc = recipes.RecipeError("recipe bad.toml: broken")
    other_exc = recipes.RecipeError("recipe other.toml: broken")
    monkeypatch.setattr(recipes, "scan_recipes", lambda: ({"good": good},
                                                          {tmp_path / "other.toml": other_exc,
                                                           tmp_path / "bad.toml": broken_exc}))
    with pytest.raises(recipes.RecipeError) as got:
        recipes.get_recipe("bad")
    assert got.value is broken_exc
    with pytest.raises(recipes.RecipeError, match=r"unknown recipe 'nope'; known: good .*2 recipe file"):
        recipes.get_recipe("nope")


# ----------------------------------------------------------------------------------------------- small modules


def test_write_table_casts_a_table_to_the_schema(tmp_path):
    from builders.schemas import write_table

    schema = pa.schema([("id", pa.string()), ("n", pa.int64())])
    write_table(pa.table({"id": ["a"], "n": pa.array([1], pa.int32())}), schema, tmp_path / "t.parquet")
    got = pq.read_table(tmp_path / "t.parquet")
    assert got.schema.field("n").type == pa.int64() and got.to_pylist() == [{"id": "a", "n": 1}]


def test_register_refuses_a_second_reader_with_the_same_name():
    from builders.sources import register
    from builders.sources.base import Source
    from builders.sources.coco import Coco

    class Fake(Source):
        name = Coco.name

    with pytest.raises(RuntimeError, match="two source readers are named 'coco'"):
        register(Fake)
    assert register(Coco) is Coco


def test_lvis_coco_relpath_from_url_file_name_or_neither():
    from builders.sources.lvis import coco_relpath

    assert coco_relpath({"coco_url": "http://images.cocodataset.org/val2017/000000000139.jpg"}) == \
        ("val2017", "000000000139.jpg")
    assert coco_relpath({"file_name": "train2017/000000000009.jpg"}) == ("train2017", "000000000009.jpg")
    assert coco_relpath({"coco_url": "http://x/abc.jpg", "file_name": "abc.jpg"}) is None
    assert coco_relpath({}) is None


# ----------------------------------------------------------------------------------------------- results page


def test_results_fmt_span_and_picture_cap(tmp_path, monkeypatch):
    from viewer import results

    assert results._fmt(None) == "–" and results._fmt({"n": 0}) == "–"
    assert results._fmt({"n": 1, "mean": 41.04, "unit": "percent"}) == "41.0"
    pts = [{"objectness": 3.0, "success": 5.0, "success_std": 0.0, "seeds": 1, "method": "m",
            "pretrain_dataset": d} for d in ("a", "b")]
    svg = results._scatter_svg(pts, float("nan"), "jaccard", "success_rate")
    # All points equal: the span is widened by one each side, so they sit in the middle of the plot.
    assert svg["r"] is None and [t["text"] for t in svg["xticks"]] == ["1.8", "2.4", "3.0", "3.6", "4.2"]
    assert svg["dots"][0]["cx"] == pytest.approx(56 + 0.5 * (780 - 56 - 180))
    for i in range(4):
        Image.new("RGB", (2, 2)).save(tmp_path / f"p{i}.png")
    (tmp_path / "dir.png").mkdir()
    monkeypatch.setattr(results, "MAX_PICTURES", 3)
    assert [p.name for p in results.pictures(tmp_path)] == ["p0.png", "p1.png", "p2.png"]


def test_results_load_without_records_or_without_a_scatter(tmp_path):
    from viewer import results

    Image.new("RGB", (2, 2)).save(tmp_path / "only.png")
    got = results.load(tmp_path)
    assert got["records"] == 0 and got["tables"] == [] and got["scatter"] is None
    assert [p["name"] for p in got["pictures"]] == ["only.png"]
    from evals.results import make_record, write_result

    write_result(tmp_path / "o.json", "objectness",
                 [make_record("objectness", "timm:vit", "jaccard", 40.0, method="slotmim",
                              pretrain_dataset="coco-plus", task="voc2012-val")])
    got = results.load(tmp_path)
    assert got["records"] == 1 and len(got["tables"]) == 1 and got["scatter"] is None
    assert got["tables"][0]["rows"][0]["cells"] == ["40.0"]


# ----------------------------------------------------------------------------------------------- cc12m tars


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


# ----------------------------------------------------------------------------------------------- mp4 boxes


def _box(kind: bytes, payload: bytes = b"") -> bytes:
    return (8 + len(payload)).to_bytes(4, "big") + kind + payload


def _tkhd(track_id: int) -> bytes:
    return _box(b"tkhd", b"\0\0\0\0" + b"\0" * 8 + track_id.to_bytes(4, "big") + b"\0" * 64)


def _ctts(runs: list[tuple[int, int]], claimed: int | None = None) -> bytes:
    body = b"\0\0\0\0" + (claimed if claimed is not None else len(runs)).to_bytes(4, "big")
    body += b"".join(c.to_bytes(4, "big") + o.to_bytes(4, "big", signed=True) for c, o in runs)
    return _box(b"ctts", body)


def _mp4(path: Path, *tracks: bytes, before: bytes = b"") -> Path:
    path.write_bytes(_box(b"ftyp", b"isom\0\0\0\0") + before + _box(b"moov", b"".join(tracks)))
    return path


def _trak(track_id: int, stbl_children: bytes | None) -> bytes:
    mdia = _box(b"mdia", b"" if stbl_children is None else _box(b"minf", _box(b"stbl", stbl_children)))
    return _box(b"trak", _tkhd(track_id) + mdia)


def test_composition_offsets_from_hand_written_boxes(tmp_path):
    from builders.sources.ego4d.mp4 import NotPlainMP4, composition_offsets

    good = _mp4(tmp_path / "good.mp4", _box(b"trak", _box(b"mdia")),  # a trak without tkhd is skipped
                _trak(2, _ctts([(2, 512), (1, -256)])), before=_box(b"free", b"\0" * 4))
    assert composition_offsets(good, 2).tolist() == [512, 512, -256]
    with pytest.raises(NotPlainMP4, match="no track 3"):
        composition_offsets(good, 3)
    assert composition_offsets(_mp4(tmp_path / "noctts.mp4", _trak(1, _box(b"stsz"))), 1).tolist() == []
    with pytest.raises(NotPlainMP4, match="has no sample table"):
        composition_offsets(_mp4(tmp_path / "nostbl.mp4", _trak(1, None)), 1)
    with pytest.raises(NotPlainMP4, match="ctts box too short"):
        composition_offsets(_mp4(tmp_path / "short.mp4", _trak(1, _ctts([(1, 0)], claimed=5))), 1)


@pytest.mark.parametrize("raw", [
    _box(b"ftyp", b"isom") + _box(b"mdat", b"\0" * 32),  # no moov at all
    _box(b"ftyp", b"isom") + (4).to_bytes(4, "big") + b"junk" + b"\0" * 8,  # a box size below its header
    _box(b"ftyp", b"isom") + (10_000).to_bytes(4, "big") + b"moov" + b"\0" * 16,  # moov past the end
])
def test_composition_offsets_refuse_files_without_a_readable_moov(tmp_path, raw):
    from builders.sources.ego4d.mp4 import NotPlainMP4, composition_offsets

    (tmp_path / "v.mp4").write_bytes(raw)
    with pytest.raises(NotPlainMP4, match="no readable moov box"):
        composition_offsets(tmp_path / "v.mp4", 1)


def test_mp4_boxes_stop_at_a_cut_or_undersized_child_box():
    from builders.sources.ego4d.mp4 import _boxes

    ok = _box(b"free", b"ab")
    assert [(k, s, e) for k, s, e in _boxes(memoryview(ok + (1).to_bytes(4, "big") + b"big!"))] == [(b"free", 8, 10)]
    assert list(_boxes(memoryview(ok + (3).to_bytes(4, "big") + b"tiny"))) == [(b"free", 8, 10)]
    assert list(_boxes(memoryview((0).to_bytes(4, "big") + b"rest" + b"xy"))) == [(b"rest", 8, 10)]


# ----------------------------------------------------------------------------------------------- frame tables


def _table(pts, decode_pos=None, dts=None, keys=(0,), origin="container index", end=None):
    from builders.sources.ego4d.frames import FrameTable

    pts = np.array(pts, np.int64)
    decode_pos = np.arange(len(pts)) if decode_pos is None else np.array(decode_pos, np.int64)
    dts = pts.copy() if dts is None else np.array(dts, np.int64)
    keys = np.array(keys, np.int64)
    return FrameTable(Fraction(1, 30), pts, decode_pos, dts, end, keys, pts[keys], origin)


def test_frame_table_keyframe_before_the_first_key_and_unknown_sizes():
    t = _table([0, 1, 2, 3], keys=(2,))
    assert t.keyframe_for(0) == 0 and t.keyframe_for(3) == 0  # key index 0 is the only keyframe
    assert t.truncated(3, 10) is False  # no byte ranges: never truncated
    t = _table([0, 1, 2, 3], keys=(0, 2), end=np.array([10, 20, 30, 40]))
    assert (t.keyframe_for(1), t.keyframe_for(2)) == (0, 1)
    assert t.truncated(3, 35) and not t.truncated(2, 35) and t.truncated(3, None) is False


def test_assemble_drops_discarded_and_duplicate_packets_and_defaults_the_keyframe():
    from builders.sources.ego4d.frames import _assemble

    f = np.array
    assert _assemble(Fraction(1, 30), f([0, 1]), f([0, 1]), f([True, False]), f([True, True]), None, "demux") is None
    # Packets 1 and 2 share pts 10 (a broken muxer): the first is kept. No packet is flagged a keyframe.
    t = _assemble(Fraction(1, 30), f([0, 1, 2, 3]), f([0, 10, 10, 20]), f([False] * 4), f([False] * 4), None, "demux")
    assert t.pts.tolist() == [0, 10, 20] and t.decode_pos.tolist() == [0, 1, 3]
    assert t.key_decode_pos.tolist() == [0] and t.key_pts.tolist() == [0]


def _pkt(pts, dts, size=100, key=False, discard=False, pos=None):
    return SimpleNamespace(pts=pts, dts=dts, size=size, is_keyframe=key, is_discard=discard, pos=pos)


class _Container:
    def __init__(self, packets, fmt="mov,mp4,m4a,3gp,3g2,mj2"):
        self.packets, self.format, self.seeks = packets, SimpleNamespace(name=fmt), []

    def demux(self, stream):
        return iter(self.packets)

    def seek(self, ts, stream=None, backward=True):
        self.seeks.append(ts)


def test_table_from_demux_skips_untimed_packets_and_unknown_positions():
    from builders.sources.ego4d.frames import table_from_demux

    stream = SimpleNamespace(time_base=Fraction(1, 30))
    assert table_from_demux(_Container([_pkt(None, None), _pkt(0, 0, size=0)]), stream) is None
    packets = [_pkt(0, None, key=True, pos=48), _pkt(None, None), _pkt(None, 1, pos=-1), _pkt(2, 2, size=0)]
    t = table_from_demux(_Container(packets), stream)
    assert t.pts.tolist() == [0, 1] and t.dts_by_decode.tolist() == [0, 1] and t.end_by_decode is None
    assert t.origin == "demux" and t.key_pts.tolist() == [0]


def _entries(n, flags=None):
    flags = flags or [1] + [0] * (n - 1)
    return [SimpleNamespace(timestamp=i * 3000, pos=1000 + 100 * i, size=100, flags=flags[i]) for i in range(n)]


def test_table_from_index_falls_back_on_every_disagreement(tmp_path):
    from builders.sources.ego4d.frames import read_frame_table, table_from_index

    plain = _mp4(tmp_path / "plain.mp4", _trak(1, _box(b"stsz")))  # no ctts: pts = dts
    three = _mp4(tmp_path / "three.mp4", _trak(1, _ctts([(3, 0)])))
    stream = SimpleNamespace(time_base=Fraction(1, 90000), id=1, index_entries=_entries(4))
    good = [_pkt(i * 3000, i * 3000, key=(i == 0)) for i in range(4)]
    t = table_from_index(_Container(good), stream, plain)
    assert t.origin == "container index" and t.pts.tolist() == [0, 3000, 6000, 9000]
    assert t.end_by_decode.tolist() == [1100, 1200, 1300, 1400]
    assert table_from_index(_Container(good), stream, three) is None  # 3 offsets for 4 samples
    assert table_from_index(_Container([]), stream, plain) is None  # nothing demuxed: no shift known
    wrong_dts = [_pkt(0, 0, key=True), _pkt(3000, 2999)]
    assert table_from_index(_Container(wrong_dts), stream, plain) is None
    two_shifts = [_pkt(0, 0, key=True), _pkt(3001, 3000)]
    assert table_from_index(_Container(two_shifts), stream, plain) is None
    assert table_from_index(_Container(good), SimpleNamespace(**{**vars(stream), "index_entries": []}), plain) is None
    assert table_from_index(_Container(good, fmt="matroska,webm"), stream, plain) is None
    # 200 samples with a discarded one in the middle (outside the first and last 64): an unusual edit list.
    many = SimpleNamespace(time_base=Fraction(1, 90000), id=1,
                           index_entries=_entries(200, [1] + [0] * 99 + [2] + [0] * 99))
    assert table_from_index(_Container(good), many, plain) is None
    # read_frame_table: no index entries at all -> straight to the demuxer, no seek back.
    box = _Container(good)
    t = read_frame_table(box, SimpleNamespace(**{**vars(stream), "index_entries": []}), plain)
    assert t.origin == "demux" and box.seeks == []
    box = _Container(good)
    t = read_frame_table(box, SimpleNamespace(**{**vars(stream), "id": 9}), plain)  # track 9: not in the file
    assert t.origin == "demux" and box.seeks == [-1]


# ----------------------------------------------------------------------------------------------- decoder


def test_video_stream_skips_cover_art():
    from builders.sources.ego4d.decode import video_stream

    cover, real = SimpleNamespace(disposition=0x400), SimpleNamespace(disposition=0)
    assert video_stream(SimpleNamespace(streams=SimpleNamespace(video=[cover, real]))) is real
    assert video_stream(SimpleNamespace(streams=SimpleNamespace(video=[cover]))) is None


def test_decoder_positions_by_pts_then_dts_with_non_increasing_dts():
    from builders.sources.ego4d.decode import ExtractStats, _Decoder

    # Decode order 0, 2, 1 (a B-frame); the dts column has a repeat (Matroska), so it is looked up by map.
    t = _table([0, 10, 20], decode_pos=[0, 2, 1], dts=[-10, 5, 5])
    d = _Decoder(None, None, t, ExtractStats())
    assert d.pos_of_packet(SimpleNamespace(pts=20, dts=5)) == 1
    assert d.pos_of_packet(SimpleNamespace(pts=None, dts=5)) == 1  # first packet with that dts
    assert d.pos_of_packet(SimpleNamespace(pts=15, dts=-10)) == 0  # unknown pts: by dts
    assert d.pos_of_packet(SimpleNamespace(pts=None, dts=None)) is None
    assert d.pos_of_dts(99) is None
    inc = _Decoder(None, None, _table([0, 10, 20]), ExtractStats())
    assert inc.pos_of_dts(10) == 1 and inc.pos_of_dts(11) is None


def test_ego4d_durations_options_and_folders(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source
    from builders.sources.ego4d import _duration_of

    assert _duration_of({"duration_sec": 0, "video_metadata": {"mp4_duration_sec": float("nan"),
                                                               "video_duration_sec": 12.5}}) == 12.5
    assert _duration_of({"duration_sec": True, "video_metadata": {"num_frames": 300, "fps": 30}}) == 10.0
    assert _duration_of({"video_metadata": {"num_frames": 300, "fps": 0}}) is None
    with pytest.raises(LayoutError, match="unknown option 'interval'"):
        get_source("ego4d", {"interval": 5}).interval_ms
    src = get_source("ego4d")
    with pytest.raises(LayoutError, match="ego4d.json is missing"):
        src.durations(tmp_path)
    (tmp_path / "ego4d.json").write_text(json.dumps({"videos": [
        {"video_uid": "a", "duration_sec": 7.0}, {"video_uid": "a", "duration_sec": 9.0}, "junk", {"video_uid": 3}]}))
    assert get_source("ego4d").durations(tmp_path) == {"a": 7.0}
    folder = tmp_path / "v1" / "full_scale"
    (folder / "d.mp4").mkdir(parents=True)  # a folder named like a video is not one
    (folder / "b.txt").write_text("x")
    (folder / "c.MP4").write_bytes(b"x")
    assert get_source("ego4d").video_files(tmp_path) == {"c": ("v1", "c.MP4")}


# ----------------------------------------------------------------------------------------------- serve store/app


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


def test_app_page_size_results_without_folder_and_hosts(tmp_path, demo_build):
    from starlette.testclient import TestClient

    from viewer.app import HostCheck, _cache_headers, create_app

    c = TestClient(create_app(demo_build.parent))
    page = c.get("/sql", params={"q": "SELECT * FROM range(150) t(id)", "per": "7"})
    assert page.status_code == 200 and "per=100" in page.text and "page=1" in page.text  # 7 is no page size
    got = c.get("/results")
    assert got.status_code == 404 and "--results DIR" in got.text
    Image.new("RGB", (4, 3), (0, 200, 0)).save(tmp_path / "fig.png")
    c = TestClient(create_app(demo_build.parent, tmp_path))
    png = c.get("/results/file/0")  # before the results page listed the pictures
    assert png.status_code == 200 and Image.open(io.BytesIO(png.content)).size == (4, 3)
    assert _cache_headers(SimpleNamespace(sha256=None, ident="x")) == {"Cache-Control": "private, no-cache"}
    assert _cache_headers(SimpleNamespace(sha256="ab", ident="x")) == {"Cache-Control": "private, no-cache"}
    assert _cache_headers(SimpleNamespace(sha256="ab" * 32, ident="x"))["ETag"] == f'"{"ab" * 32}"'
    assert HostCheck.host_of("[::1]:8000") == "[::1]" and HostCheck.host_of("[::1") == "[::1"
    assert HostCheck.host_of("Example.org:80") == "example.org"


# ----------------------------------------------------------------------------------------------- robot sources


def test_kitchen_task_options_are_checked():
    from builders.records import LayoutError
    from builders.sources.kitchen import _config

    with pytest.raises(LayoutError, match="lists no tasks"):
        _config({})
    with pytest.raises(LayoutError, match=r"task entry 'micro_open' needs a name"):
        _config({"tasks": ["micro_open"]})
    with pytest.raises(LayoutError, match="has horizon 281; expected 1..280"):
        _config({"tasks": [{"name": "micro_open", "horizon": 281}]})
    tasks, demos, attempts, seed, _ = _config({"tasks": [{"name": "micro_open", "horizon": 50}], "seed": 3})
    assert [(t.name, t.horizon) for t in tasks] == [("micro_open", 50)] and (demos, attempts, seed) == (25, 100, 3)


def test_metaworld_task_options_are_checked(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source
    from builders.sources.metaworld import MAX_HORIZON

    with pytest.raises(LayoutError, match="lists no tasks"):
        get_source("metaworld", {"tasks": []}).check(tmp_path, ["train"])
    task = {"name": "hammer-v3", "camera": "corner3", "horizon": MAX_HORIZON + 1}
    with pytest.raises(LayoutError, match=f"has horizon {MAX_HORIZON + 1}; expected 1..{MAX_HORIZON}"):
        get_source("metaworld", {"tasks": [task]}).check(tmp_path, ["train"])
    with pytest.raises(LayoutError, match="has action_repeat 0; expected 1 or more"):
        get_source("metaworld", {"tasks": [{**task, "horizon": 50, "action_repeat": 0}]}).check(tmp_path, ["train"])
    get_source("metaworld", {"tasks": [{**task, "horizon": 50}]}).check(tmp_path, ["train"])  # accepted


def test_objects365_version_option_image_folder_and_nested_files(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source

    root = tmp_path / "objects365"
    root.mkdir()
    with pytest.raises(LayoutError, match="option version = 'v3'"):
        get_source("objects365", {"version": "v3"}).version(root, ["train"])
    (root / "zhiyuan_objv2_train.json").write_text("{}")
    with pytest.raises(LayoutError, match=r"image folder .*train is missing"):
        get_source("objects365", {"version": "v2"}).check(root, ["train"])
    (root / "train" / "patch0").mkdir(parents=True)
    for rel in ("patch0/a.jpg", "patch0/notes.txt", "b.JPG", "c.txt"):
        (root / "train" / rel).write_bytes(b"x")
    assert get_source("objects365")._files_on_disk(root / "train") == {"a.jpg": "patch0/a.jpg", "b.JPG": "b.JPG"}


# ----------------------------------------------------------------------------------------------- listings


def test_imagenet_listing_with_dot_slash_lines_skips_nested_and_bare_entries(tmp_path):
    from builders.sources import get_source

    root = tmp_path / "imagenet"
    root.mkdir()
    (root / "files.txt").write_text("./train/n01/a.JPEG\n./train/n01/deep/b.JPEG\n./train/n02\n"
                                    "./train/n02/c.jpg\n./val/n01/v.JPEG\n")
    src = get_source("imagenet", {"listing": "files.txt"})
    src.check(root, ["train"])  # a listing replaces the folder checks
    recs = list(src.records(root, ["train"]))
    assert [(r.id, r.source_path, r.label_index) for r in recs] == [
        ("imagenet/train/a", "imagenet/train/n01/a.JPEG", 0), ("imagenet/train/c", "imagenet/train/n02/c.jpg", 1)]


def test_imagenet_split_without_class_folders_is_a_layout_error(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source

    (tmp_path / "imagenet" / "train").mkdir(parents=True)
    (tmp_path / "imagenet" / "train" / "loose.JPEG").write_bytes(b"x")
    with pytest.raises(LayoutError, match=r"train has no class folders"):
        get_source("imagenet").check(tmp_path / "imagenet", ["train"])


def test_openimages_listing_leaves_out_nested_names(tmp_path):
    from builders.sources import get_source

    root = tmp_path / "openimages"
    root.mkdir()
    (root / "list.txt").write_text("train/0001.jpg\ntrain/sub/0002.jpg\ntrain/0003.jpg\n")
    recs = list(get_source("openimages", {"listing": "list.txt"}).records(root, ["train"]))
    assert [r.id for r in recs] == ["openimages/train/0001", "openimages/train/0003"]


def test_walk_images_skips_undecodable_names_and_other_files(tmp_path, caplog):
    from builders.listing import walk_images

    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "a.jpg").write_bytes(b"x")
    (tmp_path / "d" / "notes.txt").write_bytes(b"x")
    with open(os.path.join(os.fsencode(tmp_path / "d"), b"bad\xff.jpg"), "wb") as f:
        f.write(b"x")
    (tmp_path / "b.PNG").write_bytes(b"x")
    assert list(walk_images(tmp_path)) == ["b.PNG", "d/a.jpg"]


# ----------------------------------------------------------------------------------------------- build driver


def test_recover_swap_finishes_or_undoes_an_interrupted_swap(tmp_path):
    from builders.build import recover_swap, staging_dir

    final = tmp_path / "demo"
    old = tmp_path / ".demo.old-123"
    # Crash after the old build was moved aside, the new one complete in staging: the swap is finished.
    old.mkdir()
    (old / "build.json").write_text("old")
    staging_dir(final).mkdir()
    (staging_dir(final) / "build.json").write_text("new")
    recover_swap(final)
    assert (final / "build.json").read_text() == "new" and not old.exists() and not staging_dir(final).exists()
    # Crash with staging incomplete: the previous build is put back.
    os.rename(final, old)
    staging_dir(final).mkdir()
    recover_swap(final)
    assert (final / "build.json").read_text() == "new" and not old.exists() and staging_dir(final).exists()
    # An old build left beside a finished one is deleted.
    (tmp_path / ".demo.old-7").mkdir()
    recover_swap(final)
    assert not (tmp_path / ".demo.old-7").exists() and (final / "build.json").is_file()


def test_writing_errors_keep_other_os_errors():
    import errno

    from builders.build import BuildError, _writing_errors

    with pytest.raises(BuildError, match=r"cannot write /x/y \(Read-only file system\)"):
        with _writing_errors(Path("/x")):
            raise OSError(errno.EROFS, "Read-only file system", "/x/y")
    with pytest.raises(FileNotFoundError):
        with _writing_errors(Path("/x")):
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", "/x/y")


def test_build_refuses_bad_shard_size_unknown_split_and_an_empty_tree(tmp_path):
    from builders.build import BuildError, BuildOptions, build

    with pytest.raises(BuildError, match=r"--shard-size-mb must be positive and at most 1,000,000 \(1 TB\), got 0"):
        build(BuildOptions("demo", tmp_path, tmp_path / "out", shard_size_mb=0))
    recipe = _recipe(tmp_path, 'name = "tiny"\n[[components]]\nsource = "imagenet"\nsplits = ["test"]\n', "tiny.toml")
    with pytest.raises(BuildError, match=r"source imagenet has no split 'test' \(splits: train, val\)"):
        build(BuildOptions(str(recipe), tmp_path, tmp_path / "out"))
    (tmp_path / "imagenet" / "train" / "n01440764").mkdir(parents=True)  # a class folder with no images
    recipe.write_text('name = "tiny"\n[[components]]\nsource = "imagenet"\nsplits = ["train"]\n')
    with pytest.raises(BuildError, match=f"recipe tiny: no images found under {tmp_path}"):
        build(BuildOptions(str(recipe), tmp_path, tmp_path / "out", workers=1))
    assert not (tmp_path / "out" / "tiny").exists()


# ----------------------------------------------------------------------------------------------- CLI


def test_stats_printer_without_dedup_table_with_near_and_absent_eval_sets(monkeypatch):
    from rich.console import Console

    from builders import cli

    buf = io.StringIO()
    monkeypatch.setattr(cli, "out_console", Console(file=buf, width=200))
    cli._print_dedup_and_leakage({"sources": {"coco": {"offered": 3}},
                                  "dedup": {"near": {"mode": "report", "hash": "phash64", "max_distance": 3,
                                                     "pairs": 4, "cross_source_pairs": 1}},
                                  "leakage": {"checked": True, "hash": "sha256",
                                              "eval_sets": {"voc2012-val": {"present": False}}}})
    text = buf.getvalue()
    assert "removed as duplicates" not in text
    assert "near duplicates (phash64, <= 3 bits): 4 pairs, 1 across sources, 0 removed" in text
    assert "voc2012-val" in text and "not under the data root" in text
    buf.truncate(0)
    cli._print_dedup_and_leakage({"leakage": {}})
    assert "evaluation overlap: not checked" in buf.getvalue() and "near duplicates" not in buf.getvalue()


def test_rich_reporter_done_without_a_phase():
    from builders.cli import RichReporter

    rep = RichReporter()
    rep.done()  # no phase started: nothing to close
    rep.phase("listing", total=None)
    rep.advance(3)
    rep.done()
    t = rep.progress.tasks[rep.task]
    assert (t.completed, t.total) == (3, 3)


def test_query_cli_csv_to_a_file_and_a_table_cut_at_max_rows(demo_build, tmp_path):
    from conftest import run_cli

    out = str(demo_build.parent)
    target = tmp_path / "ids.csv"
    run_cli("query", "SELECT id, source FROM demo ORDER BY id LIMIT 3", "--out", out, "-f", "csv", "-o", str(target))
    lines = target.read_text().splitlines()
    assert lines[0] == "id,source" and len(lines) == 4 and lines[1].split(",")[1] in ("imagenet", "coco")
    proc = run_cli("query", "SELECT id FROM demo ORDER BY id", "--out", out, "--max-rows", "2")
    assert "(360 rows, 2 shown; --max-rows or --format csv for all)" in proc.stderr
    ids = sorted(pq.read_table(demo_build / "catalog.parquet", columns=["id"]).column("id").to_pylist())
    assert ids[0] in proc.stdout and ids[1] in proc.stdout and ids[2] not in proc.stdout


def test_serve_cli_refuses_a_results_path_that_is_not_a_folder(demo_build, tmp_path):
    from conftest import run_cli

    proc = run_cli("serve", "--out", str(demo_build.parent), "--results", str(tmp_path / "none"), check=False)
    assert proc.returncode == 2 and "--results" in proc.stderr and "not a folder" in proc.stderr


# ----------------------------------------------------------------------------------------------- video files


def _remux(src: Path, dest: Path, fmt: str) -> Path:
    """The packets of `src`'s video stream in another container (no re-encoding)."""
    import av

    with av.open(str(src)) as inp, av.open(str(dest), "w", format=fmt) as out:
        stream = inp.streams.video[0]
        target = out.add_stream_from_template(stream)
        for packet in inp.demux(stream):
            if packet.dts is None:
                continue
            packet.stream = target
            out.mux(packet)
    return dest


@pytest.fixture(scope="module")
def small_videos(tmp_path_factory):
    from synthetic_video import VideoSpec, write_audio_only, write_video

    d = tmp_path_factory.mktemp("videos")
    write_video(d / "v.mp4", VideoSpec("v", num_frames=12, gop=4, width=64, height=48, rotation=90))
    _remux(d / "v.mp4", d / "v.mkv", "matroska")
    _remux(d / "v.mp4", d / "v.h264", "h264")
    write_audio_only(d / "audio.mp4", seconds=0.5)
    return d


def test_probe_durations_from_each_place_a_container_keeps_them(small_videos):
    from builders.sources.ego4d.decode import VideoInfo, probe

    mp4 = probe(small_videos / "v.mp4")
    assert isinstance(mp4, VideoInfo) and mp4.duration_s == pytest.approx(0.4) and mp4.fps == 30
    assert probe(small_videos / "v.mkv").duration_s == pytest.approx(0.4, abs=0.05)  # the container's duration
    assert probe(small_videos / "v.h264").duration_s is None  # a raw stream knows no duration
    assert probe(small_videos / "audio.mp4") == Reject("no video stream", str(small_videos / "audio.mp4"))


def test_extract_frames_from_a_raw_stream_and_without_rotation(small_videos):
    from synthetic_video import read_barcode

    from builders.sources.ego4d.decode import ExtractStats, extract_frames

    stats = ExtractStats()
    got = list(extract_frames(small_videos / "v.mp4", [Fraction(0), Fraction(1, 10), Fraction(1, 3)],
                              stats=stats, rotate=False))
    assert [g.frame_index for g in got] == [0, 3, 10] and all(g.rotation == 0 for g in got)
    assert got[0].image.size == (64, 48)  # not turned upright
    assert [read_barcode(np.asarray(g.image)) for g in got] == [0, 3, 10]
    # A raw H.264 stream: its packets carry no timestamps, so there is no frame table: every target rejected.
    raw = list(extract_frames(small_videos / "v.h264", [Fraction(0), Fraction(1, 5)], stats=stats))
    assert [g.reject.reason for g in raw] == ["no video frames"] * 2
    assert stats.table_origin["container index"] == 1
    mkv = list(extract_frames(small_videos / "v.mkv", [Fraction(3, 10), Fraction(1, 15), Fraction(2, 5)],
                              stats=stats))
    assert [g.frame_index for g in mkv] == [2, 9, None] and mkv[2].reject.reason == "past the last frame"
    assert [read_barcode(np.asarray(g.image.rotate(-90, expand=True))) for g in mkv[:2]] == [2, 9]


# ----------------------------------------------------------------------------------------------- small helpers


def test_select_reports_listing_progress_in_blocks_of_4096():
    from builders.sampling import select

    calls = []
    recs = (Record(id=f"x/{i}", source="x", source_split="train", source_path=f"x/{i}.jpg") for i in range(4100))
    ranked, offered = select(recs, 0, 10, on_listed=calls.append)
    assert offered == 4100 and calls == [4096, 4] and len(ranked) == 10


def test_gc_paused_leaves_a_disabled_collector_disabled():
    import gc

    from builders.sampling import gc_paused

    gc.disable()
    try:
        with gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()
    finally:
        gc.enable()
    with gc_paused():
        assert not gc.isenabled()
    assert gc.isenabled()


def test_render_scene_leaves_out_objects_too_small_to_see():
    from builders.sample_data import render_scene

    img, objects = render_scene(np.random.default_rng(0), 12, 12, 3, object_scale=(0.1, 0.12))
    assert img.shape == (12, 12, 3) and objects == []  # every mask under 64 pixels
    img, objects = render_scene(np.random.default_rng(0), 96, 96, 2, object_scale=(0.2, 0.3))
    assert len(objects) == 2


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


# ----------------------------------------------------------------------------------------------- decoder state
# The decoder's bookkeeping against a scripted demuxer/decoder (the same calls PyAV's container and stream
# take): where each seek lands, which frames each packet gives. Real files cannot be made to do these on
# demand (a demuxer landing past the keyframe asked for, a decoder dropping a frame or inventing one).


class _ScriptedVideo:
    """Both the container and the stream. Packet i has pts = dts = 10 i; `frames[i]` overrides what decoding
    packet i outputs (default: its own frame); `starts` lists where successive seeks land (default: the
    keyframe at or before the timestamp)."""

    def __init__(self, n_packets: int, keys=(0, 3), frames=None, starts=None, tail=()):
        self.packets = [SimpleNamespace(pts=10 * i, dts=10 * i, size=100) for i in range(n_packets)] + list(tail)
        self.keys, self.frames, self.starts = keys, frames or {}, list(starts or [])
        self.codec_context = SimpleNamespace(skip_frame="DEFAULT")
        self.seeks: list[int] = []
        self.start = 0

    def seek(self, ts, stream=None, backward=True):
        self.seeks.append(ts)
        self.start = self.starts.pop(0) if self.starts else max(k for k in self.keys if 10 * k <= max(ts, 0))

    def demux(self, stream):
        return (p for p in self.packets[self.start:])

    def decode(self, packet):
        if packet is None or not packet.size:
            return []
        i = packet.pts // 10
        return [SimpleNamespace(pts=p, is_corrupt=False) for p in self.frames.get(i, [10 * i])]


def _decoder(video: _ScriptedVideo, n_frames: int = 6):
    from builders.sources.ego4d.decode import ExtractStats, _Decoder

    return _Decoder(video, video, _table([10 * i for i in range(n_frames)], keys=(0, 3)), ExtractStats())


def test_decoder_retries_seeks_that_land_past_the_keyframe():
    video = _ScriptedVideo(6, starts=[4, 4, 4])  # every attempt lands after keyframe 3: decoding starts at 4
    d = _decoder(video)
    assert d.frame(4).pts == 40 and d.stats.seeks == 3 and len(video.seeks) == 3
    video = _ScriptedVideo(6, starts=[4, 1])  # the second attempt lands early: no bias is learned from it
    d = _decoder(video)
    assert d.frame(4).pts == 40 and d.stats.seeks == 2 and d.stats.seeks_landed_early == 1 and d.seek_bias == 0
    assert d.stats.frames_decoded == 4  # packets 1..4


def test_decoder_rejects_frames_it_never_gets():
    from builders.sources.ego4d.decode import Reject

    # Packet 2 outputs nothing (and packet 1 a frame without a pts, which is ignored): frame 2 was skipped.
    d = _decoder(_ScriptedVideo(6, frames={1: [None, 10], 2: []}))
    got = d.frame(2)
    assert got == Reject("undecodable frame", "frame 2 (pts 20) was not produced by the decoder")
    # The file holds 5 of the table's 6 packets, then a flush packet: decoding ends before frame 5.
    d = _decoder(_ScriptedVideo(5, tail=[SimpleNamespace(pts=None, dts=None, size=0)]))
    assert d.frame(5) == Reject("undecodable frame", "decoding ended before frame 5 (pts 50)")
    assert d.eof and d.stats.packets_sent == 2  # packets 3 and 4, after the seek to keyframe 3
    # Seeks to keyframe 3 find no packet (the file ends before it): the last attempt goes back to the start,
    # decodes what there is, and ends before frame 4.
    d = _decoder(_ScriptedVideo(3))
    assert d.frame(4) == Reject("undecodable frame", "decoding ended before frame 4 (pts 40)")
    assert (d.stats.seeks, d.stats.seeks_landed_early, d.stats.packets_sent) == (3, 1, 3)


def test_decoder_raises_table_mismatch_for_a_frame_the_table_lacks():
    from builders.sources.ego4d.decode import TableMismatch

    d = _decoder(_ScriptedVideo(6, frames={1: [15]}))
    with pytest.raises(TableMismatch, match="pts 15 that the table does not list"):
        d.frame(1)


def test_engines_map_no_tasks_to_nothing_without_starting_workers():
    from builders.runner import ProcessEngine, RayEngine

    calls = []
    assert list(ProcessEngine(2).map(calls.append, [], on_progress=calls.append)) == []
    assert list(RayEngine().map(calls.append, [], on_progress=calls.append)) == []  # ray is not even imported
    assert calls == []


def test_coco_json_stream_empty_object_not_an_object_and_bad_annotations(tmp_path):
    from builders.records import LayoutError
    from builders.sources._cocoformat import iter_top_level, read_images_and_counts

    (tmp_path / "empty.json").write_text("  {  }\n")
    assert list(iter_top_level(tmp_path / "empty.json", {"images"})) == []
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(LayoutError, match=r"not a valid COCO-format JSON file \(expected '\{' at character 0\)"):
        list(iter_top_level(tmp_path / "list.json", {"images"}))
    (tmp_path / "ann.json").write_text(json.dumps({"images": [{"id": 1, "file_name": "a.jpg"}],
                                                   "annotations": [{"image_id": 1}, 7]}))
    with pytest.raises(LayoutError, match=r"annotations\[1\].*an object"):
        read_images_and_counts(tmp_path / "ann.json", ("file_name",))


def test_merge_components_without_same_file_keeps_shared_paths_and_drops_repeated_ids():
    from builders.plan import Plan, merge_components
    from builders.sampling import order_by_rank

    a = [Record(id="coco/1", source="coco", source_split="train", source_path="coco/1.jpg"),
         Record(id="coco/2", source="coco", source_split="train", source_path="coco/2.jpg")]
    b = [Record(id="coco/2", source="coco", source_split="train", source_path="coco/2.jpg"),
         Record(id="lvis/9", source="lvis", source_split="train", source_path="coco/1.jpg")]
    chosen = [order_by_rank(np.array([5, 1], np.uint64), a), order_by_rank(np.array([1, 3], np.uint64), b)]
    merged, removed = merge_components(chosen, same_file=False)
    assert [r.id for r in merged.records] == ["coco/2", "lvis/9", "coco/1"] and removed == []
    merged, removed = merge_components(chosen, same_file=True)
    assert [r.id for r in merged.records] == ["coco/2", "coco/1"]
    assert [(rank, row["id"], row["duplicate_of"]) for rank, row in removed] == [(3, "lvis/9", "coco/1")]
    plan = Plan("r", Path("."), {}, list(merged.records), offered={"coco": 2}, selected={"coco": 2})
    assert plan.source_counts() == {"coco": {"offered": 2, "selected": 2, "planned": 2,
                                             "removed_as_duplicate_of": {}}}  # no shard results: no kept/rejected


def test_tar_members_reads_pre_posix_v7_headers(tmp_path):
    _tar(tmp_path / "v7.tar", {"000000001.jpg": b"old-style"}, tarfile.USTAR_FORMAT)
    raw = bytearray((tmp_path / "v7.tar").read_bytes())
    raw[257:265] = b"\0" * 8  # no "ustar" magic: a V7 header (no prefix field)
    raw[345:500] = b"junk-prefix".ljust(155, b"\0")  # would be a prefix in ustar; V7 ignores it
    raw[148:156] = b" " * 8
    raw[148:156] = f"{sum(raw[:512]):06o}\0 ".encode()
    (tmp_path / "v7.tar").write_bytes(bytes(raw))
    assert _read_members(tmp_path / "v7.tar") == {"000000001.jpg": b"old-style"}


def test_decoder_drain_that_yields_nothing_ends_the_video():
    from builders.sources.ego4d.decode import Reject

    # Packet 2's frame never comes out, not even when the decoder is drained (drain: a seek follows).
    d = _decoder(_ScriptedVideo(6, frames={2: []}))
    assert d.frame(2, drain=True) == Reject("undecodable frame", "decoding ended before frame 2 (pts 20)")
    assert d.eof and d.stats.packets_sent == 3


def test_lvis_image_without_a_coco_path_is_a_layout_error(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source

    root = tmp_path / "lvis"
    root.mkdir()
    (root / "lvis_v1_train.json").write_text(json.dumps({
        "images": [{"id": 1, "coco_url": "http://images.cocodataset.org/train2017/000000000001.jpg"},
                   {"id": 2, "coco_url": "http://example.org/pictures/2.jpg"}], "annotations": []}))
    with pytest.raises(LayoutError, match=r"image 2 has no coco_url into train2017/val2017 "
                                          r"\('http://example.org/pictures/2.jpg'\)"):
        list(get_source("lvis").records(root, ["train"]))


def test_build_refuses_when_decontamination_removes_every_image(tmp_path):
    from builders.build import BuildError, BuildOptions, build
    from builders.sample_data import render_scene

    rng = np.random.default_rng(0)
    for split, n in (("train", 1), ("val", 3)):
        (tmp_path / "imagenet" / split / "n01440764").mkdir(parents=True)
        for i in range(n):
            Image.fromarray(render_scene(rng, 48, 40, 1)[0]).save(
                tmp_path / "imagenet" / split / "n01440764" / f"{split}_{i}.JPEG", quality=85)
    recipe = _recipe(tmp_path, 'name = "valonly"\n[[components]]\nsource = "imagenet"\nsplits = ["val"]\n')
    # Every image of imagenet/val is an image of the imagenet-val evaluation set: decontaminating drops all.
    with pytest.raises(BuildError, match="recipe valonly: every image was removed as a duplicate or evaluation"):
        build(BuildOptions(str(recipe), tmp_path, tmp_path / "out", workers=1, decontaminate=True))
    assert not (tmp_path / "out" / "valonly" / "build.json").exists()


# ----------------------------------------------------------------------------------------------- robot episodes


def test_metaworld_expert_failure_and_a_replay_that_diverges(tmp_path):
    from test_metaworld import ACTION_REPEAT, TASK

    from builders.records import LayoutError
    from builders.sources import get_source

    with pytest.raises(LayoutError, match=rf"the {TASK} expert succeeded .* in only 0 of 1 episodes within 1 steps"):
        list(get_source("metaworld", {"tasks": [{"name": TASK, "camera": "corner", "horizon": 1}],
                                      "max_attempts": 1, "demos_per_task": 1}).records(tmp_path, ["train"]))
    opts = {"tasks": [{"name": TASK, "camera": "corner", "horizon": 100, "action_repeat": ACTION_REPEAT}],
            "demos_per_task": 1, "max_attempts": 20, "width": 32, "height": 24, "resize": 32, "shadows": False,
            "reflections": False, "multisamples": 0}
    src = get_source("metaworld", opts)
    recs = list(src.records(tmp_path, ["train"]))
    picked = [recs[0], recs[2], recs[3]]  # frame 1 is not asked for: replayed, not rendered
    picked[1].meta["action"] = [a + 0.5 for a in picked[1].meta["action"]]  # not what the expert does there
    got = list(src.load(tmp_path, picked))
    assert [(r.frame_index, getattr(p, "reason", "image")) for r, p in got] == [
        (0, "image"), (2, "replay diverged"), (3, "replay diverged")]
    assert got[0][1].size[0] > 0 and f"{picked[1].id}: expert action" in got[1][1].detail


def test_kitchen_expert_failure_and_a_replay_that_diverges(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source

    with pytest.raises(LayoutError, match="the light_on demonstrator succeeded in only 0 of 1 episodes, 1 are needed"):
        list(get_source("kitchen", {"tasks": [{"name": "light_on", "horizon": 1}], "demos_per_task": 1,
                                    "max_attempts": 1}).records(tmp_path, ["train"]))
    opts = {"tasks": [{"name": "light_on", "horizon": 50}], "demos_per_task": 1, "max_attempts": 3,
            "width": 32, "height": 32, "resize": 32, "shadows": False, "reflections": False, "multisamples": 0}
    src = get_source("kitchen", opts)
    recs = list(src.records(tmp_path, ["train"]))
    picked = [recs[0], recs[2], recs[3]]
    picked[1].meta["action"] = [0.0] * len(picked[1].meta["action"])
    got = list(src.load(tmp_path, picked))
    assert [(r.frame_index, getattr(p, "reason", "image")) for r, p in got] == [
        (0, "image"), (2, "replay diverged"), (3, "replay diverged")]
    assert "!= recorded [0.0" in got[1][1].detail


def test_content_check_names_the_sources_it_cannot_hash(tmp_path):
    from builders.content import DedupConfig, check
    from builders.plan import Plan
    from builders.sources import get_source

    folder = tmp_path / "imagenet" / "train" / "n01440764"
    folder.mkdir(parents=True)
    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (9, 9, 9)).save(buf, "JPEG")
    for name in ("a.JPEG", "b.JPEG"):
        (folder / name).write_bytes(buf.getvalue())
    recs = [Record(id=f"imagenet/train/{n}", source="imagenet", source_split="train",
                   source_path=f"imagenet/train/n01440764/{n}.JPEG") for n in "ab"]
    plan = Plan("r", tmp_path, {"imagenet": get_source("imagenet"), "kitchen": get_source("kitchen")}, recs)
    info = check(plan, DedupConfig(exact="bytes"), out_dir=tmp_path / "out", eval_cache=None, check_leakage=False,
                 decontaminate=False, workers=1)
    assert info["dedup"]["not_hashed"] == ["kitchen"]  # rendered frames have no file bytes to hash
    assert info["dedup"]["exact"]["same_source_pairs_kept"] == 1 and len(plan.records) == 2


def test_extract_frames_replaces_a_wrong_index_table_by_the_demuxed_one(small_videos, monkeypatch):
    import dataclasses

    from synthetic_video import read_barcode

    from builders.sources.ego4d import decode

    real = decode.read_frame_table

    def shifted(container, stream, path, source="auto"):  # an index whose pts are all one tick late
        t = real(container, stream, path, source)
        return dataclasses.replace(t, pts=t.pts + 1, key_pts=t.key_pts + 1)

    monkeypatch.setattr(decode, "read_frame_table", shifted)
    stats = decode.ExtractStats()
    got = list(decode.extract_frames(small_videos / "v.mp4", [Fraction(0), Fraction(1, 5)], stats=stats))
    assert stats.table_mismatches == 1 and stats.table_origin == {"container index": 1, "demux": 1}
    assert [g.frame_index for g in got] == [0, 6]
    assert [read_barcode(np.asarray(g.image.rotate(-90, expand=True))) for g in got] == [0, 6]
    monkeypatch.setattr(decode, "table_from_demux", lambda container, stream: None)
    got = list(decode.extract_frames(small_videos / "v.mp4", [Fraction(0), Fraction(1, 5)]))
    assert [g.reject for g in got] == [Reject("unreadable video", str(small_videos / "v.mp4"))] * 2


def test_write_sample_tree_fills_an_existing_empty_folder(tmp_path, monkeypatch):
    from builders import sample_data

    def fake_writer(name):  # the generators themselves are tested by the demo build; this is the wrapper
        def write(root, rng, **progress):
            (root / name).mkdir()
            (root / name / "one.jpg").write_bytes(b"x")
            return 1
        return write

    for name in ("imagenet", "coco", "voc"):
        monkeypatch.setattr(sample_data, f"write_{name}", fake_writer(name))
    root = tmp_path / "sample"
    root.mkdir()
    assert sample_data.write_sample_tree(root) == {"imagenet": 1, "coco": 1, "voc": 1}
    assert sorted(p.name for p in root.iterdir()) == ["SAMPLE.json", "coco", "imagenet", "voc"]
    assert json.loads((root / "SAMPLE.json").read_text())["images"] == {"imagenet": 1, "coco": 1, "voc": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sample"]  # no temporary folder left
    with pytest.raises(FileExistsError, match="exists and is not empty"):
        sample_data.write_sample_tree(root)
