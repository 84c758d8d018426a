"""MP4 boxes as nested (kind, payload) lists: parsed from a file's bytes and written back, with 64-bit sizes
or size-0 last boxes where asked (the MP4 reader's rare layouts, made from real files)."""

from __future__ import annotations

import struct
from pathlib import Path

CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts", b"dinf", b"udta"}


def parse_boxes(buf: bytes, start: int = 0, end: int | None = None) -> list:
    end = len(buf) if end is None else end
    out, pos = [], start
    while pos + 8 <= end:
        size, kind = struct.unpack_from(">I4s", buf, pos)
        assert size >= 8, "the encoder's file uses plain 32-bit sizes"
        payload = (pos + 8, pos + size)
        out.append((kind, parse_boxes(buf, *payload) if kind in CONTAINERS else bytes(buf[payload[0]:payload[1]])))
        pos += size
    return out


def write_boxes(boxes: list, large: bool, zero_last: bool) -> bytes:
    """Boxes with 64-bit sizes (size 1 + largesize) or, for each container's last child, size 0."""
    out = b""
    for n, (kind, body) in enumerate(boxes):
        payload = write_boxes(body, large, zero_last) if isinstance(body, list) else body
        if zero_last and n == len(boxes) - 1:
            out += struct.pack(">I4s", 0, kind) + payload
        elif large:
            out += struct.pack(">I4sQ", 1, kind, 16 + len(payload)) + payload
        else:
            out += struct.pack(">I4s", 8 + len(payload), kind) + payload
    return out


# Hand-written boxes: the smallest MP4 layouts the box reader and the frame tables must handle.


def box(kind: bytes, payload: bytes = b"") -> bytes:
    return (8 + len(payload)).to_bytes(4, "big") + kind + payload


def tkhd(track_id: int) -> bytes:
    return box(b"tkhd", b"\0\0\0\0" + b"\0" * 8 + track_id.to_bytes(4, "big") + b"\0" * 64)


def ctts(runs: list[tuple[int, int]], claimed: int | None = None) -> bytes:
    body = b"\0\0\0\0" + (claimed if claimed is not None else len(runs)).to_bytes(4, "big")
    body += b"".join(c.to_bytes(4, "big") + o.to_bytes(4, "big", signed=True) for c, o in runs)
    return box(b"ctts", body)


def mp4(path: Path, *tracks: bytes, before: bytes = b"") -> Path:
    path.write_bytes(box(b"ftyp", b"isom\0\0\0\0") + before + box(b"moov", b"".join(tracks)))
    return path


def trak(track_id: int, stbl_children: bytes | None) -> bytes:
    mdia = box(b"mdia", b"" if stbl_children is None else box(b"minf", box(b"stbl", stbl_children)))
    return box(b"trak", tkhd(track_id) + mdia)
