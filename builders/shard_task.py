"""What one shard's work is (`ShardTask` -> `run_shard` -> `ShardResult`): one worker writes one whole shard, its
catalog part and its rejects part. The catalog part is written last, and its presence (with the tar at the
recorded size) is what marks the shard as complete (`completed_shard`). Where the work runs is `runner.py`'s
business: `run_shard` is a task function of its engines (`run_shard(task, progress)`).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from slotmim_core.atomic import temp_path

from . import images, schemas
from .records import Record, Reject, stamp
from .runner import ProgressFn
from .shards import ShardWriter


def shard_name(index: int) -> str:
    return f"{index:06d}.tar"


@dataclass
class ShardTask:
    index: int
    name: str
    first_key: int
    records: list[Record]
    readers: dict[str, Any]  # reader name -> a fresh Source instance (pickled to the worker)
    data_root: str
    max_side: int
    quality: int
    decode_check: bool
    shard_dir: str
    parts_dir: str
    # Write the shard's images in a fixed pseudo-random order (by a hash of each id) instead of the
    # order the readers produce them: for shards laid out by locality (Ego4D: runs of whole videos in
    # time order), so that a loader reading a shard sequentially does not get one video at a time.
    shuffle: bool = False


def write_order(record_id: str) -> bytes:
    """The position of an image in a shuffled shard: a hash of its id (independent of workers and runs)."""
    return hashlib.blake2b(record_id.encode(), digest_size=8, person=b"shard-order").digest()


@dataclass
class ShardResult:
    index: int
    name: str
    count: int
    bytes: int
    sha256: str
    rejects: dict[str, int] = field(default_factory=dict)  # reason -> count
    passthrough: int = 0
    seconds: float = 0.0
    skipped: bool = False
    kept_by_source: dict[str, int] = field(default_factory=dict)
    rejected_by_source: dict[str, int] = field(default_factory=dict)

    inputs: str = ""  # inputs_digest() of the records' files when the shard was written

    def meta(self) -> dict:
        return {"index": self.index, "name": self.name, "count": self.count, "bytes": self.bytes,
                "sha256": self.sha256, "rejects": self.rejects, "passthrough": self.passthrough,
                "kept_by_source": self.kept_by_source, "rejected_by_source": self.rejected_by_source,
                "inputs": self.inputs}


def inputs_digest(data_root: str | Path, records: list[Record], stats: dict | None = None) -> str:
    """A digest of (id, size, mtime_ns) of the files a shard's records are read from: a file changed after a
    build (same name, other bytes) changes it, so a rerun redoes exactly the shards whose inputs changed."""
    stats = {} if stats is None else stats
    h = hashlib.blake2b(digest_size=16)
    root = Path(data_root)
    for rec in records:
        path, size, mtime_ns, offset = stamp(root, rec, stats)
        h.update(f"{rec.id}\0{path}\0{size}\0{mtime_ns}\0{offset}\n".encode("utf-8", "surrogateescape"))
    return h.hexdigest()


def part_path(parts_dir: Path, index: int, kind: str = "") -> Path:
    return Path(parts_dir) / f"{index:06d}{'.' + kind if kind else ''}.parquet"


def run_shard(task: ShardTask, progress: ProgressFn) -> ShardResult:
    """Write one whole shard and its catalog + rejects parts, reporting images done to `progress` (the
    engine's). Runs in a worker process."""
    start = time.perf_counter()
    inputs = inputs_digest(task.data_root, task.records)  # before reading: a file changed meanwhile is redone
    writer = ShardWriter(Path(task.shard_dir) / task.name)
    rows, rejects = [], []
    reasons: Counter[str] = Counter()
    kept: Counter[str] = Counter()
    rejected: Counter[str] = Counter()
    passthrough = 0
    keys = {rec.id: task.first_key + i for i, rec in enumerate(task.records)}
    pending = 0
    spool = _Spool(Path(task.shard_dir) / task.name) if task.shuffle else None
    try:
        for rec, payload in _load(task):
            stored = images.process(payload, task.max_side, task.quality, task.decode_check)
            if isinstance(stored, Reject):
                reasons[stored.reason] += 1
                rejected[rec.source] += 1
                rejects.append({"id": rec.id, "source": rec.source, "source_path": rec.source_path,
                                "reason": stored.reason, "detail": stored.detail})
            else:
                key = f"{keys[rec.id]:09d}"
                row = rec.to_row()
                row.update(orig_width=stored.orig_width, orig_height=stored.orig_height,
                           width=stored.width, height=stored.height,
                           sha256=hashlib.sha256(stored.data).hexdigest())
                # Every key in every sample, null where a source has no value: readers that infer one schema
                # from the first samples (Hugging Face `datasets`) then keep num_objects and meta for all rows.
                sidecar = {k: v for k, v in row.items() if k != "meta"}
                sidecar["meta"] = rec.meta or None
                side = json.dumps(sidecar, sort_keys=True).encode()
                row.update(shard=task.name, key=key, size=len(stored.data))
                if spool is not None:
                    spool.add(write_order(rec.id), stored.data, side, row)
                else:
                    row["offset"] = writer.add(key, stored.data, side)
                rows.append(row)
                kept[rec.source] += 1
                passthrough += stored.passthrough
            pending += 1
            if pending >= 16:
                progress(pending)
                pending = 0
        if spool is not None:
            rows = spool.write_to(writer)
        nbytes, digest = writer.finish()
    except BaseException:
        writer.abort()
        raise
    finally:
        if spool is not None:
            spool.close()
    progress(pending)
    result = ShardResult(task.index, task.name, len(rows), nbytes, digest, dict(reasons), passthrough,
                         time.perf_counter() - start, kept_by_source=dict(kept), rejected_by_source=dict(rejected),
                         inputs=inputs)
    schemas.write_table(rejects, schemas.REJECTS, part_path(task.parts_dir, task.index, "rejects"))
    # The catalog part is written last: its presence is what marks the shard as complete.
    schemas.write_table(rows, schemas.CATALOG, part_path(task.parts_dir, task.index),
                        metadata={"shard": json.dumps(result.meta())})
    return result


class _Spool:
    """Stored images on their way to a shuffled shard: appended to a temporary file beside the shard as
    they come (memory holds only offsets and rows), then copied into the tar in `write_order`."""

    def __init__(self, shard_path: Path):
        self.path = temp_path(shard_path.with_name(shard_path.name + ".spool"))
        self.file = open(self.path, "w+b")
        self.entries: list[tuple[bytes, int, int, int, dict]] = []

    def add(self, order: bytes, data: bytes, sidecar: bytes, row: dict) -> None:
        pos = self.file.tell()
        self.file.write(data)
        self.file.write(sidecar)
        self.entries.append((order, pos, len(data), len(sidecar), row))

    def write_to(self, writer: ShardWriter) -> list[dict]:
        """Copy every image into the tar in write order; the catalog rows in that order, offsets set."""
        rows = []
        for _, pos, n_data, n_side, row in sorted(self.entries, key=lambda e: (e[0], e[4]["key"])):
            self.file.seek(pos)
            data = self.file.read(n_data)
            row["offset"] = writer.add(row["key"], data, self.file.read(n_side))
            rows.append(row)
        return rows

    def close(self) -> None:
        self.file.close()
        self.path.unlink(missing_ok=True)


def _load(task: ShardTask):
    """Payloads of a shard's records, reader by reader (in order of first appearance in the plan)."""
    by_source: dict[str, list[Record]] = {}
    for rec in task.records:
        by_source.setdefault(rec.source, []).append(rec)
    for name, recs in by_source.items():
        src = task.readers[name]
        yield from src.load(Path(task.data_root) / src.dirname, recs)


def completed_shard(parts_dir: Path, shard_dir: Path, index: int, name: str,
                    inputs: str | None = None) -> ShardResult | None:
    """The result of a shard an earlier run finished, or None when it must be (re)written: also when
    `inputs` (the current inputs_digest of its records) differs from the one it was written from."""
    part = part_path(parts_dir, index)
    if not part.exists() or not part_path(parts_dir, index, "rejects").exists():
        return None
    try:
        meta = json.loads(pq.read_schema(part).metadata[b"shard"])
        result = ShardResult(index, name, meta["count"], meta["bytes"], meta["sha256"], meta["rejects"],
                             meta["passthrough"], 0.0, skipped=True, kept_by_source=meta["kept_by_source"],
                             rejected_by_source=meta["rejected_by_source"], inputs=meta.get("inputs", ""))
    except (OSError, KeyError, TypeError, ValueError, pa.ArrowException):
        return None  # unreadable or written by an older version: redo the shard
    if inputs is not None and result.inputs != inputs:
        return None  # an input file changed since the shard was written
    tar = Path(shard_dir) / name
    if not tar.exists() or tar.stat().st_size != result.bytes:
        return None
    return result
