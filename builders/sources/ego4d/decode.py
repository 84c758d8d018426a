"""Frames of a video at chosen times, decoding only what those times need (PyAV / FFmpeg).

The rule. For a target time t (seconds since the video stream's first frame) the frame taken is the
first frame, in presentation order, whose presentation time is >= t. Its `frame_index` is its position
in presentation order (0 = first frame) and its `frame_time_s` is its exact presentation time (pts x
time base, minus the first frame's), read from the decoded frame itself; so variable frame rate needs
no special case.

How it stays cheap (a 30 fps video sampled at 0.2 fps keeps 1 frame in 150):

1. The frame table (`frames.py`), built without decoding.
2. For each target frame j, the keyframe to start from is the last keyframe (in decode order) whose
   pts is <= pts_j: decoding from it reaches j with every reference present, open GOPs included.
3. Targets are visited in time order. For each, either decode forward from where the decoder is, or
   seek to j's keyframe, whichever decodes fewer frames: seek exactly when that keyframe lies beyond
   the next packet. Two refinements cut the frames decoded further: when the next target will be
   reached by a seek anyway, the decoder is drained as soon as j's packet is in (no B-frame reorder
   delay: a target on a keyframe costs one decoded frame), and packets more than REORDER_GUARD
   positions before j's have their non-reference frames skipped (`skip_frame = NONREF`): nothing
   needs them. `ExtractStats` counts packets sent and frames actually decoded.

Bad input never raises: a missing or unreadable file, a file without a video stream, a target past the
last frame, a target whose bytes are cut off (truncated file) and a frame the decoder cannot produce
each give a `Reject` for that target; every frame that does decode is still returned.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
from PIL import Image

from ...records import Reject
from .frames import FrameTable, read_frame_table, table_from_demux

# Packets more than this many decode positions before the target's may have their non-reference frames
# skipped: nothing references them, and a frame decoded that early is shown before the target (H.264
# reorders at most 16 frames), so it can be neither the target nor a later one.
REORDER_GUARD = 16


def _av_errors() -> tuple[type[BaseException], ...]:
    """What PyAV and the OS raise on bad media: FFmpeg's errors (InvalidDataError, ...) and OSError."""
    import av
    return (av.FFmpegError, OSError)


@dataclass
class ExtractStats:
    """What extraction cost; summed over videos."""

    videos: int = 0
    targets: int = 0
    frames_kept: int = 0
    packets_sent: int = 0  # packets sent to the decoder
    frames_decoded: int = 0  # of those, decoded (the rest: non-reference frames the decoder skipped)
    seeks: int = 0
    seeks_landed_early: int = 0  # the demuxer put us on an earlier keyframe than asked (costs frames)
    decode_errors: int = 0
    table_mismatches: int = 0  # container-index tables replaced by a demuxed one mid-video
    table_origin: Counter = field(default_factory=Counter)
    table_s: float = 0.0
    total_s: float = 0.0

    @property
    def decoded_per_kept(self) -> float:
        return self.frames_decoded / self.frames_kept if self.frames_kept else float("nan")


@dataclass(frozen=True)
class TakenFrame:
    target_s: Fraction
    image: Image.Image | None = None  # upright (rotation metadata applied), RGB
    frame_index: int | None = None
    frame_time_s: float | None = None
    pts: int | None = None
    time_base: Fraction | None = None
    rotation: int = 0  # degrees counter-clockwise that were applied
    reject: Reject | None = None


def video_stream(container):
    for stream in container.streams.video:
        if not stream.disposition & 0x400:  # AV_DISPOSITION_ATTACHED_PIC: cover art, not video
            return stream
    return None


def upright(image: Image.Image, rotation: float) -> tuple[Image.Image, int]:
    """Apply the display matrix's rotation (degrees counter-clockwise, as FFmpeg reports it), to the
    nearest quarter turn, as players and `ffmpeg -autorotate` do."""
    quarter = round(rotation / 90) % 4
    if quarter == 0:
        return image, 0
    op = {1: Image.Transpose.ROTATE_90, 2: Image.Transpose.ROTATE_180, 3: Image.Transpose.ROTATE_270}[quarter]
    return image.transpose(op), quarter * 90


class TableMismatch(Exception):
    """The decoder produced a frame the frame table does not know: the table is wrong."""


