"""Content hashes of a plan's images: SHA-256 of the file bytes, SHA-256 of the decoded pixels, and a
64-bit perceptual hash (pHash), computed by the runner's engines and cached across builds.

Hashes are cached in a Parquet file (`schemas.HASH_CACHE`), keyed by path, size, mtime and tar
offset, so a resumed or re-sized build reads each file once. Only readers whose payloads are file
bytes (`Source.payload_kind == "bytes"`) are hashed; decoded frames and renders are not.
"""

from __future__ import annotations

import functools
import hashlib
import io
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import runner, schemas
from .records import Record, read_file, stamp

log = logging.getLogger(__name__)

CHUNK = 512
MIN_POOL = 20_000  # fewer records are hashed in the calling process (a pool costs ~1 s per worker)
HASH_NAMES = {"bytes": "sha256 of the original file bytes", "pixels": "sha256 of the decoded upright RGB pixels"}
PHASH_NAME = "pHash: 64-bit DCT hash of the 32x32 grey image"
CACHE_COLUMNS = tuple(schemas.HASH_CACHE.names)

# ------------------------------------------------------------------------------------------- pHash

@functools.cache
def _dct_matrix(n: int = 32) -> np.ndarray:
    k = np.arange(n)[:, None]
    x = np.arange(n)[None, :]
    m = np.cos(np.pi * (2 * x + 1) * k / (2 * n)) * np.sqrt(2.0 / n)
    m[0] /= np.sqrt(2.0)
    return m


def phash(img) -> int:
    """64-bit perceptual hash: 8x8 lowest DCT frequencies of the 32x32 grey image vs their median."""
    from PIL import Image

    dct = _dct_matrix(32)
    grey = np.asarray(img.convert("L").resize((32, 32), Image.Resampling.BILINEAR), dtype=np.float64)
    low = (dct @ grey @ dct.T)[:8, :8].ravel()
    bits = low > np.median(low[1:])  # the DC term would dominate the median
    return int(np.packbits(bits).view(">u8")[0])


def _decode(data: bytes, small: bool = False):
    from PIL import Image, ImageOps

    img = Image.open(io.BytesIO(data))
    if small:  # pHash looks at 32x32: let libjpeg decode at up to 1/8 scale (DCT scaling)
        img.draft("L", (64, 64))
    img.load()
    return ImageOps.exif_transpose(img)


def hash_payload(data: bytes, want_bytes: bool, want_pixels: bool, want_phash: bool):
    """(sha256 of the bytes, sha256 of the pixels, pHash), each None when not wanted or undecodable."""
    sha = hashlib.sha256(data).digest() if want_bytes else None
    pix = ph = None
    if want_pixels or want_phash:
        try:
            img = _decode(data, small=not want_pixels)
            if want_pixels:
                rgb = img.convert("RGB")
                pix = hashlib.sha256(f"{rgb.size[0]}x{rgb.size[1]}:".encode() + rgb.tobytes()).digest()
            if want_phash:
                ph = phash(img)
        except Exception:  # any decoder failure (PIL's plugins raise anything on hostile bytes)
            pass  # undecodable: no hash; the image stage rejects it later with a reason
    return sha, pix, ph


# ------------------------------------------------------------------------------------------- jobs

@dataclass
class HashJob:
    reader: Any  # a fresh Source whose load() yields the bytes; None: plain files (evaluation images)
    data_root: str
    records: list[Record]
    cached: dict[str, tuple]  # id -> cache row (path, size, mtime_ns, offset, sha, pix, phash)
    want: tuple[bool, bool, bool]


