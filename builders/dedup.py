"""Duplicates across sources, between sampling and shard planning.

Three kinds, each reported per source in build.json (`sources.<name>.removed_as_duplicate_of`) and
row by row in `duplicates.parquet` next to the catalog:

* **same file** (no I/O): records of different sources that read the same file count once, the record
  of the earlier recipe component winning. LVIS images are COCO-2017 files (LVIS image id = COCO image
  id, resolved to `coco/<split>/<file>`), so in DetSoup an LVIS image already in COCO+ is removed as a
  duplicate of `coco`. Runs before `--size`, so the pool a size is cut from does not depend on it.
* **exact** (recipe `[dedup] exact = "bytes"`): SHA-256 of the original file bytes (for CC12M, the
  member's bytes inside its tar). Bytes, not decoded pixels, by default because (1) it is a read-only
  pass with no decode (a 640x480 JPEG: ~8,000/s/core for the bytes, ~120/s for the pixels), (2) it does not depend on the JPEG decoder's
  version or options, so two machines agree, and (3) it is the same key as the catalog's `sha256`
  for images stored byte for byte. Byte-identical files are what a re-hosted copy of a photo usually
  is (Flickr originals in both Open Images and Objects365); copies that were re-encoded differ in bytes
  *and* pixels, which is what the perceptual pass below is for. `exact = "pixels"` hashes the decoded,
  upright RGB pixels instead (also catches a copy whose metadata was stripped), at decode cost.
* **near** (`near_duplicates = "report"` or `"remove"`, or `builders build --near-dups`): a 64-bit
  DCT perceptual hash (pHash of the 32x32 grey image) and all pairs within `near_max_distance` bits,
  found by multi-index hashing (split the hash into distance+1 blocks: a pair within the distance
  agrees exactly on at least one block). Pairs go to `near_duplicates.parquet`; only "remove" drops
  the later-ranked image of each cross-source pair.

Within one source nothing is removed (ImageNet's own duplicates belong to ImageNet); exact pairs inside
a source are counted. Between two records of different sources the one with the lower sampling rank is
kept. Because that decision depends only on lower-ranked records, and `--size N` keeps the N lowest
ranks, a smaller build stays a subset of a larger one after dedup.

Hashes are cached in `<build>/.content-hashes.parquet`, keyed by path, size, mtime and tar offset, so a
resumed or re-sized build reads each file once.
"""

from __future__ import annotations

import hashlib
import io
import multiprocessing as mp
import os
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .sampling import Ranked, gc_paused, order_by_rank
from .sources import Record, Source, get_source

EXACT_KINDS = ("bytes", "pixels", "off")
NEAR_MODES = ("off", "report", "remove")
CONFIG_KEYS = ("same_file", "exact", "near_duplicates", "near_max_distance")
HASH_NAMES = {"bytes": "sha256 of the original file bytes", "pixels": "sha256 of the decoded upright RGB pixels"}
PHASH_NAME = "pHash: 64-bit DCT hash of the 32x32 grey image"
CHUNK = 512
MIN_POOL = 20_000  # fewer records are hashed in the main process


class DedupError(ValueError):
    """A bad [dedup] table or option; one line."""


@dataclass(frozen=True)
class DedupConfig:
    same_file: bool = True
    exact: str = "off"
    near_duplicates: str = "off"
    near_max_distance: int = 3

    @classmethod
    def from_recipe(cls, table: dict[str, Any], near: str | None = None,
                    near_max_distance: int | None = None) -> "DedupConfig":
        unknown = sorted(set(table) - set(CONFIG_KEYS))
        if unknown:
            raise DedupError(f"[dedup] has unknown key {unknown[0]!r}; known: {', '.join(CONFIG_KEYS)}")
        cfg = cls(same_file=bool(table.get("same_file", True)), exact=table.get("exact", "off"),
                  near_duplicates=near or table.get("near_duplicates", "off"),
                  near_max_distance=int(near_max_distance if near_max_distance is not None
                                        else table.get("near_max_distance", 3)))
        if cfg.exact not in EXACT_KINDS:
            raise DedupError(f"[dedup] exact = {cfg.exact!r}; expected one of {', '.join(EXACT_KINDS)}")
        if cfg.near_duplicates not in NEAR_MODES:
            raise DedupError(f"near duplicates {cfg.near_duplicates!r}; expected one of {', '.join(NEAR_MODES)}")
        if not 0 <= cfg.near_max_distance <= 16:
            raise DedupError(f"near-duplicate distance {cfg.near_max_distance}; expected 0..16 bits of 64")
        return cfg


