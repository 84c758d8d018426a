"""Evaluation leakage: which images of a pre-training plan are also images of an evaluation set.

The evaluation sets looked for under the data root (those present are checked):

| name          | files                                                                          |
| ------------- | ------------------------------------------------------------------------------ |
| coco-val2017  | `coco/val2017/*` (COCO detection / instance segmentation is evaluated on it)   |
| voc2012-val   | `voc/VOCdevkit/VOC2012/JPEGImages/<id>.jpg` for the ids of `ImageSets/Segmentation/val.txt` and `ImageSets/Main/val.txt` |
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
from pathlib import Path
from typing import Any

from .sources import Record
from .sources._files import walk_images

HASH_NAME = "sha256 of the original file bytes"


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
    from .dedup import compute_hashes

    recs = [Record(id=f"{name}:{path}", source=f"eval:{name}", source_split="eval", source_path=path)
            for name, paths in eval_sets.items() for path in paths]
    if not recs:
        return {}
    if cache_path is not None:
        cache_path.parent.mkdir(parents=True, exist_ok=True)
    hashes = compute_hashes(recs, {}, Path(data_root), (True, False, False), workers, cache_path)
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
    report = {"checked": True, "hash": HASH_NAME, "eval_sets": sets,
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


def COLUMNS():
    import pyarrow as pa
    return [("id", pa.string()), ("source", pa.string()), ("source_path", pa.string()), ("eval_set", pa.string()),
            ("eval_path", pa.string()), ("sha256", pa.string())]
