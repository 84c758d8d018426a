"""builders.sources.ego4d.mp4: the MP4 box reader (composition offsets, 64-bit and size-0 boxes, cut files)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.mp4_boxes import box as _box
from tests.helpers.mp4_boxes import ctts as _ctts
from tests.helpers.mp4_boxes import mp4 as _mp4
from tests.helpers.mp4_boxes import parse_boxes, write_boxes
from tests.helpers.mp4_boxes import trak as _trak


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


def _shift_ctts(boxes: list, by: int) -> list:
    """Version-1 ctts with every offset lowered by `by` (negative offsets, as FFmpeg reads them signed)."""
    out = []
    for kind, body in boxes:
        if isinstance(body, list):
            out.append((kind, _shift_ctts(body, by)))
        elif kind == b"ctts":
            (entries,) = struct.unpack_from(">I", body, 4)
            runs = np.frombuffer(body, ">i4", entries * 2, 8).reshape(-1, 2).copy()
            runs[:, 1] -= by
            out.append((kind, b"\x01\0\0\0" + struct.pack(">I", entries) + runs.astype(">i4").tobytes()))
        else:
            out.append((kind, body))
    return out


@pytest.fixture(scope="module")
def bframe_video(tmp_path_factory) -> Path:
    pytest.importorskip("av")
    from tests.helpers.synthetic_video import VideoSpec, write_video

    path = tmp_path_factory.mktemp("mp4") / "b.mp4"
    write_video(path, VideoSpec("b", num_frames=40, gop=10, bframes=2, width=64, height=48))
    return path


def test_mp4_64bit_and_size0_boxes_and_signed_offsets(bframe_video, tmp_path):
    import av

    from builders.sources.ego4d.mp4 import NotPlainMP4, composition_offsets
    with av.open(str(bframe_video)) as c:
        track = c.streams.video[0].id
    reference = composition_offsets(bframe_video, track)
    assert len(reference) == 40 and len(set(reference.tolist())) > 1  # B-frames: offsets vary
    boxes = parse_boxes(bframe_video.read_bytes())
    moov = [b for b in boxes if b[0] == b"moov"]
    others = [b for b in boxes if b[0] not in (b"moov", b"mdat")]
    variants = {
        "64-bit sizes everywhere": write_boxes(others + moov, large=True, zero_last=False),
        "size 0: moov last in the file, and every container's last child": write_boxes(others + moov, False, True),
    }
    for what, data in variants.items():
        (tmp_path / "v.mp4").write_bytes(data)
        assert composition_offsets(tmp_path / "v.mp4", track).tolist() == reference.tolist(), what
    (tmp_path / "neg.mp4").write_bytes(write_boxes(others + _shift_ctts(moov, 5000), large=False, zero_last=False))
    shifted = composition_offsets(tmp_path / "neg.mp4", track)
    assert shifted.tolist() == (reference - 5000).tolist() and shifted.min() < 0
    fragmented = others + [(b"moof", b"\0" * 8)] + moov
    (tmp_path / "frag.mp4").write_bytes(write_boxes(fragmented, large=False, zero_last=False))
    with pytest.raises(NotPlainMP4, match="no readable moov"):
        composition_offsets(tmp_path / "frag.mp4", track)
    with pytest.raises(NotPlainMP4, match="no track 99"):
        composition_offsets(bframe_video, 99)
