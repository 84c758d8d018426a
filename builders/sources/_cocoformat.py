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

from .base import LayoutError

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
        data = self.file.read(CHUNK)
        if not data:
            self.eof = True
            self.text = self.text[self.pos:] + self.decoder.decode(b"", final=True)
        else:
            self.text = self.text[self.pos:] + self.decoder.decode(data)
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
    asked for are decoded and dropped one at a time."""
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
                        buf.pos += 1
                        if c == "]":
                            break
                        if c != ",":
                            buf.fail("expected ',' or ']' in an array")
            else:
                yield key, buf.value()
            c = buf.skip_ws()
            buf.pos += 1
            if c == "}":
                return
            if c != ",":
                buf.fail("expected ',' or '}'")
    finally:
        buf.close()


def read_images_and_counts(path: Path, image_fields: tuple[str, ...]) -> tuple[list[dict], Counter]:
    """The `images` list (only `image_fields` of each entry) and the number of `annotations` per
    image id. Annotations of every kind count, crowd regions included (COCO's 7.3 objects per image
    of the paper's Table 1 is 860,001 instances / 118,287 images)."""
    images: list[dict] = []
    counts: Counter = Counter()
    for key, element in iter_top_level(path, {"images", "annotations"}):
        if key == "annotations":
            counts[element["image_id"]] += 1
        elif key == "images":
            images.append({f: element.get(f) for f in image_fields})
    return images, counts
