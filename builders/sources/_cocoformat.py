"""Streaming reader of COCO-format annotation files (COCO, LVIS, Objects365).

These files are large: `instances_train2017.json` is 448 MB, `lvis_v1_train.json` about 1.1 GB and
Objects365 v2's `zhiyuan_objv2_train.json` several GB; `json.load` needs 8-10x the file size in memory.
A reader only needs the image list and the number of annotations per image, so this module walks the
top-level object and decodes one array element at a time with the standard library's C decoder
(`JSONDecoder.raw_decode`): memory is one read buffer plus what the caller keeps.
"""

from __future__ import annotations

import codecs
import json
import re
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..records import LayoutError

_WS = re.compile(r"[ \t\n\r]*")
_DECODER = json.JSONDecoder()
CHUNK = 8 << 20


class _Buffer:
    """A sliding text window over a UTF-8 file."""

    def __init__(self, path: Path):
        self.path = path
        self.file = open(path, "rb")
        self.decoder = codecs.getincrementaldecoder("utf-8")()
        self.text = ""
        self.pos = 0
        self.consumed = 0  # characters dropped before text[0], for error messages
        self.eof = False

    def close(self) -> None:
        self.file.close()

    def more(self) -> bool:
        if self.eof:
            return False
        offset = self.file.tell()
        data = self.file.read(CHUNK)
        try:
            if not data:
                self.eof = True
                self.text = self.text[self.pos:] + self.decoder.decode(b"", final=True)
            else:
                self.text = self.text[self.pos:] + self.decoder.decode(data)
        except UnicodeDecodeError as exc:
            raise LayoutError(f"{self.path}: not UTF-8 text (byte {offset + exc.start}: {exc.reason}); JSON "
                              "annotation files are UTF-8: re-download it or convert it with iconv") from None
        self.consumed += self.pos
        self.pos = 0
        return True

    def skip_ws(self) -> str:
        """The next non-space character (not consumed), or '' at the end of the file."""
        while True:
            self.pos = _WS.match(self.text, self.pos).end()
            if self.pos < len(self.text):
                return self.text[self.pos]
            if not self.more():
                return ""

    def expect(self, char: str) -> None:
        if self.skip_ws() != char:
            self.fail(f"expected {char!r}")
        self.pos += 1

    def value(self) -> Any:
        self.skip_ws()
        while True:
            try:
                obj, end = _DECODER.raw_decode(self.text, self.pos)
            except json.JSONDecodeError as exc:
                # Either the value runs past the buffer (read more) or the file is broken.
                if self.more():
                    continue
                self.fail(exc.msg)
            # A number at the very end of the buffer may continue in the next chunk.
            if end == len(self.text) and not self.eof and self.more():
                continue
            self.pos = end
            return obj

    def fail(self, what: str):
        raise LayoutError(f"{self.path}: not a valid COCO-format JSON file ({what} at character "
                          f"{self.consumed + self.pos}); re-download or unpack it again")


def iter_top_level(path: Path, arrays: set[str]) -> Iterator[tuple[str, Any]]:
    """Yield (key, element) for each element of the top-level arrays named in `arrays`, and
    (key, value) for every other top-level key whose value is not an array. Elements of arrays not
    asked for are decoded and dropped one at a time. A key of `arrays` whose value is not an array is a
    LayoutError naming it."""
    buf = _Buffer(Path(path))
    try:
        buf.expect("{")
        if buf.skip_ws() == "}":
            return
        while True:
            if buf.skip_ws() != '"':
                buf.fail("expected a key")
            key = buf.value()
            buf.expect(":")
            if buf.skip_ws() == "[":
                buf.pos += 1
                wanted = key in arrays
                if buf.skip_ws() == "]":
                    buf.pos += 1
                else:
                    while True:
                        element = buf.value()
                        if wanted:
                            yield key, element
                        c = buf.skip_ws()
                        if c not in (",", "]"):  # named at its own offset (before it is consumed)
                            buf.fail("expected ',' or ']' in an array")
                        buf.pos += 1
                        if c == "]":
                            break
            else:
                value = buf.value()
                if key in arrays:
                    raise LayoutError(f"{path}: top-level {key!r} must be a JSON array, got "
                                      f"{type(value).__name__} ({str(value)[:40]!r}); is this a COCO-format file?")
                yield key, value
            c = buf.skip_ws()
            if c not in (",", "}"):
                buf.fail("expected ',' or '}'")
            buf.pos += 1
            if c == "}":
                return
    finally:
        buf.close()


def _bad(path: Path, where: str, expected: str, got: Any) -> LayoutError:
    return LayoutError(f"{path}: {where} must be {expected}, got {str(got)[:60]!r}; is this a COCO-format "
                       "annotation file (images[].id, images[].file_name, annotations[].image_id)?")


def read_images_and_counts(path: Path, image_fields: tuple[str, ...],
                           required: tuple[str, ...] = ("id", "file_name")) -> tuple[list[dict], Counter]:
    """The `images` list (only `image_fields` of each entry) and the number of `annotations` per
    image id. Annotations of every kind count, crowd regions included (COCO's 7.3 objects per image
    of the paper's Table 1 is 860,001 instances / 118,287 images).

    The shape is checked while streaming, so a malformed file is one LayoutError naming the JSON path and
    what was expected, never a traceback or silent nulls: `images` and `annotations` must be arrays of
    objects, every image has an integer `id` and a string for each of `required`, the other fields asked for
    are strings when present, every annotation has an integer `image_id`; and a file
    without an `images` array is an error (it would build with every object count unknown)."""
    images: list[dict] = []
    counts: Counter = Counter()
    seen_images = seen_annotations = 0
    for key, element in iter_top_level(path, {"images", "annotations"}):
        if key == "annotations":
            where = f"annotations[{seen_annotations}]"
            seen_annotations += 1
            if not isinstance(element, dict):
                raise _bad(path, where, "an object", element)
            image_id = element.get("image_id")
            if isinstance(image_id, bool) or not isinstance(image_id, int):
                raise _bad(path, f"{where}.image_id", "an integer image id", image_id)
            counts[image_id] += 1
        elif key == "images":
            where = f"images[{seen_images}]"
            seen_images += 1
            if not isinstance(element, dict):
                raise _bad(path, where, "an object", element)
            image_id = element.get("id")
            if isinstance(image_id, bool) or not isinstance(image_id, int):
                raise _bad(path, f"{where}.id", "an integer", image_id)
            for name in image_fields:
                value = element.get(name)
                if name == "id":
                    continue
                if value is None and name not in required:
                    continue
                if not isinstance(value, str) or not value:
                    raise _bad(path, f"{where}.{name}", "a non-empty string", value)
            images.append({f: element.get(f) for f in image_fields})
    if seen_images == 0:
        raise LayoutError(f"{path}: no 'images' array (or an empty one): a COCO-format annotation file lists its "
                          "images; re-download it or check that this is the right file")
    return images, counts
