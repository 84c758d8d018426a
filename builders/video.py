"""Frames of a video at chosen times, decoding only what those times need (PyAV / FFmpeg).

The rule. For a target time t (seconds since the video stream's first frame) the frame taken is the
first frame, in presentation order, whose presentation time is >= t. Its `frame_index` is its position
in presentation order (0 = first frame) and its `frame_time_s` is its exact presentation time (pts x
time base, minus the first frame's), read from the decoded frame itself; so variable frame rate needs
no special case.

How it stays cheap (a 30 fps video sampled at 0.2 fps keeps 1 frame in 150):

1. A frame table, built without decoding: every frame's pts, its decode position, which frames are
   keyframes, and each packet's byte range. For MP4/MOV it is computed from the sample tables of the
   file's `moov` box (stts, ctts, stss, stsz, stsc, stco) with numpy: no media payload is read, ~30 ms
   for an hour of 30 fps video. It is checked against FFmpeg's own index (spot checks of dts, keyframe
   flag and byte range, the edit-list shift) and against the first packets demuxed; if anything
   disagrees, or the container is not a plain MP4/MOV, the table comes from demuxing every packet
   instead (reads the payload, still decodes nothing). Every decoded frame is checked against it too.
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
import os
import struct
import time
from collections import Counter, deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
from PIL import Image

from .sources.base import Reject

# How many packets the frame table is checked against when it comes from the container index.
VERIFY_PACKETS = 64
# Packets more than this many decode positions before the target's may have their non-reference frames
# skipped: nothing references them, and a frame decoded that early is shown before the target (H.264
# reorders at most 16 frames), so it can be neither the target nor a later one.
REORDER_GUARD = 16


# ------------------------------------------------------------------------------------------ table

@dataclass(frozen=True)
class FrameTable:
    """Every frame of one video stream, known before decoding. Arrays in presentation order unless
    named `*_by_decode`."""

    time_base: Fraction
    pts: np.ndarray  # int64, strictly increasing: frame index -> pts
    decode_pos: np.ndarray  # frame index -> position of its packet in decode order
    dts_by_decode: np.ndarray  # packet dts in decode order (every packet, discarded ones included)
    end_by_decode: np.ndarray | None  # byte offset just past each packet's data, when known
    key_decode_pos: np.ndarray  # decode positions of the keyframes, increasing
    key_pts: np.ndarray  # their pts
    origin: str  # "container index" or "demux"

    def __len__(self) -> int:
        return len(self.pts)

    @property
    def start_pts(self) -> int:
        return int(self.pts[0])

    def time_s(self, frame_index: int) -> float:
        return float((int(self.pts[frame_index]) - self.start_pts) * self.time_base)

    def frame_at(self, target_s: Fraction) -> int | None:
        """Index of the first frame with presentation time >= target_s, or None past the last frame."""
        # pts >= start + t / time_base, and pts is an integer, so compare against the ceiling: exact.
        bound = self.start_pts + math.ceil(Fraction(target_s) / self.time_base)
        j = int(np.searchsorted(self.pts, bound, side="left"))
        return j if j < len(self.pts) else None

    def keyframe_for(self, frame_index: int) -> int:
        """Index into key_* of the last keyframe (decode order) whose pts <= the frame's pts."""
        ok = np.flatnonzero(self.key_pts <= self.pts[frame_index])
        if len(ok) == 0:
            return 0  # frames before the first keyframe: start at the beginning
        # Keyframe pts increase with decode position in every real stream; taking the latest
        # qualifying one in decode order is right either way.
        return int(ok[np.argmax(self.key_decode_pos[ok])])

    def truncated(self, frame_index: int, file_size: int | None) -> bool:
        if self.end_by_decode is None or file_size is None:
            return False
        return bool(self.end_by_decode[self.decode_pos[frame_index]] > file_size)


