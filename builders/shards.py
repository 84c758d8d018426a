"""Webdataset tar shards with known member offsets, written under a temporary name.

Headers are deterministic (fixed mtime, owner and mode), so the same plan always gives byte-identical
shards: an interrupted and resumed build ends with the same checksums as an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import io
import os
import tarfile
from pathlib import Path

from slotmim_core.atomic import fsync_dir, temp_path

MTIME = 946684800  # 2000-01-01: fixed so shard bytes depend on content only


class ShardWriter:
    """Writes `<key>.jpg` + `<key>.json` pairs; `add` returns the data offset of the image."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.tmp = temp_path(self.path)
        self._file = open(self.tmp, "wb")
        self._tar = tarfile.TarFile(fileobj=self._file, mode="w", format=tarfile.USTAR_FORMAT)
        self.count = 0

    def _member(self, name: str, data: bytes) -> int:
        info = tarfile.TarInfo(name)
        info.size = len(data)
        info.mtime = MTIME
        info.mode = 0o644
        info.uname = info.gname = ""
        header_at = self._tar.offset
        self._tar.addfile(info, io.BytesIO(data))
        return header_at + tarfile.BLOCKSIZE  # ustar: one header block per member

    def add(self, key: str, image: bytes, sidecar: bytes) -> int:
        offset = self._member(f"{key}.jpg", image)
        self._member(f"{key}.json", sidecar)
        self.count += 1
        return offset

    def finish(self) -> tuple[int, str]:
        """Close, fsync and rename into place; returns (bytes, sha256) of the finished shard."""
        self._tar.close()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        size, digest = file_digest(self.tmp)
        os.replace(self.tmp, self.path)
        fsync_dir(self.path.parent)
        return size, digest

    def abort(self) -> None:
        try:
            self._file.close()
        finally:
            self.tmp.unlink(missing_ok=True)


def file_digest(path: Path, chunk: int = 1 << 20) -> tuple[int, str]:
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
            size += len(block)
    return size, h.hexdigest()
