"""builders.sources.ego4d.decode: the decoder's seeks, drains and frame bookkeeping, probing and frame extraction
on small real videos."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from builders.records import Reject
from tests.helpers.frame_tables import frame_table as _table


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
    from tests.helpers.synthetic_video import VideoSpec, write_audio_only, write_video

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
    from builders.sources.ego4d.decode import ExtractStats, extract_frames
    from tests.helpers.synthetic_video import read_barcode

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


def test_decoder_drain_that_yields_nothing_ends_the_video():
    from builders.sources.ego4d.decode import Reject

    # Packet 2's frame never comes out, not even when the decoder is drained (drain: a seek follows).
    d = _decoder(_ScriptedVideo(6, frames={2: []}))
    assert d.frame(2, drain=True) == Reject("undecodable frame", "decoding ended before frame 2 (pts 20)")
    assert d.eof and d.stats.packets_sent == 3


def test_extract_frames_replaces_a_wrong_index_table_by_the_demuxed_one(small_videos, monkeypatch):
    import dataclasses

    from builders.sources.ego4d import decode
    from tests.helpers.synthetic_video import read_barcode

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