class _Decoder:
    """Decoder state for one stream: where it is, and the frames it has output but not handed over."""

    def __init__(self, container, stream, table: FrameTable, stats: ExtractStats):
        self.container, self.stream, self.table, self.stats = container, stream, table, stats
        self.errors = _av_errors()
        dts = table.dts_by_decode
        self._dts_increasing = bool(len(dts) < 2 or np.all(np.diff(dts) > 0))
        self._pos_of_dts: dict[int, int] | None = None
        first = int(table.decode_pos[0])
        # FFmpeg's mov seek treats the timestamp as a pts and shifts it onto the dts axis; this bias
        # makes `dts of keyframe + bias` land on that keyframe. Learned from the first sample.
        self.seek_bias = int(table.pts[0]) - int(table.dts_by_decode[first]) if first == 0 else 0
        self.packets = None  # packet iterator; None until the first seek (building the table read some)
        self.pending = None  # first packet after a seek, not yet decoded
        self.next_pos = 0  # decode position of the next packet the iterator will give
        self.buffer: deque = deque()  # decoded frames with pts >= the current target, in pts order
        self.last_out_pts: int | None = None
        self.eof = False
        self.last_error = ""
        # pts intervals [lo, hi) known to be damaged: a packet of that GOP failed to decode, or the
        # decoder flagged a frame as corrupt (everything after it in the GOP may reference it). The
        # decoder does not always say so on the frames themselves: after a seek to a broken keyframe
        # it outputs the rest of the GOP built on garbage, unflagged.
        self.damaged: list[tuple[float, float]] = []
        self.start_key_pts: float = -math.inf  # pts of the keyframe decoding started from
        self.skip_before = -1  # decode position below which non-reference frames are skipped
        self.skipping = False
        self.sent_skippable: set[int] = set()

    def pos_of_packet(self, packet) -> int | None:
        """Decode position of a packet: by its pts (always set, unique per shown frame; Matroska leaves
        some dts unset), else by its dts (edit-list-discarded packets)."""
        if packet.pts is not None:
            i = int(np.searchsorted(self.table.pts, packet.pts))
            if i < len(self.table.pts) and self.table.pts[i] == packet.pts:
                return int(self.table.decode_pos[i])
        return self.pos_of_dts(packet.dts)

    def pos_of_dts(self, dts: int | None) -> int | None:
        """Decode position of the packet with this dts."""
        if dts is None:
            return None
        table = self.table.dts_by_decode
        if self._dts_increasing:
            i = int(np.searchsorted(table, dts))
            return i if i < len(table) and table[i] == dts else None
        if self._pos_of_dts is None:
            self._pos_of_dts = {}
            for i, d in enumerate(table.tolist()):
                self._pos_of_dts.setdefault(d, i)
        return self._pos_of_dts.get(dts)

    def _known(self, pts: int) -> bool:
        i = int(np.searchsorted(self.table.pts, pts))
        return i < len(self.table.pts) and self.table.pts[i] == pts

    def _seek_to(self, key: int) -> None:
        t = self.table
        want = int(t.key_decode_pos[key])
        want_dts = int(t.dts_by_decode[want])
        attempts = [want_dts + self.seek_bias, want_dts, int(t.dts_by_decode.min()) - 1]
        for attempt, ts in enumerate(attempts):
            self.container.seek(ts, stream=self.stream, backward=True)  # also flushes the decoder
            self.stats.seeks += 1
            if self.packets is not None:
                self.packets.close()
            self.packets = self.container.demux(self.stream)
            first = next(self.packets, None)
            landed = self.pos_of_packet(first) if first is not None and first.size else None
            if landed is not None and landed <= want:
                break
        self.buffer.clear()
        self.sent_skippable.clear()
        self.last_out_pts = None
        self.start_key_pts = int(t.key_pts[key])
        self.eof = first is None or not first.size
        self.pending = first if not self.eof else None
        self.next_pos = landed if landed is not None else want
        if landed is not None and landed < want:
            self.stats.seeks_landed_early += 1
            if attempt == 0:
                self.seek_bias += want_dts - int(t.dts_by_decode[landed])  # learn for the next seek

    def _decode_next(self) -> bool:
        """Send one packet (or the final flush) to the decoder; False when nothing is left."""
        if self.eof:
            return False
        if self.pending is not None:
            packet, self.pending = self.pending, None
        else:
            packet = next(self.packets, None)
        if packet is None:
            self.eof = True
            return False
        if packet.size:
            self.stats.packets_sent += 1
            pos = self.pos_of_packet(packet)
            pos = pos if pos is not None else self.next_pos
            self.next_pos = pos + 1
            skip = pos < self.skip_before
            if skip != self.skipping:
                self.stream.codec_context.skip_frame = "NONREF" if skip else "DEFAULT"
                self.skipping = skip
            if skip:
                self.sent_skippable.add(pos)  # counted as decoded only if a frame comes out of it
            else:
                self.stats.frames_decoded += 1
        try:
            frames = self.stream.decode(packet)
        except self.errors as exc:  # keep going, the frame is lost
            self.stats.decode_errors += 1
            self.last_error = str(exc)[:200]
            self._damage_gop(self.next_pos - 1)
            frames = []
        self._take(frames)
        return True

    def _take(self, frames) -> None:
        for frame in frames:
            if frame.pts is None:
                continue
            if self.sent_skippable:
                i = int(np.searchsorted(self.table.pts, frame.pts))
                if i < len(self.table.pts) and int(self.table.decode_pos[i]) in self.sent_skippable:
                    self.sent_skippable.discard(int(self.table.decode_pos[i]))
                    self.stats.frames_decoded += 1  # a reference frame: decoded despite skip_frame
            if frame.is_corrupt and frame.pts >= self.start_key_pts:
                # (leading frames of an open GOP, before the keyframe we started at, are expected to be
                # broken after a seek and say nothing about the file)
                k = int(np.searchsorted(self.table.key_pts, frame.pts, side="right"))
                self.damaged.append((frame.pts, self.table.key_pts[k] if k < len(self.table.key_pts) else math.inf))
                self.last_error = self.last_error or f"frame at pts {frame.pts} decoded with errors"
            if self.table.origin != "demux" and not self._known(frame.pts):
                raise TableMismatch(f"decoded a frame with pts {frame.pts} that the table does not list")
            self.last_out_pts = frame.pts
            self.buffer.append(frame)

    def _damage_gop(self, decode_pos: int) -> None:
        keys = self.table.key_decode_pos
        k = int(np.searchsorted(keys, decode_pos, side="right")) - 1
        lo = self.table.key_pts[k] if k >= 0 else -math.inf
        hi = self.table.key_pts[k + 1] if k + 1 < len(keys) else math.inf
        self.damaged.append((lo, hi))

    def _damaged(self, j: int, pts: int) -> Reject | None:
        if any(lo <= pts < hi for lo, hi in self.damaged):
            return Reject("undecodable frame", f"frame {j} is in a GOP that did not decode cleanly: {self.last_error}")
        return None

    def _drain(self) -> None:
        """Make the decoder output every frame it holds (no more packets until the next seek). Saves
        the reorder delay (the B-frame packets a decoder needs before it outputs a frame) when the
        next target is reached by seeking anyway."""
        try:
            frames = self.stream.decode(None)
        except self.errors as exc:
            self.stats.decode_errors += 1
            self.last_error = str(exc)[:200]
            frames = []
        self.eof = True
        self._take(frames)

    def frame(self, j: int, drain: bool = False):
        """The decoded frame with index j, or a Reject. drain: the caller will seek after this frame
        (or needs no more from this video), so the decoder may be drained as soon as j's packet is in."""
        t = self.table
        want = int(t.pts[j])
        known_bad = self._damaged(j, want)
        if known_bad:
            return known_bad
        while self.buffer and self.buffer[0].pts < want:
            self.buffer.popleft()
        self.skip_before = int(t.decode_pos[j]) - REORDER_GUARD
        if not (self.buffer and self.buffer[0].pts == want):
            key = t.keyframe_for(j)
            behind = self.last_out_pts is not None and self.last_out_pts >= want
            if self.packets is None or behind or self.eof or int(t.key_decode_pos[key]) > self.next_pos:
                self._seek_to(key)
        while True:
            while self.buffer and self.buffer[0].pts < want:
                self.buffer.popleft()
            if self.buffer:
                frame = self.buffer[0]
                if frame.pts == want:
                    if frame.is_corrupt:
                        return Reject("undecodable frame", f"frame {j} decoded with errors")
                    return self._damaged(j, want) or frame
                return Reject("undecodable frame", f"frame {j} (pts {want}) was not produced by the decoder"
                              + (f": {self.last_error}" if self.last_error else ""))
            if drain and not self.eof and self.next_pos > int(t.decode_pos[j]):
                self._drain()
                continue
            if not self._decode_next():
                return Reject("undecodable frame", f"decoding ended before frame {j} (pts {want})"
                              + (f": {self.last_error}" if self.last_error else ""))