def _assemble(time_base: Fraction, dts: np.ndarray, pts: np.ndarray, key: np.ndarray, discard: np.ndarray,
              end: np.ndarray | None, origin: str) -> FrameTable | None:
    shown = np.flatnonzero(~discard)  # edit-list-discarded samples are decoded but never shown
    if len(shown) == 0:
        return None
    order = shown[np.argsort(pts[shown], kind="stable")]
    sorted_pts = pts[order]
    if len(sorted_pts) > 1 and not np.all(np.diff(sorted_pts) > 0):
        # Duplicate timestamps (broken muxer): keep the first packet of each pts.
        _, first = np.unique(sorted_pts, return_index=True)
        order, sorted_pts = order[first], sorted_pts[first]
    keys = np.flatnonzero(key & ~discard)
    if len(keys) == 0:
        keys = np.array([0])
    return FrameTable(time_base, sorted_pts.astype(np.int64), order.astype(np.int64), dts.astype(np.int64),
                      end, keys.astype(np.int64), pts[keys].astype(np.int64), origin)


def table_from_demux(container, stream) -> FrameTable | None:
    """Read every packet of the stream (no decoding) and build the table from their timestamps."""
    dts, pts, key, discard, end = [], [], [], [], []
    for packet in container.demux(stream):
        if packet.size == 0:
            continue  # the flush packets at the end
        p = packet.pts if packet.pts is not None else packet.dts
        if p is None:
            continue
        pts.append(p)
        dts.append(packet.dts if packet.dts is not None else p)
        key.append(packet.is_keyframe)
        discard.append(packet.is_discard)
        end.append(packet.pos + packet.size if packet.pos is not None and packet.pos >= 0 else -1)
    if not pts:
        return None
    end_arr = np.array(end, np.int64)
    return _assemble(stream.time_base, np.array(dts, np.int64), np.array(pts, np.int64), np.array(key, bool),
                     np.array(discard, bool), None if (end_arr < 0).any() else end_arr, "demux")


def table_from_index(container, stream, path: Path) -> FrameTable | None:
    """The table from the MP4/MOV sample tables, checked against FFmpeg's index and the first packets;
    None when that is not possible (another container, a fragmented file, or any disagreement)."""
    if not {"mov", "mp4"} & set(container.format.name.split(",")):
        return None
    samples = mp4_sample_table(path, stream.id)
    if samples is None:
        return None
    dts, offsets, key, pos, size = samples
    n = len(dts)
    entries = stream.index_entries
    if n == 0 or len(entries) != n:
        return None  # FFmpeg's edit-list handling added or dropped samples: let the demuxer decide
    # FFmpeg shifts the dts axis by the edit list; the shift is one constant, taken from the first
    # entry. Spot-check the index (dts, keyframe flag, byte range, discard flag) where errors would
    # show: the start and end (edit lists), 256 keyframes and 256 other samples, evenly spaced.
    # (Reading all of FFmpeg's index from Python costs ~4 us per entry: 0.4 s for an hour of video.)
    dts = dts + (int(entries[0].timestamp) - int(dts[0]))
    discard = np.zeros(n, bool)
    edge = min(n, VERIFY_PACKETS)
    keys = np.flatnonzero(key)
    check = np.unique(np.concatenate([np.arange(edge), np.arange(n - edge, n),
                                      keys[np.linspace(0, len(keys) - 1, min(len(keys), 256)).astype(np.int64)],
                                      np.linspace(0, n - 1, min(n, 256)).astype(np.int64)]))
    for i in check.tolist():
        e = entries[i]
        if e.timestamp != dts[i] or e.is_keyframe != key[i] or e.pos != pos[i] or e.size != size[i]:
            return None
        discard[i] = e.is_discard
    if discard[edge:n - edge].any():
        return None  # discarded samples in the middle: an unusual edit list
    # pts = dts + composition offset + FFmpeg's per-track shift (dts_shift for negative offsets):
    # take the shift from the first packets demuxed, and require it to be one constant.
    pts = dts + offsets
    shift = None
    for i, packet in enumerate(container.demux(stream)):
        if i >= edge or packet.size == 0:
            break
        if packet.dts != dts[i] or packet.pts is None or packet.is_keyframe != key[i]:
            return None
        delta = packet.pts - int(pts[i])
        if shift is None:
            shift = delta
        elif delta != shift:
            return None
    if shift is None:
        return None
    return _assemble(stream.time_base, dts, pts + shift, key, discard, pos + size, "container index")


