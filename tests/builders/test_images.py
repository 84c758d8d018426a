"""The image stage (decode / convert / resize / pass-through) and the corrupt-input zoo in a real build."""

from __future__ import annotations

import io
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from builders import images
from builders.records import Reject
from tests.helpers import run_cli


def jpeg(arr, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=90, **kw)
    return buf.getvalue()


def gradient(w, h) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([xx * 255 // max(w - 1, 1), yy * 255 // max(h - 1, 1), (xx + yy) % 256], -1).astype(np.uint8)


def decode(data: bytes) -> Image.Image:
    img = Image.open(io.BytesIO(data))
    img.load()
    return img


def test_small_rgb_jpeg_passes_through_untouched():
    data = jpeg(gradient(300, 200))
    out = images.process(data, max_side=512)
    assert out.passthrough and out.data == data
    assert (out.orig_width, out.orig_height, out.width, out.height) == (300, 200, 300, 200)
    assert images.process(data, max_side=0).data == data


def test_resize_shorter_side_to_max_side():
    out = images.process(jpeg(gradient(1200, 800)), max_side=512)
    assert not out.passthrough
    assert (out.width, out.height) == (768, 512) and (out.orig_width, out.orig_height) == (1200, 800)
    assert decode(out.data).size == (768, 512)
    tall = images.process(jpeg(gradient(600, 1000)), max_side=224)
    assert (tall.width, tall.height) == (224, 373)
    keep = images.process(jpeg(gradient(1200, 800)), max_side=0)
    assert keep.passthrough and (keep.width, keep.height) == (1200, 800)


def test_exif_orientation_is_applied():
    arr = gradient(300, 200)
    exif = Image.Exif()
    exif[0x0112] = 6  # display = rotate 90 clockwise
    out = images.process(jpeg(arr, exif=exif.tobytes()), max_side=512)
    assert not out.passthrough and (out.width, out.height) == (200, 300) == (out.orig_width, out.orig_height)
    got = np.asarray(decode(out.data), dtype=np.int16)
    want = np.asarray(Image.fromarray(arr).transpose(Image.Transpose.ROTATE_270), dtype=np.int16)
    assert np.abs(got - want).mean() < 6


def _expected_rgb(img: Image.Image) -> np.ndarray:
    """What each mode means as 8-bit RGB, computed with numpy from the source pixels (not by the stage's own
    conversion): palettes looked up, alpha composited on white, 16-bit scaled by 1/257, bilevel to 0/255."""
    if img.mode == "P":
        palette = np.array(img.getpalette(), dtype=np.float64).reshape(-1, 3)
        return palette[np.asarray(img)]
    if img.mode in ("LA", "RGBA"):
        arr = np.asarray(img, dtype=np.float64)
        color, alpha = arr[..., :-1], arr[..., -1:] / 255.0
        rgb = color * alpha + 255.0 * (1 - alpha)
        return np.repeat(rgb, 3, axis=-1) if img.mode == "LA" else rgb
    if img.mode == "I;16":
        return np.repeat(np.asarray(img, dtype=np.float64)[..., None] / 257.0, 3, axis=-1)
    if img.mode == "1":
        return np.repeat(np.asarray(img, dtype=np.float64)[..., None] * 255.0, 3, axis=-1)
    if img.mode == "L":
        return np.repeat(np.asarray(img, dtype=np.float64)[..., None], 3, axis=-1)
    raise AssertionError(img.mode)


@pytest.mark.parametrize("mode", ["CMYK", "P", "LA", "RGBA", "L", "I;16", "1"])
def test_modes_are_converted_to_rgb(mode):
    arr = gradient(120, 80)
    base = Image.fromarray(arr)
    buf = io.BytesIO()
    if mode == "CMYK":
        base.convert("CMYK").save(buf, format="JPEG", quality=95)
        expected = arr.astype(np.float64)  # naive CMYK of RGB round-trips to the RGB
    else:
        if mode == "I;16":
            img = Image.fromarray(arr[..., 0].astype(np.uint16) * 257)
        elif mode == "P":
            img = base.convert("P", palette=Image.Palette.ADAPTIVE, colors=64)  # a palette without dithering
        else:
            img = base.convert(mode)
            if mode in ("LA", "RGBA"):
                alpha = (np.arange(120)[None, :] * 2 + np.zeros((80, 1))).astype(np.uint8)  # 0..238, left to right
                img.putalpha(Image.fromarray(alpha))
        img.save(buf, format="PNG")
        expected = _expected_rgb(Image.open(io.BytesIO(buf.getvalue())))
    out = images.process(buf.getvalue(), max_side=512)
    assert not isinstance(out, Reject), out
    stored = decode(out.data)
    assert stored.mode == "RGB" and stored.format == "JPEG" and stored.size == (120, 80)
    got = np.asarray(stored, dtype=np.float64)
    tolerance = 12.0 if mode == "1" else 4.0  # JPEG rings at the hard 0/255 edges of a dithered bilevel image
    assert np.abs(got - expected).mean() < tolerance, (mode, np.abs(got - expected).mean())
    if mode in ("LA", "RGBA"):  # transparent on the left: white there, not black
        assert got[:, :4].mean() > 245


def test_decoded_image_payload():
    out = images.process(Image.fromarray(gradient(700, 600)), max_side=300)
    assert (out.width, out.height) == (350, 300)


def test_bad_payloads_become_rejects(tmp_path):
    good = jpeg(gradient(200, 200))
    cases = {
        "empty file": b"",
        "not an image": b"this is a text file, not a JPEG\n" * 10,
        "truncated image": good[: len(good) // 2],
    }
    for reason, data in cases.items():
        out = images.process(data)
        assert isinstance(out, Reject) and out.reason == reason, (reason, out)
    buf = io.BytesIO()
    Image.new("1", (15000, 13000)).save(buf, format="PNG")  # 195 Mpx > 2x PIL's limit, a few KB on disk
    out = images.process(buf.getvalue())
    assert isinstance(out, Reject) and out.reason == "decompression bomb"
    assert images.process(Reject("missing file")).reason == "missing file"


def test_corrupt_zoo_build_completes_with_rejects(tmp_path):
    """A real build over an ImageNet-layout tree with every kind of bad file."""
    data = tmp_path / "data"
    good_dir = data / "imagenet/train/n00000001"
    bad_dir = data / "imagenet/train/n00000002"
    good_dir.mkdir(parents=True)
    bad_dir.mkdir(parents=True)
    for i in range(12):
        (good_dir / f"n00000001_{i}.JPEG").write_bytes(jpeg(gradient(200 + 10 * i, 150)))
    ok = jpeg(gradient(300, 300))
    (bad_dir / "n00000002_truncated.JPEG").write_bytes(ok[: len(ok) // 3])
    (bad_dir / "n00000002_empty.JPEG").write_bytes(b"")
    (bad_dir / "n00000002_text.JPEG").write_text("<html>404 not found</html>")
    buf = io.BytesIO()
    Image.new("1", (15000, 13000)).save(buf, format="PNG")
    (bad_dir / "n00000002_bomb.JPEG").write_bytes(buf.getvalue())
    (bad_dir / "n00000002_loop.JPEG").symlink_to(bad_dir / "n00000002_loop.JPEG")  # unreadable (ELOOP)
    (bad_dir / "n00000002_link.JPEG").symlink_to(tmp_path / "gone.jpg")  # dangling link
    out = tmp_path / "out"
    proc = run_cli("build", "inet-241k", "--size", "18", "--data-root", str(data), "--out", str(out),
                   "--workers", "2", "--shard-size-mb", "0.05")
    assert "6 rejected" in proc.stderr
    info = json.loads((out / "inet-241k/build.json").read_text())
    assert info["images"] == 12
    rejects = {r["id"].rsplit("_", 1)[1]: r["reason"]
               for r in pq.read_table(out / "inet-241k/rejects.parquet").to_pylist()}
    assert rejects == {"truncated": "truncated image", "empty": "empty file", "text": "not an image",
                       "bomb": "decompression bomb", "loop": "unreadable file", "link": "missing file"}
    assert sum(info["rejects"].values()) == 6
    rows = pq.read_table(out / "inet-241k/rejects.parquet").to_pylist()
    assert all(r["source_path"].startswith("imagenet/train/n00000002/") for r in rows)
    run_cli("verify", "inet-241k", "--out", str(out))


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
    from slotmim_core import images  # the codec's module (builders.images re-exports it)

    buf = io.BytesIO()
    Image.new("RGB", (16, 16), (1, 2, 3)).save(buf, "JPEG")
    monkeypatch.setattr(images, "simplejpeg", None)
    assert images.strict_jpeg_check(buf.getvalue(), (16, 16)) is None
    with pytest.raises(OSError):
        images.strict_jpeg_check(buf.getvalue()[:200], (16, 16))


def test_target_size_rounds_to_nearest_and_never_upscales():
    from builders.images import target_size

    assert target_size(1003, 600, 512) == (856, 512)  # 855.89 rounds up
    assert target_size(600, 1003, 512) == (512, 856)
    assert target_size(1000, 600, 512) == (853, 512)  # 853.33 rounds down
    assert target_size(400, 300, 512) == (400, 300) and target_size(4000, 3000, 0) == (4000, 3000)


def test_mode_conversions_before_encoding_are_exact():
    """`_to_rgb` (before any JPEG loss): 16-bit / 257, rounded; palette transparency composited on white."""
    from PIL import Image

    from builders.images import _to_rgb

    values = np.array([[0, 128, 257, 32767], [32896, 40000, 65280, 65535]], dtype=np.uint16)
    img16 = Image.fromarray(values)
    assert img16.mode == "I;16"
    got = np.asarray(_to_rgb(img16))
    assert got.shape == (2, 4, 3) and (got == got[..., :1]).all()
    assert got[..., 0].tolist() == np.floor(values / 257.0 + 0.5).astype(int).tolist()
    palette = Image.new("P", (2, 1))
    palette.putpalette([10, 20, 30, 200, 100, 50] + [0] * 762)
    palette.putdata([0, 1])
    palette.info["transparency"] = 0
    assert np.asarray(_to_rgb(palette)).tolist() == [[[255, 255, 255], [200, 100, 50]]]
    palette.info.pop("transparency")
    assert np.asarray(_to_rgb(palette)).tolist() == [[[10, 20, 30], [200, 100, 50]]]