def removal(rec: Record, kept: Record, kind: str, distance: int | None = None) -> dict:
    return {"id": rec.id, "source": rec.source, "source_path": rec.source_path, "kind": kind,
            "duplicate_of": kept.id, "duplicate_of_source": kept.source, "duplicate_of_path": kept.source_path,
            "distance": distance}


# ------------------------------------------------------------------------------------ same file (planning)

def merge_components(chosen: list[Ranked], same_file: bool = True, readers: list[Source] | None = None):
    """Union of the per-component samples (each a `sampling.Ranked`), in (rank, id) order, and the
    same-file removals as (rank, removal row).

    The same id from two components is one record (nothing to report). With `same_file`, a record
    reading a file that a record of another source from an earlier component already reads is removed
    as its duplicate. `readers` (the source of each component) limits the bookkeeping to what can
    collide: ids only for a source named by two components, paths only for components whose sources
    read the same top folder (`Source.reads_dirs`, default its own dirname; LVIS reads coco/)."""
    removed: list[tuple[int, dict]] = []
    if len(chosen) == 1:
        return chosen[0], removed
    n = len(chosen)
    if readers is None:
        check_id = check_path = [True] * n
    else:
        names = [r.name for r in readers]
        dirs = [set(getattr(r, "reads_dirs", None) or (r.dirname,)) for r in readers]
        check_id = [names.count(names[i]) > 1 for i in range(n)]
        check_path = [any(names[j] != names[i] and dirs[i] & dirs[j] for j in range(n)) for i in range(n)]
    seen_ids: set[str] = set()
    by_path: dict[str, Record] = {}
    ranks, records = [], []
    for comp, cid, cpath in zip(chosen, check_id, check_path):
        if not cid and not (cpath and same_file):
            ranks.append(comp.ranks)
            records += comp.records
            continue
        keep = np.ones(len(comp), dtype=bool)
        for i, rec in enumerate(comp.records):
            if cid:
                if rec.id in seen_ids:
                    keep[i] = False
                    continue
                seen_ids.add(rec.id)
            if cpath and same_file:
                first = by_path.setdefault(rec.source_path, rec)
                if first is not rec and first.source != rec.source:
                    removed.append((int(comp.ranks[i]), removal(rec, first, "same file")))
                    keep[i] = False
                    continue
            records.append(rec)
        ranks.append(comp.ranks[keep])
    del by_path, seen_ids
    all_ranks = np.concatenate(ranks) if ranks else np.zeros(0, dtype=np.uint64)
    return order_by_rank(all_ranks, records), removed


# ------------------------------------------------------------------------------------------ hashing

_DCT = None


def _dct_matrix(n: int = 32) -> np.ndarray:
    k = np.arange(n)[:, None]
    x = np.arange(n)[None, :]
    m = np.cos(np.pi * (2 * x + 1) * k / (2 * n)) * np.sqrt(2.0 / n)
    m[0] /= np.sqrt(2.0)
    return m


def phash(img) -> int:
    """64-bit perceptual hash: 8x8 lowest DCT frequencies of the 32x32 grey image vs their median."""
    global _DCT
    if _DCT is None:
        _DCT = _dct_matrix(32)
    from PIL import Image

    grey = np.asarray(img.convert("L").resize((32, 32), Image.Resampling.BILINEAR), dtype=np.float64)
    low = (_DCT @ grey @ _DCT.T)[:8, :8].ravel()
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
        except Exception:  # undecodable: the image stage rejects it later with a reason
            pass
    return sha, pix, ph


@dataclass
class HashJob:
    source: str | None  # reader name; None: a plain file (evaluation images)
    options: dict
    data_root: str
    records: list[Record]
    cached: dict[str, tuple]  # id -> cache row (path, size, mtime_ns, offset, sha, pix, phash)
    want: tuple[bool, bool, bool]


def _stamp(data_root: Path, rec: Record, stats: dict) -> tuple:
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