def read_frame_table(container, stream, path: Path, source: str = "auto") -> FrameTable | None:
    """source: "auto" (container index, else demux), "index" or "demux"."""
    if source in ("auto", "index"):
        table = table_from_index(container, stream, path)
        if table is not None or source == "index":
            return table
        entries = stream.index_entries
        if len(entries):  # the index check read some packets: back to the first one
            container.seek(int(entries[0].timestamp) - 1, stream=stream, backward=True)
    return table_from_demux(container, stream)


# ------------------------------------------------------------------- MP4 boxes: composition offsets

def _boxes(buf: memoryview, start: int = 0, end: int | None = None) -> Iterator[tuple[bytes, int, int]]:
    """(type, payload start, payload end) of the boxes in buf[start:end]."""
    end = len(buf) if end is None else end
    pos = start
    while pos + 8 <= end:
        size, kind = struct.unpack_from(">I4s", buf, pos)
        header = 8
        if size == 1:
            if pos + 16 > end:
                return
            size = struct.unpack_from(">Q", buf, pos + 8)[0]
            header = 16
        elif size == 0:
            size = end - pos
        if size < header or pos + size > end:
            return
        yield kind, pos + header, pos + size
        pos += size


def _child(buf: memoryview, start: int, end: int, kind: bytes) -> tuple[int, int] | None:
    for k, s, e in _boxes(buf, start, end):
        if k == kind:
            return s, e
    return None


def _read_moov(path: Path, limit: int = 1 << 30) -> memoryview | None:
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        file_size = f.tell()
        pos = 0
        while pos + 8 <= file_size:
            f.seek(pos)
            head = f.read(16)
            size, kind = struct.unpack_from(">I4s", head)
            header = 8
            if size == 1:
                size, header = struct.unpack_from(">Q", head, 8)[0], 16
            elif size == 0:
                size = file_size - pos
            if size < header:
                return None
            if kind == b"moov":
                if size > limit or pos + size > file_size:
                    return None
                f.seek(pos + header)
                return memoryview(f.read(size - header))
            if kind == b"moof":
                return None  # fragmented: FFmpeg's index is built lazily, use the demux path
            pos += size
    return None


def _full_box(moov: memoryview, box: tuple[int, int] | None, fmt: str) -> tuple | None:
    """Header fields after version/flags of a full box."""
    if box is None or box[0] + 4 + struct.calcsize(fmt) > box[1]:
        return None
    return struct.unpack_from(fmt, moov, box[0] + 4)


def _array(moov: memoryview, box: tuple[int, int], offset: int, count: int, dtype: str, width: int):
    start = box[0] + offset
    if count < 0 or start + count * np.dtype(dtype).itemsize * width > box[1]:
        raise ValueError("box too short")
    arr = np.frombuffer(moov, dtype=dtype, count=count * width, offset=start)
    return arr.reshape(-1, width) if width > 1 else arr


def mp4_sample_table(path: Path, track_id: int):
    """(dts, composition offset, keyframe, byte offset, byte size) per sample, decode order, of the
    track with this track_ID, from stts/ctts/stss/stsz/stsc/stco; dts counts from 0 (no edit list
    applied). None when the file is not a plain MP4/MOV or the track is not found."""
    try:
        moov = _read_moov(Path(path))
        if moov is None:
            return None
        for kind, s, e in _boxes(moov):
            if kind != b"trak":
                continue
            tkhd = _child(moov, s, e, b"tkhd")
            if tkhd is None:
                continue
            version = moov[tkhd[0]]
            if struct.unpack_from(">I", moov, tkhd[0] + (20 if version == 1 else 12))[0] != track_id:
                continue
            mdia = _child(moov, s, e, b"mdia")
            minf = mdia and _child(moov, *mdia, b"minf")
            stbl = minf and _child(moov, *minf, b"stbl")
            return _sample_table(moov, stbl) if stbl else None
    except (OSError, ValueError, struct.error):
        return None
    return None


