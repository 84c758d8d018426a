"""Content checks of a plan, between sampling and the shard plan: exact and near duplicates across
sources, and evaluation leakage. Each reported per source in build.json
(`sources.<name>.removed_as_duplicate_of`, `leakage`) and row by row next to the catalog
(`duplicates.parquet`, `near_duplicates.parquet`, `leakage.parquet`; schemas in `schemas.py`).

* **same file**: done while planning (`plan.merge_components`).
* **exact** (recipe `[dedup] exact = "bytes"`): SHA-256 of the original file bytes (for CC12M, the
  member's bytes inside its tar). Bytes, not decoded pixels, by default because (1) it is a read-only
  pass with no decode (a 640x480 JPEG: ~8,000/s/core for the bytes, ~120/s for the pixels), (2) it does
  not depend on the JPEG decoder's version or options, so two machines agree, and (3) it is the same key
  as the catalog's `sha256` for images stored byte for byte. Byte-identical files are what a re-hosted
  copy of a photo usually is (Flickr originals in both Open Images and Objects365); copies that were
  re-encoded differ in bytes *and* pixels, which is what the perceptual pass below is for.
  `exact = "pixels"` hashes the decoded, upright RGB pixels instead (also catches a copy whose metadata
  was stripped), at decode cost.
* **near** (`near_duplicates = "report"` or `"remove"`, or `builders build --near-dups`): a 64-bit DCT
  perceptual hash (pHash of the 32x32 grey image) and all pairs within `near_max_distance` bits, found
  by multi-index hashing (split the hash into distance+1 blocks: a pair within the distance agrees
  exactly on at least one block). Pairs go to `near_duplicates.parquet`; only "remove" drops the
  later-ranked image of each cross-source pair.

Within one source nothing is removed by default (ImageNet's own duplicates belong to ImageNet); exact pairs
inside a source are counted (`same_source_pairs_kept`). `[dedup] exact_within_source = true` removes them
too: the later-ranked copy of a byte-identical (or, with `exact = "pixels"`, pixel-identical) pair inside one
source goes to duplicates.parquet like a cross-source copy (`same_source_removed` in build.json).
Between two records of different sources the one with the lower sampling rank is kept. Because that
decision depends only on lower-ranked records, and `--size N` keeps the N lowest ranks, a smaller build
stays a subset of a larger one after dedup.

**Evaluation leakage.** The evaluation sets looked for under the data root (those present are checked):

| name          | files                                                                          |
| ------------- | ------------------------------------------------------------------------------ |
| coco-val2017  | `coco/val2017/*` (COCO detection / instance segmentation is evaluated on it)   |
| voc2012-val   | `voc/VOCdevkit/VOC2012/JPEGImages/<id>.jpg`, ids of `ImageSets/{Segmentation,Main}/val.txt` |
| imagenet-val  | `imagenet/val/**` (class folders or the flat ILSVRC2012_val_*.JPEG layout)     |

Matching is by exact hash (SHA-256 of the file bytes, the same key as the exact dedup), so an image
counts as leaked when the very same file is in both, whatever its name or path. Why this matters for
the paper's recipes: LVIS train images all lie in COCO train2017, so the only images LVIS adds to COCO+
in DetSoup are those of LVIS val that come from COCO val2017, the set COCO detection is scored on.
The build keeps the paper's definition by default, records the overlap in build.json (`leakage`) and
`leakage.parquet`, prints a warning, and drops the overlap with `builders build --decontaminate`.
Evaluation-set hashes are cached in `<out>/.eval-hashes.parquet`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import hashing, schemas
from .listing import walk_images
from .plan import Plan, duplicate_row
from .records import Record
from .runner import ProgressFn
from .sampling import gc_paused

EXACT_KINDS = ("bytes", "pixels", "off")
NEAR_MODES = ("off", "report", "remove")
CONFIG_KEYS = ("same_file", "exact", "exact_within_source", "near_duplicates", "near_max_distance")
LEAKAGE_HASH_NAME = "sha256 of the original file bytes"


class DedupError(ValueError):
    """A bad [dedup] table or option; one line."""


@dataclass(frozen=True)
class DedupConfig:
    same_file: bool = True
    exact: str = "off"
    exact_within_source: bool = False  # also remove exact copies inside one source (default: count them)
    near_duplicates: str = "off"
    near_max_distance: int = 3

    @classmethod
    def from_recipe(cls, table: dict[str, Any], near: str | None = None,
                    near_max_distance: int | None = None) -> "DedupConfig":
        unknown = sorted(set(table) - set(CONFIG_KEYS))
        if unknown:
            raise DedupError(f"[dedup] has unknown key {unknown[0]!r}; known: {', '.join(CONFIG_KEYS)}")
        cfg = cls(same_file=bool(table.get("same_file", True)), exact=table.get("exact", "off"),
                  exact_within_source=bool(table.get("exact_within_source", False)),
                  near_duplicates=near or table.get("near_duplicates", "off"),
                  near_max_distance=int(near_max_distance if near_max_distance is not None
                                        else table.get("near_max_distance", 3)))
        if cfg.exact not in EXACT_KINDS:
            raise DedupError(f"[dedup] exact = {cfg.exact!r}; expected one of {', '.join(EXACT_KINDS)}")
        if cfg.near_duplicates not in NEAR_MODES:
            raise DedupError(f"near duplicates {cfg.near_duplicates!r}; expected one of {', '.join(NEAR_MODES)}")
        if cfg.exact_within_source and cfg.exact == "off":
            raise DedupError('[dedup] exact_within_source = true needs exact = "bytes" or "pixels"')
        if not 0 <= cfg.near_max_distance <= 16:
            raise DedupError(f"near-duplicate distance {cfg.near_max_distance}; expected 0..16 bits of 64")
        return cfg


# ------------------------------------------------------------------------------------ exact and near

def exact_duplicates(records: list[Record], keys, within_source: bool = False) -> tuple[list[dict], int]:
    """Removals (the later rank of each copy; inside one source only with `within_source`) and the number of
    same-source exact pairs (removed or kept)."""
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
            if within_source:
                removed.append(duplicate_row(rec, kept, "exact"))
        else:
            removed.append(duplicate_row(rec, kept, "exact"))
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
                    removed.append(duplicate_row(with_hash[b][1], with_hash[a][1], "near", d))
                    break
    return rows, removed


# ------------------------------------------------------------------------------------------ leakage

def _coco_val(root: Path) -> list[str]:
    folder = root / "coco" / "val2017"
    return [f"coco/val2017/{p}" for p in walk_images(folder)] if folder.is_dir() else []


def _voc_val(root: Path) -> list[str]:
    base = root / "voc" / "VOCdevkit" / "VOC2012"
    ids: set[str] = set()
    for sub in ("Segmentation", "Main"):
        lst = base / "ImageSets" / sub / "val.txt"
        if lst.is_file():
            ids.update(line.split()[0] for line in lst.read_text().splitlines() if line.strip())
    return sorted(f"voc/VOCdevkit/VOC2012/JPEGImages/{i}.jpg" for i in ids
                  if (base / "JPEGImages" / f"{i}.jpg").is_file())


def _imagenet_val(root: Path) -> list[str]:
    folder = root / "imagenet" / "val"
    return [f"imagenet/val/{p}" for p in walk_images(folder)] if folder.is_dir() else []


EVAL_SETS = {"coco-val2017": ("coco/val2017", _coco_val), "voc2012-val": ("voc/VOCdevkit/VOC2012", _voc_val),
             "imagenet-val": ("imagenet/val", _imagenet_val)}


def find_eval_sets(data_root: Path) -> dict[str, list[str]]:
    """name -> file paths (relative to the data root) of each evaluation set present."""
    found = {}
    for name, (_, finder) in EVAL_SETS.items():
        files = finder(Path(data_root))
        if files:
            found[name] = files
    return found


def eval_hashes(data_root: Path, eval_sets: dict[str, list[str]], workers: int,
                cache_path: Path | None) -> dict[bytes, list[tuple[str, str]]]:
    """sha256 -> [(eval set, path)] over all present evaluation sets."""
    recs = [Record(id=f"{name}:{path}", source=f"eval:{name}", source_split="eval", source_path=path)
            for name, paths in eval_sets.items() for path in paths]
    if not recs:
        return {}
    if cache_path is not None:
        cache_path.parent.mkdir(parents=True, exist_ok=True)
    hashes = hashing.compute_hashes(recs, {}, Path(data_root), (True, False, False), workers, cache_path)
    index: dict[bytes, list[tuple[str, str]]] = {}
    for rec in recs:
        sha = hashes[rec.id][4]
        if sha is not None:
            index.setdefault(sha, []).append((rec.source.split(":", 1)[1], rec.source_path))
    return index


def overlap(records: list[Record], shas, index: dict[bytes, list[tuple[str, str]]],
            eval_sets: dict[str, list[str]]) -> tuple[list[dict], dict[str, Any]]:
    """Rows of leakage.parquet (one per pre-training image and evaluation image it equals) and the
    build.json report."""
    rows = []
    for rec in records:
        sha = shas.get(rec.id)
        for name, path in index.get(sha, ()) if sha is not None else ():
            rows.append({"id": rec.id, "source": rec.source, "source_path": rec.source_path, "eval_set": name,
                         "eval_path": path, "sha256": sha.hex()})
    sets = {}
    for name in EVAL_SETS:
        if name not in eval_sets:
            sets[name] = {"present": False}
            continue
        hits = [r for r in rows if r["eval_set"] == name]
        sets[name] = {"present": True, "path": EVAL_SETS[name][0], "images": len(eval_sets[name]),
                      "overlap": len({r["id"] for r in hits}),
                      "eval_images_hit": len({r["eval_path"] for r in hits}),
                      "by_source": dict(sorted(Counter(r["source"] for r in
                                                       {r["id"]: r for r in hits}.values()).items()))}
    report = {"checked": True, "hash": LEAKAGE_HASH_NAME, "eval_sets": sets,
              "overlap_images": len({r["id"] for r in rows})}
    return rows, report


def warning_text(report: dict) -> str:
    parts = []
    for name, s in report["eval_sets"].items():
        if s.get("overlap"):
            by = ", ".join(f"{src} {n:,}" for src, n in s["by_source"].items())
            n = s["overlap"]
            parts.append(f"{n:,} image{' is' if n == 1 else 's are'} in {name} ({by})")
    return ("evaluation leakage: " + "; ".join(parts) + ". Kept (the paper's definition); see leakage.parquet, "
            "`builders stats`, or rebuild with --decontaminate to drop them")


# -------------------------------------------------------------------------------------- the stage

PhaseFn = Callable[[str, int | None], ProgressFn | None]  # start a progress phase, get its advance


@gc_paused()  # millions of hash rows and no cycles (see sampling.gc_paused)
def check(plan: Plan, cfg: DedupConfig, *, out_dir: Path, eval_cache: Path | None, check_leakage: bool,
          decontaminate: bool, workers: int, on_phase: PhaseFn | None = None) -> dict[str, Any]:
    """Exact/near dedup and the evaluation-leakage check of a plan; removes records through
    `plan.drop`. Returns the build.json fields dedup, leakage, duplicates_removed and warnings; writes
    duplicates.parquet, near_duplicates.parquet and leakage.parquet into `out_dir` (a report of a pass
    that did not run is removed, so no file describes an earlier build). `on_phase(name, total)` is
    called when hashing starts and returns the callback that counts hashed images."""
    data_root = plan.root
    eval_sets = find_eval_sets(data_root) if check_leakage else {}
    want = (cfg.exact == "bytes" or bool(eval_sets), cfg.exact == "pixels", cfg.near_duplicates != "off")
    hashed_sources = sorted(n for n, s in plan.readers.items() if s.payload_kind == "bytes")
    skipped_sources = sorted(set(plan.readers) - set(hashed_sources))
    info: dict[str, Any] = {"dedup": {"same_file": {"enabled": cfg.same_file,
                                                    "removed": plan.removed_count("same file")},
                                      "exact": {"hash": hashing.HASH_NAMES.get(cfg.exact, "off")},
                                      "near": {"mode": cfg.near_duplicates}},
                            "warnings": []}
    hashes: dict[str, tuple] = {}
    if any(want):
        todo = [r for r in plan.records if r.source in hashed_sources]
        advance = on_phase(f"hashing {len(todo):,} images (dedup / leakage check)", len(todo)) if on_phase else None
        out_dir.mkdir(parents=True, exist_ok=True)
        hashes = hashing.compute_hashes(todo, plan.readers, data_root, want, workers,
                                        out_dir / ".content-hashes.parquet", advance)
        if skipped_sources:
            info["dedup"]["not_hashed"] = skipped_sources  # decoded frames/renders: no file bytes

    if cfg.exact != "off":
        exact, within = exact_duplicates(plan.records, hashing.column(
            hashes, "sha256" if cfg.exact == "bytes" else "pixels_sha256"), cfg.exact_within_source)
        if cfg.exact_within_source:
            info["dedup"]["exact"].update(removed=len(exact), within_source=True, same_source_removed=within,
                                          same_source_pairs_kept=0)
        else:
            info["dedup"]["exact"].update(removed=len(exact), same_source_pairs_kept=within)
        plan.drop(exact)

    leak_rows: list[dict] = []
    if check_leakage:
        index = eval_hashes(data_root, eval_sets, workers, eval_cache)
        leak_rows, report = overlap(plan.records, hashing.column(hashes, "sha256"), index, eval_sets)
        report["decontaminated"] = decontaminate
        report["not_checked_sources"] = skipped_sources
        if decontaminate:
            plan.drop(leak_rows, as_duplicates=False)
        report["removed"] = len({r["id"] for r in leak_rows}) if decontaminate else 0
        info["leakage"] = report
        if leak_rows and not decontaminate:
            info["warnings"].append(warning_text(report))
    else:
        info["leakage"] = {"checked": False}

    near_rows: list[dict] = []
    if cfg.near_duplicates != "off":
        near_rows, near_removed = near_duplicates(plan.records, hashing.column(hashes, "phash"),
                                                  cfg.near_max_distance, cfg.near_duplicates == "remove")
        info["dedup"]["near"].update(hash=hashing.PHASH_NAME, max_distance=cfg.near_max_distance,
                                     pairs=len(near_rows), cross_source_pairs=sum(r["cross_source"] for r in near_rows),
                                     removed=len(near_removed))
        plan.drop(near_removed)
    info["duplicates_removed"] = len(plan.removed)

    out_dir.mkdir(parents=True, exist_ok=True)
    schemas.write_table(plan.removed, schemas.DUPLICATES, out_dir / "duplicates.parquet")
    if cfg.near_duplicates != "off":
        schemas.write_table(near_rows, schemas.NEAR_PAIRS, out_dir / "near_duplicates.parquet")
    else:
        (out_dir / "near_duplicates.parquet").unlink(missing_ok=True)
    if check_leakage:
        schemas.write_table(leak_rows, schemas.LEAKAGE, out_dir / "leakage.parquet")
    else:
        (out_dir / "leakage.parquet").unlink(missing_ok=True)
    return info
