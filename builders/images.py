"""The image stage: payload in, stored JPEG bytes out.

Rules (the contract of every stored image):
* stored images are RGB JPEGs whose shorter side is at most `max_side` (0 keeps the original size);
* EXIF orientation is applied, so width/height are the upright dimensions;
* CMYK, palette, LA/RGBA (composited on white), grayscale and 16-bit images are converted to 8-bit RGB;
* a JPEG that is already RGB, upright and small enough is passed through byte for byte (after checking
  its markers: header and end-of-image), which is many times faster than re-encoding;
* anything unreadable becomes a Reject with a short reason, never an exception.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageFile, ImageOps, UnidentifiedImageError

from .sources.base import Payload, Reject

ImageFile.LOAD_TRUNCATED_IMAGES = False
EXIF_ORIENTATION = 0x0112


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
        if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
            return Reject("truncated image", "JPEG has no end-of-image marker")
        if decode_check:
            img.load()
        return Stored(data, orig_size[0], orig_size[1], orig_size[0], orig_size[1], True)
    if img.format == "JPEG":
        # Let libjpeg do most of the downscale (DCT scaling); the resize below finishes the job.
        want = target_size(*(orig_size if orientation not in (5, 6, 7, 8) else orig_size[::-1]), max_side)
        img.draft(img.mode if img.mode in ("RGB", "L", "CMYK") else None, want)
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
