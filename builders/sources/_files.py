"""Listing image files of a raw tree: a directory walk, or a listing file instead of the walk.

On network file systems (NFS, Lustre) listing 1.28M files takes minutes per build; a listing file
(`find train -name '*.JPEG' > train.txt`, paths relative to the source folder, one per line) makes
enumeration a sequential read. A listed file that does not exist becomes a "missing file" reject at
load time, like any file that disappears between planning and writing.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

from .base import LayoutError

IMAGE_EXTS = (".jpeg", ".jpg", ".png")
_EXT_VARIANTS = tuple({v for e in IMAGE_EXTS for v in (e, e.upper(), e.capitalize(), e[:2].upper() + e[2:])})


def listing_path(root: Path, options: dict, source: str) -> Path | None:
    value = options.get("listing")
    if not value:
        return None
    path = Path(value) if Path(value).is_absolute() else root / value
    if not path.is_file():
        raise LayoutError(f"source '{source}': listing file {path} (option `listing`) does not exist; "
                          "write it with `find <split> -type f > FILE` inside the source folder, or drop the option")
    return path


def read_listing(path: Path, prefix: str) -> list[str]:
    """Lines of the listing under `prefix/` (the split folder), with the prefix removed, in file order
    (deterministic; sampling ranks by id, so order does not matter). One read and list comprehensions:
    this is on the 4M-record planning path."""
    want = prefix.rstrip("/") + "/"
    n = len(want)
    with open(path, encoding="utf-8") as f:
        lines = f.read().splitlines()
    if any(line.startswith("./") for line in lines[:100]):
        lines = [line[2:] if line.startswith("./") else line for line in lines]
    out = [line[n:].rstrip() for line in lines if line.startswith(want) and line.rstrip().endswith(_EXT_VARIANTS)]
    del lines
    return out


def image_names(folder: Path) -> list[str]:
    """Sorted names of the image files directly inside `folder`."""
    return sorted(e.name for e in os.scandir(folder) if e.name.lower().endswith(IMAGE_EXTS) and e.is_file())


def walk_images(folder: Path) -> Iterator[str]:
    """Paths (relative to `folder`, sorted) of the image files anywhere below `folder`."""
    stack = [""]
    found = []
    while stack:
        rel = stack.pop()
        for e in os.scandir(folder / rel if rel else folder):
            path = f"{rel}/{e.name}" if rel else e.name
            if e.is_dir():
                stack.append(path)
            elif e.name.lower().endswith(IMAGE_EXTS):
                found.append(path)
    found.sort()
    yield from found