def run_hash_job(job: HashJob) -> list[tuple]:
    """Rows (id, path, size, mtime_ns, offset, sha, pix, phash) for the job's records."""
    data_root = Path(job.data_root)
    want_bytes, want_pixels, want_phash = job.want
    stats: dict = {}
    out, todo = [], []
    for rec in job.records:
        stamp = _stamp(data_root, rec, stats)
        hit = job.cached.get(rec.id)
        if hit and tuple(hit[:4]) == stamp and (not want_bytes or hit[4] is not None) and \
                (not want_pixels or hit[5] is not None) and (not want_phash or hit[6] is not None):
            out.append((rec.id, *hit))
        else:
            todo.append((rec, stamp))
    if not todo:
        return out
    stamps = {rec.id: stamp for rec, stamp in todo}
    recs = [rec for rec, _ in todo]
    if job.source is None:
        from .sources.base import read_file
        loaded = ((rec, read_file(data_root / rec.source_path)) for rec in recs)
    else:
        src = get_source(job.source, job.options)
        loaded = src.load(data_root / src.dirname, recs)
    for rec, payload in loaded:
        if isinstance(payload, (bytes, bytearray)):
            sha, pix, ph = hash_payload(bytes(payload), want_bytes, want_pixels, want_phash)
        else:  # a Reject (missing, unreadable): no hash, the build reports it
            sha = pix = ph = None
        out.append((rec.id, *stamps[rec.id], sha, pix, ph))
    return out


def _ignore_sigint() -> None:
    # Ctrl-C reaches the whole process group: only the main process handles it (and terminates the
    # pool); a worker dying of KeyboardInterrupt would print a traceback and can hang the pool.
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def hashable(src: Source) -> bool:
    """Sources whose payloads are file bytes (not decoded frames or renders)."""
    return type(src).load is Source.load or getattr(src, "payload_kind", None) == "bytes"


CACHE_COLUMNS = ("id", "path", "file_size", "mtime_ns", "member_offset", "sha256", "pixels_sha256", "phash")


def read_cache(path: Path) -> dict[str, tuple]:
    import pyarrow.parquet as pq

    if not path.is_file():
        return {}
    try:
        cols = pq.read_table(path).to_pydict()
    except Exception:
        return {}  # a broken cache is only a slower build
    rows = zip(*(cols[c] for c in CACHE_COLUMNS))
    return {r[0]: tuple(r[1:]) for r in rows}


def write_cache(path: Path, rows: dict[str, tuple]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema([("id", pa.string()), ("path", pa.string()), ("file_size", pa.int64()),
                        ("mtime_ns", pa.int64()), ("member_offset", pa.int64()), ("sha256", pa.binary(32)),
                        ("pixels_sha256", pa.binary(32)), ("phash", pa.uint64())])
    ids = sorted(rows)
    cols = {"id": ids}
    for i, name in enumerate(CACHE_COLUMNS[1:]):
        cols[name] = [rows[k][i] for k in ids]
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(pa.table(cols, schema=schema), tmp, compression="zstd")
    os.replace(tmp, path)


def compute_hashes(records: list[Record], sources: dict[str, Source | None], data_root: Path,
                   want: tuple[bool, bool, bool], workers: int, cache_path: Path | None,
                   advance: Callable[[int], None] | None = None, chunk: int = CHUNK,
                   min_pool: int = MIN_POOL) -> dict[str, tuple]:
    """id -> row (path, size, mtime_ns, tar offset, sha256 of bytes, sha256 of pixels, phash); the
    hashes are None when not asked for or unreadable (see `column`). `sources[name]` is the reader of
    the records of that source; None reads plain files. One dict serves as result and cache, so a 4M
    plan holds one row per image."""
    cache = read_cache(cache_path) if cache_path else {}
    jobs = []
    by_source: dict[str, list[Record]] = {}
    for rec in records:
        by_source.setdefault(rec.source, []).append(rec)
    for name, recs in by_source.items():
        src = sources.get(name)
        for i in range(0, len(recs), chunk):
            part = recs[i:i + chunk]
            jobs.append(HashJob(src.name if src is not None else None, dict(src.options) if src else {},
                                str(data_root), part, {r.id: cache[r.id] for r in part if r.id in cache}, want))
    def take(job: HashJob, rows: list[tuple]) -> None:
        job.records = job.cached = None  # free as we go
        for r in rows:
            cache[r[0]] = r[1:]
        if advance:
            advance(len(rows))

    if workers <= 1 or len(jobs) <= 2 or len(records) < min_pool:  # a pool costs ~1 s per worker to start
        for job in jobs:
            take(job, run_hash_job(job))
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(jobs)), initializer=_ignore_sigint) as pool:
            for job, rows in zip(jobs, pool.imap(run_hash_job, jobs)):
                take(job, rows)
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


# ------------------------------------------------------------------------------------ exact and near