def _sample_table(moov: memoryview, stbl: tuple[int, int]):
    box = {kind: (s, e) for kind, s, e in _boxes(moov, *stbl)}
    if b"stsz" not in box or b"stts" not in box or b"stsc" not in box:
        return None
    sample_size, count = _full_box(moov, box[b"stsz"], ">II")
    size = (np.full(count, sample_size, np.int64) if sample_size else
            _array(moov, box[b"stsz"], 12, count, ">u4", 1).astype(np.int64))
    (entries,) = _full_box(moov, box[b"stts"], ">I")
    stts = _array(moov, box[b"stts"], 8, entries, ">u4", 2).astype(np.int64)
    delta = np.repeat(stts[:, 1], stts[:, 0])
    if len(delta) != count:
        return None
    dts = np.concatenate([[0], np.cumsum(delta[:-1])]) if count else delta
    offsets = np.zeros(count, np.int64)
    if b"ctts" in box:
        (entries,) = _full_box(moov, box[b"ctts"], ">I")
        ctts = _array(moov, box[b"ctts"], 8, entries, ">i4", 2).astype(np.int64)  # signed, as FFmpeg reads it
        offsets = np.repeat(ctts[:, 1], ctts[:, 0].astype(np.uint32).astype(np.int64))
        if len(offsets) != count:
            return None
    key = np.ones(count, bool)  # no stss: every sample is a sync sample
    if b"stss" in box:
        (entries,) = _full_box(moov, box[b"stss"], ">I")
        sync = _array(moov, box[b"stss"], 8, entries, ">u4", 1).astype(np.int64) - 1
        key = np.zeros(count, bool)
        key[sync[(sync >= 0) & (sync < count)]] = True
    if b"stco" in box:
        (entries,) = _full_box(moov, box[b"stco"], ">I")
        chunk_offset = _array(moov, box[b"stco"], 8, entries, ">u4", 1).astype(np.int64)
    elif b"co64" in box:
        (entries,) = _full_box(moov, box[b"co64"], ">I")
        chunk_offset = _array(moov, box[b"co64"], 8, entries, ">u8", 1).astype(np.int64)
    else:
        return None
    (entries,) = _full_box(moov, box[b"stsc"], ">I")
    stsc = _array(moov, box[b"stsc"], 8, entries, ">u4", 3).astype(np.int64)
    n_chunks = len(chunk_offset)
    first_chunk = np.append(stsc[:, 0] - 1, n_chunks)
    runs = np.clip(np.diff(first_chunk), 0, None)
    per_chunk = np.repeat(stsc[:, 1], runs)
    if len(per_chunk) != n_chunks or per_chunk.sum() != count:
        return None
    chunk_of_sample = np.repeat(np.arange(n_chunks), per_chunk)
    ends = np.cumsum(size)
    chunk_start_sample = np.cumsum(per_chunk) - per_chunk
    before_chunk = np.concatenate([[0], ends])[chunk_start_sample]  # bytes of the samples before each chunk
    pos = chunk_offset[chunk_of_sample] + (ends - size) - before_chunk[chunk_of_sample]
    return dts, offsets, key, pos, size


# ------------------------------------------------------------------------------------- extraction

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
        except Exception as exc:  # av.FFmpegError subclasses: keep going, the frame is lost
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
        except Exception as exc:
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
    except Exception as exc:  # av.FFmpegError (InvalidDataError, ...), OSError
        yield from all_rejected("unreadable video", f"{path}: {str(exc)[:200]}")
        return
    stats.videos += 1
    try:
        stream = video_stream(container)
        if stream is None:
            yield from all_rejected("no video stream", str(path))
            return
        stream.codec_context.thread_count = threads
        t0 = time.perf_counter()
        try:
            table = read_frame_table(container, stream, path, table_source)
        except Exception as exc:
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
            duration = None
            if stream.duration is not None and stream.time_base is not None:
                duration = float(stream.duration * stream.time_base)
            elif container.duration is not None:
                duration = container.duration / 1_000_000
            rate = stream.average_rate or stream.guessed_rate
            return VideoInfo(duration, float(rate) if rate else None, stream.width, stream.height)
    except FileNotFoundError:
        return Reject("missing file", str(path))
    except Exception as exc:
        return Reject("unreadable video", f"{path}: {str(exc)[:200]}")
