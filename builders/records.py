"""What flows between the stages: a `Record` (one candidate image and its provenance), its payload
(file bytes, a decoded image, or a `Reject` saying why it could not be read), and the two errors a
person gets: `BuildError` (bad input to a build) and `LayoutError` (a raw tree missing something).

Every stage imports these from here, never from `sources/`: the readers sit at the top of the flow
(reader -> plan -> content checks -> shard writer -> catalog) and nothing below reaches back up.
"""

from __future__ import annotations

import dataclasses
import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slotmim_core.errors import UserError
from slotmim_core.images import Payload, Reject  # noqa: F401 - the image codec's types, owned by the core


class BuildError(UserError):
    """A problem with the user's input: one line, exit code 2, nothing written."""


class LayoutError(BuildError):
    """The raw tree of a source is missing something; the message is one line for a person (a BuildError, so
    it reaches the build's caller as it is)."""


@dataclass(slots=True)
class Record:
    id: str  # "<source>/<source key>", stable across machines and runs
    source: str
    source_split: str
    source_path: str  # relative to the data root
    label: str | None = None
    label_index: int | None = None
    video_uid: str | None = None
    frame_time_s: float | None = None
    frame_index: int | None = None
    num_objects: int | None = None
    # Source-specific metadata (caption, url, COCO image id, ...): stored in the sample's JSON and
    # in the catalog's `meta` column as a JSON string.
    meta: dict[str, Any] | None = None

    def to_row(self) -> dict[str, Any]:
        row = dataclasses.asdict(self)
        row["meta"] = json.dumps(self.meta, sort_keys=True) if self.meta else None
        return row

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> "Record":
        kwargs = {f.name: row.get(f.name) for f in dataclasses.fields(cls)}
        if isinstance(kwargs["meta"], str):
            kwargs["meta"] = json.loads(kwargs["meta"])
        return cls(**kwargs)


RECORD_FIELDS = tuple(f.name for f in dataclasses.fields(Record))




# No image a build should store is this large; a bigger "image" is a mistake (a video, a disk image) that
# would otherwise be read whole into a worker's memory.
MAX_FILE_BYTES = 1 << 30


def read_file(path: Path, max_bytes: int = MAX_FILE_BYTES) -> bytes | Reject:
    """The bytes of the regular file at ``path`` (symlinks followed), or a Reject saying why not.

    Only regular files are read: a FIFO would block the worker forever and a device (a link to /dev/zero)
    never ends, so the file is opened non-blocking, checked with fstat, and read up to the size that fstat
    gave (a file that grows meanwhile is read as it was)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        return Reject("missing file", str(path))
    except OSError as exc:
        return Reject("unreadable file", f"{path}: {exc.strerror or exc}")
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            return Reject("not a regular file", f"{path}: {_kind(st.st_mode)}")
        if st.st_size > max_bytes:
            return Reject("file too large", f"{path}: {st.st_size:,} bytes (limit {max_bytes:,})")
        chunks, left = [], st.st_size
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 24))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
        return b"".join(chunks)
    except OSError as exc:
        return Reject("unreadable file", f"{path}: {exc.strerror or exc}")
    finally:
        os.close(fd)


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder")):
        if test(mode):
            return name
    return "not a regular file"


def stamp(data_root: Path, rec: Record, stats: dict) -> tuple:
    """(path, size, mtime_ns, member offset) of the file a record is read from; `stats` caches one stat per
    path (the frames of a video, the members of a tar share one)."""
    path = rec.source_path
    st = stats.get(path)
    if st is None:
        try:
            s = os.stat(data_root / path)
            st = (s.st_size, s.st_mtime_ns)
        except OSError:
            st = (-1, -1)
        stats[path] = st
    offset = (rec.meta or {}).get("member_offset")
    return (path, st[0], st[1], -1 if offset is None else int(offset))
