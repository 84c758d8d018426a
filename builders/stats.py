"""`builders stats`: the paper's Table 1 columns and size summaries of one catalog, all by SQL."""

from __future__ import annotations

from pathlib import Path

import duckdb
import pyarrow.parquet as pq

from slotmim_core.catalogs import BadCatalog, BuildInfo

COLUMNS = ("source", "source_split", "label", "num_objects", "video_uid", "orig_width", "orig_height", "width",
           "height", "size")


def _q(con, sql: str, path: Path):
    try:
        return con.execute(sql.replace("CAT", "read_parquet(?)"), [str(path)])
    except duckdb.Error as exc:
        raise BadCatalog(f"{path}: not a readable catalog ({str(exc).splitlines()[0]}); rerun `builders build` "
                         "to rewrite it") from None


def _check_catalog(path: Path) -> None:
    """A damaged catalog.parquet, or one without the columns the summaries read, is one line (as `verify` says)."""
    try:
        names = set(pq.read_schema(path).names)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises its own types for every kind of damage
        raise BadCatalog(f"{path}: not a readable catalog ({type(exc).__name__}: {str(exc).splitlines()[0]}); "
                         "rerun `builders build` to rewrite it") from None
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise BadCatalog(f"{path}: not a catalog of this builder (no column {', '.join(missing)}); "
                         "rerun `builders build` to rewrite it")


def catalog_stats(build_dir: Path) -> dict:
    path = build_dir / "catalog.parquet"
    info = BuildInfo.read(build_dir)
    _check_catalog(path)
    con = duckdb.connect(":memory:")
    row = _q(con, """
        SELECT count(*), avg(num_objects), count(num_objects), count(DISTINCT label),
               count(video_uid) > 0, count(DISTINCT video_uid),
               avg(orig_width), avg(orig_height), median(orig_width), median(orig_height),
               min(least(orig_width, orig_height)), max(greatest(orig_width, orig_height)),
               avg(width), avg(height), sum(size), avg(size)
        FROM CAT""", path).fetchone()
    (n, obj, n_obj, n_cls, video, n_videos, ow, oh, mw, mh, min_side, max_side, w, h, total, mean) = row
    per_source = _q(con, """
        SELECT source, source_split, count(*) AS images, avg(num_objects) AS obj_per_img,
               count(DISTINCT label) AS classes, sum(size) AS bytes
        FROM CAT GROUP BY ALL ORDER BY source, source_split""", path).fetchall()
    return {
        "name": build_dir.name,
        "table1": {
            "#Image": n,
            "#Obj/Img": round(obj, 1) if n_obj else None,
            "#Class": n_cls or None,
            "Type": info.recipe_type or None,
            "Video": bool(video),
        },
        "videos": n_videos,
        "resolution": {"orig_mean": [ow, oh], "orig_median": [mw, mh], "orig_min_side": min_side,
                       "orig_max_side": max_side, "stored_mean": [w, h]},
        "bytes": {"total": total, "mean": mean},
        "per_source": [dict(zip(("source", "split", "images", "obj_per_img", "classes", "bytes"), r))
                       for r in per_source],
        "rejects": info.rejects,
        "duplicates_removed": info.duplicates_removed,
        "dedup": info.dedup,
        "leakage": info.leakage or {"checked": False},
        "sources": info.sources,
    }
