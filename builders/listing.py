"""Listing image files of a raw tree: a directory walk, or a listing file instead of the walk.

On network file systems (NFS, Lustre) listing 1.28M files takes minutes per build; a listing file
(`find train -name '*.JPEG' > train.txt`, paths relative to the source folder, one per line) makes
enumeration a sequential read. A listed file that does not exist becomes a "missing file" reject at
load time, like any file that disappears between planning and writing.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path

from .records import LayoutError

log = logging.getLogger(__name__)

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


def _utf8(name: str) -> bool:
    """File names become ids, tar member names and Parquet strings: all UTF-8. A name that is not (bytes
    the file system decoded with surrogate escapes) cannot be stored."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _is_dir(entry: os.DirEntry) -> bool:
    try:
        return entry.is_dir()
    except OSError:  # a symlink loop (ELOOP) or a vanished entry: not a folder to descend into
        return False


class _Skipped:
    """Counts names left out of a listing, reported once per listing."""

    def __init__(self, folder: Path, what: str = "file"):
        self.folder, self.what, self.names = folder, what, []

    def add(self, name: str) -> None:
        self.names.append(name)

    def report(self) -> None:
        if self.names:
            log.warning("skipped %d %s name(s) under %s that are not UTF-8 (first: %r); rename them to keep them",
                        len(self.names), self.what, self.folder, self.names[0])


def image_names(folder: Path) -> list[str]:
    """Sorted names of the image files directly inside `folder`. Anything that is not a folder counts (a
    FIFO or a link to a device named .JPEG is listed, and rejected with its reason when read)."""
    skipped = _Skipped(folder)
    names = []
    for e in os.scandir(folder):
        if not e.name.lower().endswith(IMAGE_EXTS) or _is_dir(e):
            continue
        if _utf8(e.name):
            names.append(e.name)
        else:
            skipped.add(e.name)
    skipped.report()
    return sorted(names)


def class_folders(folder: Path, warn: bool = True) -> list[str]:
    """Sorted names of the folders directly inside `folder` (class folders). A name that is not UTF-8 cannot
    become a label or an id: it is skipped with one warning, like such file names."""
    skipped = _Skipped(folder, "folder")
    names = []
    for e in os.scandir(folder):
        if not _is_dir(e):
            continue
        if _utf8(e.name):
            names.append(e.name)
        else:
            skipped.add(e.name)
    if warn:
        skipped.report()
    return sorted(names)


def walk_images(folder: Path) -> Iterator[str]:
    """Paths (relative to `folder`, sorted) of the image files anywhere below `folder`. Symlinked folders
    are followed once: a folder already visited (same device and inode, e.g. a link back up the tree) is not
    entered again, so a symlink loop ends the walk instead of raising ELOOP."""
    stack = [""]
    found = []
    skipped = _Skipped(folder)
    try:
        st = os.stat(folder)
        seen = {(st.st_dev, st.st_ino)}
    except OSError:
        seen = set()
    while stack:
        rel = stack.pop()
        try:
            entries = list(os.scandir(folder / rel if rel else folder))
        except OSError as exc:
            log.warning("cannot list %s (%s); skipped", folder / rel, exc.strerror or exc)
            continue
        for e in entries:
            path = f"{rel}/{e.name}" if rel else e.name
            if not _utf8(e.name):
                skipped.add(path)
                continue
            if _is_dir(e):
                try:
                    st = e.stat()
                except OSError:
                    continue
                if (st.st_dev, st.st_ino) not in seen:
                    seen.add((st.st_dev, st.st_ino))
                    stack.append(path)
            elif e.name.lower().endswith(IMAGE_EXTS):
                found.append(path)
    skipped.report()
    found.sort()
    yield from found
