"""MP4 boxes as nested (kind, payload) lists: parsed from a file's bytes and written back, with 64-bit sizes
or size-0 last boxes where asked (the MP4 reader's rare layouts, made from real files)."""

from __future__ import annotations

import struct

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
