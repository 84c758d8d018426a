"""builders.sources.ego4d.frames: frame tables from the container index or the demuxed packets, and their fallbacks."""

from __future__ import annotations

from fractions import Fraction
from types import SimpleNamespace

import numpy as np

from tests.helpers.frame_tables import frame_table as _table
from tests.helpers.mp4_boxes import box as _box
from tests.helpers.mp4_boxes import ctts as _ctts
from tests.helpers.mp4_boxes import mp4 as _mp4
from tests.helpers.mp4_boxes import trak as _trak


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