def exact_duplicates(records: list[Record], keys) -> tuple[list[dict], int]:
    """Cross-source removals (later rank removed) and the number of same-source exact pairs."""
    first: dict[bytes, Record] = {}
    removed, within = [], 0
    for rec in records:  # rank order
        key = keys.get(rec.id)
        if key is None:
            continue
        kept = first.setdefault(key, rec)
        if kept is rec:
            continue
        if kept.source == rec.source:
            within += 1
        else:
            removed.append(removal(rec, kept, "exact"))
    return removed, within


def near_pairs(hashes: np.ndarray, max_distance: int, max_group: int = 4096) -> list[tuple[int, int, int]]:
    """(i, j, distance) with i < j for all pairs of 64-bit hashes within `max_distance` bits."""
    n = len(hashes)
    if n < 2:
        return []
    hashes = hashes.astype(np.uint64)
    blocks = max_distance + 1
    edges = np.linspace(0, 64, blocks + 1).round().astype(int)
    found: dict[tuple[int, int], int] = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        mask = np.uint64((1 << int(hi - lo)) - 1)
        keys = (hashes >> np.uint64(lo)) & mask
        order = np.argsort(keys, kind="stable")
        sk = keys[order]
        starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
        ends = np.r_[starts[1:], n]
        for s, e in zip(starts, ends):
            if e - s < 2:
                continue
            idx = np.sort(order[s:e])
            sub = hashes[idx]
            for r0 in range(0, len(idx), max_group):
                rows = sub[r0:r0 + max_group]
                dist = np.bitwise_count(rows[:, None] ^ sub[None, :])
                ii, jj = np.nonzero(dist <= max_distance)
                for a, b in zip(ii.tolist(), jj.tolist()):
                    a += r0
                    if a < b:
                        found[(int(idx[a]), int(idx[b]))] = int(dist[a - r0, b])
    return sorted((i, j, d) for (i, j), d in found.items())


def near_duplicates(records: list[Record], phashes, max_distance: int,
                    remove: bool) -> tuple[list[dict], list[dict]]:
    """Pairs (rows of near_duplicates.parquet) and, with `remove`, the cross-source removals: walking
    in rank order, an image goes when a kept, lower-ranked image of another source is within reach."""
    with_hash = [(i, rec) for i, rec in enumerate(records) if phashes.get(rec.id) is not None]
    if len(with_hash) < 2:
        return [], []
    arr = np.array([phashes.get(rec.id) for _, rec in with_hash], dtype=np.uint64)
    pairs = near_pairs(arr, max_distance)
    rows, partners = [], {}
    for a, b, d in pairs:  # a < b in rank order
        ra, rb = with_hash[a][1], with_hash[b][1]
        rows.append({"id": ra.id, "source": ra.source, "other_id": rb.id, "other_source": rb.source,
                     "distance": d, "cross_source": ra.source != rb.source})
        if ra.source != rb.source:
            partners.setdefault(b, []).append((a, d))
    removed = []
    if remove:
        gone: set[int] = set()
        for b in sorted(partners):
            for a, d in partners[b]:
                if a not in gone:
                    gone.add(b)
                    removed.append(removal(with_hash[b][1], with_hash[a][1], "near", d))
                    break
    return rows, removed


# -------------------------------------------------------------------------------------- the stage