def run_hash_job(job: HashJob, progress: runner.ProgressFn) -> list[tuple]:
    """Rows (id, path, size, mtime_ns, offset, sha, pix, phash) for the job's records (a task of the runner's
    engines: the count done goes to `progress`)."""
    data_root = Path(job.data_root)
    want_bytes, want_pixels, want_phash = job.want
    stats: dict = {}
    out, todo = [], []
    for rec in job.records:
        file_stamp = stamp(data_root, rec, stats)
        hit = job.cached.get(rec.id)
        if hit and tuple(hit[:4]) == file_stamp and (not want_bytes or hit[4] is not None) and \
                (not want_pixels or hit[5] is not None) and (not want_phash or hit[6] is not None):
            out.append((rec.id, *hit))
        else:
            todo.append((rec, file_stamp))
    if todo:
        stamps = {rec.id: stamp for rec, stamp in todo}
        recs = [rec for rec, _ in todo]
        if job.reader is None:
            loaded = ((rec, read_file(data_root / rec.source_path)) for rec in recs)
        else:
            loaded = job.reader.load(data_root / job.reader.dirname, recs)
        for rec, payload in loaded:
            if isinstance(payload, (bytes, bytearray)):
                sha, pix, ph = hash_payload(bytes(payload), want_bytes, want_pixels, want_phash)
            else:  # a Reject (missing, unreadable): no hash, the build reports it
                sha = pix = ph = None
            out.append((rec.id, *stamps[rec.id], sha, pix, ph))
    progress(len(out))
    return out


# ------------------------------------------------------------------------------------------ cache

def read_cache(path: Path) -> dict[str, tuple]:
    if not path.is_file():
        return {}
    try:
        cols = pq.read_table(path).to_pydict()
        rows = zip(*(cols[c] for c in CACHE_COLUMNS))
    except (OSError, KeyError, pa.ArrowException):
        log.info("hash cache %s is unreadable; hashing again", path)
        return {}  # a broken cache is only a slower build
    return {r[0]: tuple(r[1:]) for r in rows}


def write_cache(path: Path, rows: dict[str, tuple]) -> None:
    ids = sorted(rows)
    cols: dict[str, list] = {"id": ids}
    for i, name in enumerate(CACHE_COLUMNS[1:]):
        cols[name] = [rows[k][i] for k in ids]
    schemas.write_table(pa.table(cols, schema=schemas.HASH_CACHE), schemas.HASH_CACHE, path)


def compute_hashes(records: list[Record], readers: dict[str, Any], data_root: Path,
                   want: tuple[bool, bool, bool], workers: int, cache_path: Path | None,
                   advance: runner.ProgressFn | None = None, chunk: int = CHUNK,
                   min_pool: int = MIN_POOL, engine: str = "auto") -> dict[str, tuple]:
    """id -> row (path, size, mtime_ns, tar offset, sha256 of bytes, sha256 of pixels, phash); the
    hashes are None when not asked for or unreadable (see `column`). `readers[name]` is the reader of
    the records of that source; a source missing from it is read as plain files. One dict serves as
    result and cache, so a 4M plan holds one row per image."""
    cache = read_cache(cache_path) if cache_path else {}
    jobs = []
    by_source: dict[str, list[Record]] = {}
    for rec in records:
        by_source.setdefault(rec.source, []).append(rec)
    for name, recs in by_source.items():
        src = readers.get(name)
        for i in range(0, len(recs), chunk):
            part = recs[i:i + chunk]
            jobs.append(HashJob(src.fresh() if src is not None else None, str(data_root), part,
                                {r.id: cache[r.id] for r in part if r.id in cache}, want))
    if len(jobs) <= 2 or len(records) < min_pool:
        workers = 1
    for rows in runner.run(run_hash_job, jobs, workers=workers, engine=engine, on_progress=advance):
        for r in rows:
            cache[r[0]] = r[1:]
    del jobs
    if cache_path is not None:
        write_cache(cache_path, cache)
    return cache


class column:
    """A read-only view of one hash of `compute_hashes` rows: column(rows, "sha256").get(id)."""

    INDEX = {"sha256": 4, "pixels_sha256": 5, "phash": 6}

    def __init__(self, rows: dict[str, tuple], name: str):
        self.rows, self.i = rows, self.INDEX[name]

    def get(self, key: str, default=None):
        row = self.rows.get(key)
        return default if row is None else row[self.i]
