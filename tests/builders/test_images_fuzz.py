"""Hostile bytes through the image stage: trailing data, patched truncations, foreign formats named .JPEG,
and a few thousand seeded mutations of seven formats; and byte-flipped H.264 MP4s through the Ego4D
decoder and prober. Each stage must answer every input with a stored image or a Reject: never an
exception, never a hang."""

from __future__ import annotations

import io
import random
import struct
import time

import numpy as np
import pytest
from PIL import Image

from builders import images
from builders.sources import Reject
from builders.sources.ego4d.decode import extract_frames, probe
from tests.helpers.synthetic_video import VideoSpec, write_video


def _scene(w: int = 96, h: int = 64) -> Image.Image:
    rng = np.random.default_rng(7)
    arr = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    arr[h // 4: 3 * h // 4, w // 4: 3 * w // 4] = (200, 40, 40)
    return Image.fromarray(arr)


def _encode(img: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kw)
    return buf.getvalue()


def _dds(w: int = 16, h: int = 16) -> bytes:
    """A DXT1 DDS file (Pillow's DDS plugin opens it; some variants raise NotImplementedError)."""
    header = struct.pack("<4s7I44s8I5I", b"DDS ", 124, 0x1007, h, w, w * h // 2, 0, 1, b"\0" * 44,
                         32, 0x4, struct.unpack("<I", b"DXT1")[0], 0, 0, 0, 0, 0, 0x1000, 0, 0, 0, 0)
    return header + bytes(w * h // 2)


def _dds_unsupported() -> bytes:
    """A DDS whose pixel format Pillow does not implement (raises NotImplementedError in open)."""
    header = struct.pack("<4s7I44s8I5I", b"DDS ", 124, 0x1007, 8, 8, 0, 0, 1, b"\0" * 44,
                         32, 0x4, struct.unpack("<I", b"ZZZZ")[0], 0, 0, 0, 0, 0, 0x1000, 0, 0, 0, 0)
    return header + bytes(64)


def test_jpeg_with_bytes_after_its_end_marker_is_stored():
    data = _encode(_scene(), "JPEG", quality=90)
    trailing = data + b"appended by some camera app" * 8
    out = images.process(trailing, max_side=512)
    assert not isinstance(out, Reject), out
    assert out.passthrough and out.data == trailing  # byte for byte, as every pass-through
    assert images.process(trailing, max_side=512, decode_check=True).passthrough


@pytest.mark.parametrize("progressive", [False, True])
def test_truncated_jpeg_with_an_end_marker_patched_on_is_rejected_by_the_decode_check(progressive):
    data = _encode(_scene(400, 300), "JPEG", quality=90, progressive=progressive)
    patched = data[: len(data) // 2] + b"\xff\xd9"
    # Pillow decodes it without complaint (the missing half comes out grey): the marker check cannot tell ...
    assert not isinstance(images.process(patched, max_side=512), Reject)
    # ... libjpeg's "premature end of data segment" warning can
    out = images.process(patched, max_side=512, decode_check=True)
    assert isinstance(out, Reject) and out.reason == "truncated image" and "premature end" in out.detail
    # also on the re-encode path (larger than max_side)
    out = images.process(patched, max_side=100, decode_check=True)
    assert isinstance(out, Reject) and out.reason == "truncated image"
    whole = images.process(data, max_side=100, decode_check=True)
    assert not isinstance(whole, Reject) and whole.width == 133 and whole.height == 100


def test_cut_jpeg_without_end_marker_is_truncated():
    data = _encode(_scene(), "JPEG", quality=90)
    out = images.process(data[:-200], max_side=512)
    assert isinstance(out, Reject) and out.reason == "truncated image"


def test_foreign_formats_named_jpeg():
    dds = images.process(_dds())
    assert not isinstance(dds, Reject) and (dds.width, dds.height) == (16, 16)
    odd = images.process(_dds_unsupported())
    assert isinstance(odd, Reject) and odd.reason == "undecodable image" and "NotImplementedError" in odd.detail


SEEDS = {"jpeg": 500, "png": 400, "gif": 300, "tiff": 300, "webp": 300, "bmp": 300, "dds": 200}


def _originals() -> dict[str, bytes]:
    img = _scene()
    return {"jpeg": _encode(img, "JPEG", quality=85), "png": _encode(img, "PNG"),
            "gif": _encode(img.convert("P"), "GIF"), "tiff": _encode(img, "TIFF", compression="tiff_lzw"),
            "webp": _encode(img, "WEBP", quality=80), "bmp": _encode(img, "BMP"), "dds": _dds(32, 32)}


def _mutate(data: bytes, rng: random.Random) -> bytes:
    buf = bytearray(data)
    kind = rng.randrange(5)
    if kind == 0:  # flip bytes, biased to the header where the parsers live
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(min(len(buf), 128) if rng.random() < 0.7 else len(buf))
            buf[i] = rng.randrange(256)
    elif kind == 1:  # cut
        buf = buf[: rng.randrange(1, len(buf))]
    elif kind == 2:  # insert junk
        i = rng.randrange(len(buf))
        buf[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    elif kind == 3:  # huge dimensions in 16/32-bit fields near the start
        i = rng.randrange(2, min(len(buf) - 4, 64))
        buf[i:i + 4] = rng.choice([b"\xff\xff\xff\xff", b"\x7f\xff\x7f\xff", b"\x00\x00\xff\xff"])
    else:  # duplicate a chunk
        i, j = sorted(rng.randrange(len(buf)) for _ in range(2))
        buf[j:j] = buf[i:j][:4096]
    return bytes(buf)


@pytest.mark.filterwarnings("ignore::UserWarning")  # PIL warns about the mutants' broken EXIF/TIFF tags, by design
def test_seeded_mutations_never_raise_or_hang():
    slowest = (0.0, "")
    counts = {"stored": 0, "rejected": 0}
    for fmt, data in _originals().items():
        for seed in range(SEEDS[fmt]):
            mutated = _mutate(data, random.Random(f"{fmt}-{seed}"))
            start = time.process_time()  # CPU time of this process: not inflated by other load on the box
            out = images.process(mutated, max_side=64, decode_check=seed % 2 == 0)  # raises -> test fails
            spent = time.process_time() - start
            slowest = max(slowest, (spent, f"{fmt}-{seed}"))
            counts["rejected" if isinstance(out, Reject) else "stored"] += 1
            if not isinstance(out, Reject):
                decoded = Image.open(io.BytesIO(out.data))
                assert decoded.format == "JPEG" and decoded.mode == "RGB" and min(decoded.size) <= 64
    print(f"fuzz: {sum(SEEDS.values())} mutants, {counts}, slowest {slowest[0]:.3f} s CPU ({slowest[1]})")
    assert slowest[0] < 1.0, f"mutant {slowest[1]} took {slowest[0]:.2f} s of CPU in the image stage"
    assert counts["stored"] > 0 and counts["rejected"] > 0


def test_byte_flipped_mp4s_are_frames_or_rejects():
    """Issue 26 item 4: 200 flipped bits anywhere (or 40 in the moov box) of a real H.264 MP4 used to give PyAV
    streams without a codec context, or seeks failing with EPERM: AttributeError / av errors out of the reader."""
    import tempfile
    from fractions import Fraction
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        good = Path(tmp) / "good.mp4"
        write_video(good, VideoSpec("good", num_frames=90, fps=30))
        data = good.read_bytes()
        moov = data.find(b"moov")
        assert moov > 0
        counts = {"frames": 0, "rejects": 0, "probe_rejects": 0}
        slowest = (0.0, 0)
        for seed in range(160):
            rng = random.Random(f"mp4-{seed}")
            buf = bytearray(data)
            lo, flips = (moov, 40) if seed % 2 else (0, 200)
            hi = moov + int.from_bytes(data[moov - 4:moov], "big") if seed % 2 else len(buf)
            for _ in range(flips):
                i = rng.randrange(lo, hi)
                buf[i] ^= 1 << rng.randrange(8)
            path = Path(tmp) / f"m{seed}.mp4"
            path.write_bytes(bytes(buf))
            start = time.process_time()
            info = probe(path)  # raises -> test fails
            taken = list(extract_frames(path, [Fraction(0), Fraction(1), Fraction(2)]))
            slowest = max(slowest, (time.process_time() - start, seed))
            assert len(taken) == 3
            counts["probe_rejects"] += isinstance(info, Reject)
            for t in taken:
                if t.reject is None:
                    assert t.image.size == (160, 120)
                    counts["frames"] += 1
                else:
                    assert t.reject.reason and t.reject.detail
                    counts["rejects"] += 1
            path.unlink()
    print(f"mp4 fuzz: 160 mutants, {counts}, slowest {slowest[0]:.3f} s CPU (seed {slowest[1]})")
    assert counts["frames"] and counts["rejects"] and counts["probe_rejects"]
    assert slowest[0] < 5.0
