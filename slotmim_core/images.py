"""The image codec: payload in, stored JPEG bytes out. The builder's image stage (``builders.images``) and the
evaluations' rollout frames (``evals.manipulation.frames``) both use it, so it lives in the core.

Rules (the contract of every stored image):
* stored images are RGB JPEGs whose shorter side is at most `max_side` (0 keeps the original size);
* EXIF orientation is applied, so width/height are the upright dimensions;
* CMYK, palette, LA/RGBA (composited on white), grayscale and 16-bit images are converted to 8-bit RGB;
* a JPEG that is already RGB, upright and small enough is passed through byte for byte (after checking
  its markers: the header segments, then an end-of-image marker after the start of the scan; bytes after
  that marker are allowed, as every decoder ignores them), which is many times faster than re-encoding;
* with ``decode_check`` every JPEG's entropy-coded data is decoded by libjpeg-turbo in strict mode
  (simplejpeg), so a file that was cut short and then ended with an end-of-image marker, which Pillow
  silently fills with grey, is rejected on libjpeg's "premature end of data segment" warning;
* anything unreadable becomes a Reject with a short reason, never an exception: whatever a decoder
  raises for one file (Pillow's DDS plugin raises NotImplementedError, others ValueError or struct.error)
  rejects that file with the exception's name.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageFile, ImageOps, UnidentifiedImageError

try:  # libjpeg-turbo with its warnings as errors, for --decode-check (a core dependency; guarded for odd installs)
    import simplejpeg
except ImportError:  # pragma: no cover
    simplejpeg = None

ImageFile.LOAD_TRUNCATED_IMAGES = False
EXIF_ORIENTATION = 0x0112


@dataclass(slots=True, frozen=True)
class Reject:
    """A record that could not be stored, and why (one short phrase)."""

    reason: str
    detail: str = ""


Payload = bytes | Image.Image | Reject  # what a reader hands the image stage: file bytes, a decoded image, a Reject


@dataclass(slots=True)
class Stored:
    data: bytes
    orig_width: int
    orig_height: int
    width: int
    height: int
    passthrough: bool


def target_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """Shorter side to max_side, aspect kept; unchanged when already small enough or max_side == 0."""
    short = min(width, height)
    if max_side <= 0 or short <= max_side:
        return width, height
    scale = max_side / short
    if width <= height:
        return max_side, max(1, round(height * scale))
    return max(1, round(width * scale)), max_side


def _to_rgb(img: Image.Image) -> Image.Image:
    if img.mode == "RGB":
        return img
    if img.mode == "P":
        img = img.convert("RGBA" if "transparency" in img.info else "RGB")
    if img.mode in ("RGBA", "LA", "PA", "RGBa", "La"):
        rgba = img.convert("RGBA")
        background = Image.new("RGB", rgba.size, (255, 255, 255))
        background.paste(rgba, mask=rgba.getchannel("A"))
        return background
    if img.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F"):
        arr = np.asarray(img, dtype=np.float64)
        if img.mode.startswith("I;16"):
            arr = arr / 257.0
        elif arr.size and arr.max() > 255:
            arr = arr * (255.0 / arr.max())
        return Image.fromarray(np.clip(arr + 0.5, 0, 255).astype(np.uint8), "L").convert("RGB")
    return img.convert("RGB")  # L, 1, CMYK, YCbCr, LAB, HSV


def _orientation(img: Image.Image) -> int:
    try:
        return int(img.getexif().get(EXIF_ORIENTATION, 1) or 1)
    except Exception:  # a broken EXIF block is not a reason to lose the image
        return 1


def process(payload: Payload, max_side: int = 512, quality: int = 90, decode_check: bool = False) -> Stored | Reject:
    if isinstance(payload, Reject):
        return payload
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            if isinstance(payload, Image.Image):
                return _encode(payload, payload.size, max_side, quality)
            return _process_bytes(payload, max_side, quality, decode_check)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        return Reject("decompression bomb", str(exc).split(".")[0])
    except UnidentifiedImageError:
        return Reject("not an image")
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        msg = str(exc)
        reason = "truncated image" if "truncated" in msg or "premature" in msg.lower() else "corrupt image"
        return Reject(reason, msg[:200])
    except Exception as exc:  # one file must never stop a build: any decoder failure rejects just this file
        return Reject("undecodable image", f"{type(exc).__name__}: {str(exc)[:180]}")


def scan_start(data: bytes) -> int:
    """Offset of the first entropy-coded scan of a JPEG (after the SOS header), or -1 if the header segments
    do not lead to one. Walks the marker segments by their lengths, so an EXIF thumbnail (which has markers
    of its own inside APP1) is skipped as a whole."""
    n = len(data)
    pos = 2  # after SOI
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return -1
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # standalone markers
            pos += 2
            continue
        length = (data[pos + 2] << 8) | data[pos + 3]
        if length < 2:
            return -1
        if marker == 0xDA:
            return pos + 2 + length
        pos += 2 + length
    return -1


def has_end_marker(data: bytes) -> bool:
    """The JPEG has an end-of-image marker after its first scan begins. Inside entropy-coded data a 0xFF byte
    is always followed by 0x00 or a restart marker, so FF D9 there can only be the end of the image."""
    start = scan_start(data)
    return start > 0 and data.find(b"\xff\xd9", start) >= 0


def strict_jpeg_check(data: bytes, size: tuple[int, int]) -> Reject | None:
    """Decode every entropy-coded segment with libjpeg-turbo, warnings as errors (at 1/8 scale: the check
    needs the entropy decoding, not the full-size inverse DCT). None when the JPEG is whole."""
    if simplejpeg is None:
        Image.open(io.BytesIO(data)).load()  # Pillow's check: catches a missing end, not a patched one
        return None
    try:
        simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True,
                               min_width=max(1, size[0] // 8), min_height=max(1, size[1] // 8))
    except ValueError as exc:
        msg = str(exc)
        if "premature" in msg.lower() or "corrupt" in msg.lower() or "truncat" in msg.lower():
            return Reject("truncated image" if "premature" in msg.lower() else "corrupt image", msg[:200])
    return None  # anything libjpeg-turbo cannot handle here (e.g. 12-bit), Pillow decoded; keep it


def _process_bytes(data: bytes, max_side: int, quality: int, decode_check: bool) -> Stored | Reject:
    if not data:
        return Reject("empty file")
    img = Image.open(io.BytesIO(data))
    orig_size = img.size
    orientation = _orientation(img)
    if orientation in (5, 6, 7, 8):
        orig_size = orig_size[::-1]
    if img.format == "JPEG" and img.mode == "RGB" and orientation == 1 and \
            target_size(*img.size, max_side) == img.size:
        # Pass-through: the header parsed (PIL read every marker segment up to the scan) and the file
        # ends with the end-of-image marker, so it is neither empty, nor foreign, nor truncated. A full
        # decode would cost 4x more than the whole pass-through (entropy decoding dominates even at
        # 1/8 scale); `decode_check=True` (`builders build --decode-check`) asks for it anyway.
        if not has_end_marker(data):
            return Reject("truncated image", "JPEG has no end-of-image marker")
        if decode_check:
            bad = strict_jpeg_check(data, img.size)
            if bad is not None:
                return bad
        return Stored(data, orig_size[0], orig_size[1], orig_size[0], orig_size[1], True)
    if img.format == "JPEG":
        # Let libjpeg do most of the downscale (DCT scaling); the resize below finishes the job.
        want = target_size(*(orig_size if orientation not in (5, 6, 7, 8) else orig_size[::-1]), max_side)
        img.draft(img.mode if img.mode in ("RGB", "L", "CMYK") else None, want)
        if decode_check:
            bad = strict_jpeg_check(data, orig_size)
            if bad is not None:
                return bad
    img.load()
    img = ImageOps.exif_transpose(img) if orientation != 1 else img
    return _encode(img, orig_size, max_side, quality)


def _encode(img: Image.Image, orig_size: tuple[int, int], max_side: int, quality: int) -> Stored:
    # The target is computed from the original size, not the draft size, so the stored size does not
    # depend on libjpeg's scaling steps.
    width, height = target_size(*orig_size, max_side)
    img = _to_rgb(img)
    if img.size != (width, height):
        img = img.resize((width, height), Image.Resampling.BICUBIC)
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality, optimize=False)
    return Stored(buf.getvalue(), orig_size[0], orig_size[1], width, height, False)