def _seeks_after(table: FrameTable, j: int, later: Sequence[Fraction], file_size: int) -> bool:
    """True when no later target is reached by decoding forward from frame j's packet: the next
    distinct target frame's keyframe comes after it (or there is none)."""
    for t in later:
        j2 = table.frame_at(t)
        if j2 is None or table.truncated(j2, file_size):
            continue  # these are rejected without decoding
        if j2 != j:
            return int(table.key_decode_pos[table.keyframe_for(j2)]) > int(table.decode_pos[j]) + 1
    return True


def extract_frames(path: Path, targets_s: Sequence[Fraction], *, stats: ExtractStats | None = None,
                   table_source: str = "auto", threads: int = 1, rotate: bool = True) -> Iterator[TakenFrame]:
    """One TakenFrame per target, in increasing target order (targets are sorted and deduplicated
    first). threads=1: builds run one worker process per core, which beats threads inside a decoder
    (frame threads also add latency after every seek)."""
    import av

    stats = stats if stats is not None else ExtractStats()
    targets = sorted({Fraction(t) for t in targets_s})
    stats.targets += len(targets)
    start = time.perf_counter()
    path = Path(path)

    def all_rejected(reason: str, detail: str) -> Iterator[TakenFrame]:
        for t in targets:
            yield TakenFrame(t, reject=Reject(reason, detail))

    try:
        container = av.open(str(path), metadata_errors="ignore")
    except FileNotFoundError:
        yield from all_rejected("missing file", str(path))
        return
    except _av_errors() as exc:
        yield from all_rejected("unreadable video", f"{path}: {str(exc)[:200]}")
        return
    stats.videos += 1
    try:
        stream = video_stream(container)
        if stream is None:
            yield from all_rejected("no video stream", str(path))
            return
        if stream.codec_context is None:  # a damaged sample description: FFmpeg knows no decoder for it
            yield from all_rejected("unreadable video", f"{path}: the video stream names no codec FFmpeg can decode")
            return
        stream.codec_context.thread_count = threads
        t0 = time.perf_counter()
        try:
            table = read_frame_table(container, stream, path, table_source)
        except _av_errors() as exc:
            yield from all_rejected("unreadable video", f"{path}: {str(exc)[:200]}")
            return
        stats.table_s += time.perf_counter() - t0
        if table is None:
            yield from all_rejected("no video frames", f"{path}: the video stream has no packets")
            return
        stats.table_origin[table.origin] += 1
        file_size = path.stat().st_size
        decoder = _Decoder(container, stream, table, stats)
        i = 0
        while i < len(targets):
            t = targets[i]
            j = table.frame_at(t)
            if j is not None and not table.truncated(j, file_size):
                drain = _seeks_after(table, j, targets[i + 1:], file_size)
            if j is None:
                last = table.time_s(len(table) - 1)
                yield TakenFrame(t, reject=Reject("past the last frame",
                                                  f"t = {float(t):g} s; the last frame is at {last:.3f} s"))
            elif table.truncated(j, file_size):
                yield TakenFrame(t, reject=Reject("truncated video",
                                                  f"frame {j} lies past the end of {path.name} ({file_size} bytes)"))
            else:
                try:
                    got = decoder.frame(j, drain)
                except _av_errors() as exc:  # a seek the damaged index cannot do: the rest is out of reach
                    detail = f"{path}: {type(exc).__name__} at frame {j}: {str(exc)[:200]}"
                    yield from (TakenFrame(t, reject=Reject("unreadable video", detail)) for t in targets[i:])
                    return
                except TableMismatch:
                    # Never seen on real files; if it happens, the demuxer's own view wins.
                    stats.table_mismatches += 1
                    container.seek(int(table.dts_by_decode.min()) - 1, stream=stream, backward=True)
                    table = table_from_demux(container, stream)
                    if table is None:
                        yield from (TakenFrame(t, reject=Reject("unreadable video", str(path))) for t in targets[i:])
                        return
                    stats.table_origin[table.origin] += 1
                    decoder = _Decoder(container, stream, table, stats)
                    continue  # the same target again, with the new table
                if isinstance(got, Reject):
                    yield TakenFrame(t, reject=got)
                else:
                    image = got.to_image()
                    applied = 0
                    if rotate:
                        image, applied = upright(image, got.rotation)
                    stats.frames_kept += 1
                    yield TakenFrame(t, image=image, frame_index=j, frame_time_s=table.time_s(j),
                                     pts=int(got.pts), time_base=table.time_base, rotation=applied)
            i += 1
    finally:
        container.close()
        stats.total_s += time.perf_counter() - start


@dataclass(frozen=True)
class VideoInfo:
    duration_s: float | None
    fps: float | None
    width: int
    height: int


def probe(path: Path) -> VideoInfo | Reject:
    """Duration, frame rate and size from the container header (no decoding, no packet reads)."""
    import av

    try:
        with av.open(str(path), metadata_errors="ignore") as container:
            stream = video_stream(container)
            if stream is None:
                return Reject("no video stream", str(path))
            if stream.codec_context is None:  # no width, height or decoder: nothing to read frames with
                return Reject("unreadable video", f"{path}: the video stream names no codec FFmpeg can decode")
            duration = None
            if stream.duration is not None and stream.time_base is not None:
                duration = float(stream.duration * stream.time_base)
            elif container.duration is not None:
                duration = container.duration / 1_000_000
            rate = stream.average_rate or stream.guessed_rate
            return VideoInfo(duration, float(rate) if rate else None, stream.width, stream.height)
    except FileNotFoundError:
        return Reject("missing file", str(path))
    except _av_errors() as exc:
        return Reject("unreadable video", f"{path}: {str(exc)[:200]}")