def write_table(rows: list[dict], columns: list[tuple[str, Any]], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema(columns)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(pa.Table.from_pylist(rows, schema=schema), tmp, compression="zstd")
    os.replace(tmp, path)


def _removal_columns():
    import pyarrow as pa
    return [("id", pa.string()), ("source", pa.string()), ("source_path", pa.string()), ("kind", pa.string()),
            ("duplicate_of", pa.string()), ("duplicate_of_source", pa.string()),
            ("duplicate_of_path", pa.string()), ("distance", pa.int32())]


@gc_paused()  # millions of hash rows and no cycles (see sampling.gc_paused)
def content_stage(records: list[Record], sources: dict[str, Source], data_root: Path, cfg: DedupConfig, *,
                  same_file_removed: list[dict], counts: dict[str, dict], out_dir: Path, eval_cache: Path | None,
                  check_leakage: bool, decontaminate: bool, workers: int, reporter=None) -> tuple[list[Record], dict]:
    """Exact/near dedup and the evaluation-leakage check of a plan (records in rank order).

    Returns the records to store (still in rank order) and the build.json fields: dedup, leakage,
    duplicates_removed, warnings. Writes duplicates.parquet, near_duplicates.parquet and
    leakage.parquet into `out_dir`. Updates `counts[source]` with removed_as_duplicate_of,
    decontaminated and planned."""
    from . import leakage

    eval_sets = leakage.find_eval_sets(data_root) if check_leakage else {}
    want = (cfg.exact == "bytes" or bool(eval_sets), cfg.exact == "pixels", cfg.near_duplicates != "off")
    hashed_sources = sorted(n for n, s in sources.items() if hashable(s))
    skipped_sources = sorted(set(sources) - set(hashed_sources))
    removed = list(same_file_removed)
    info: dict[str, Any] = {"dedup": {"same_file": {"enabled": cfg.same_file, "removed": len(same_file_removed)},
                                      "exact": {"hash": HASH_NAMES.get(cfg.exact, "off")},
                                      "near": {"mode": cfg.near_duplicates}},
                            "warnings": []}
    hashes: dict[str, tuple] = {}
    if any(want):
        todo = [r for r in records if r.source in hashed_sources]
        if reporter:
            reporter.phase(f"hashing {len(todo):,} images (dedup / leakage check)", total=len(todo))
        out_dir.mkdir(parents=True, exist_ok=True)
        hashes = compute_hashes(todo, sources, data_root, want, workers, out_dir / ".content-hashes.parquet",
                                reporter.advance if reporter else None)
        if reporter:
            reporter.done()
        if skipped_sources:
            info["dedup"]["not_hashed"] = skipped_sources  # decoded frames/renders: no file bytes

    if cfg.exact != "off":
        exact, within = exact_duplicates(records, column(hashes, "sha256" if cfg.exact == "bytes" else "pixels_sha256"))
        info["dedup"]["exact"].update(removed=len(exact), same_source_pairs_kept=within)
        removed += exact
        gone = {r["id"] for r in exact}
        records = [r for r in records if r.id not in gone]

    leak_rows: list[dict] = []
    if check_leakage:
        index = leakage.eval_hashes(data_root, eval_sets, workers, eval_cache)
        leak_rows, report = leakage.overlap(records, column(hashes, "sha256"), index, eval_sets)
        report["decontaminated"] = decontaminate
        report["not_checked_sources"] = skipped_sources
        if decontaminate and leak_rows:
            gone = {r["id"] for r in leak_rows}
            records = [r for r in records if r.id not in gone]
            for src, n in Counter(r["source"] for r in {r["id"]: r for r in leak_rows}.values()).items():
                counts.setdefault(src, {})["decontaminated"] = n
        report["removed"] = len({r["id"] for r in leak_rows}) if decontaminate else 0
        info["leakage"] = report
        if leak_rows and not decontaminate:
            info["warnings"].append(leakage.warning_text(report))
    else:
        info["leakage"] = {"checked": False}

    near_rows: list[dict] = []
    if cfg.near_duplicates != "off":
        near_rows, near_removed = near_duplicates(records, column(hashes, "phash"),
                                                  cfg.near_max_distance, cfg.near_duplicates == "remove")
        info["dedup"]["near"].update(hash=PHASH_NAME, max_distance=cfg.near_max_distance, pairs=len(near_rows),
                                     cross_source_pairs=sum(r["cross_source"] for r in near_rows),
                                     removed=len(near_removed))
        removed += near_removed
        gone = {r["id"] for r in near_removed}
        records = [r for r in records if r.id not in gone]

    for row in removed:
        entry = counts.setdefault(row["source"], {})
        by = entry.setdefault("removed_as_duplicate_of", {})
        by[row["duplicate_of_source"]] = by.get(row["duplicate_of_source"], 0) + 1
    planned = Counter(r.source for r in records)
    for name, entry in counts.items():
        entry.setdefault("removed_as_duplicate_of", {})
        entry["planned"] = planned.get(name, 0)
    info["duplicates_removed"] = len(removed)

    import pyarrow as pa
    out_dir.mkdir(parents=True, exist_ok=True)
    write_table(removed, _removal_columns(), out_dir / "duplicates.parquet")
    # Reports of passes that did not run are removed, so no file describes an earlier build.
    if cfg.near_duplicates != "off":
        write_table(near_rows, [("id", pa.string()), ("source", pa.string()), ("other_id", pa.string()),
                                ("other_source", pa.string()), ("distance", pa.int32()),
                                ("cross_source", pa.bool_())], out_dir / "near_duplicates.parquet")
    else:
        (out_dir / "near_duplicates.parquet").unlink(missing_ok=True)
    if check_leakage:
        write_table(leak_rows, leakage.COLUMNS(), out_dir / "leakage.parquet")
    else:
        (out_dir / "leakage.parquet").unlink(missing_ok=True)
    return records, info
