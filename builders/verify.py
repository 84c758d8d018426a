"""Re-read every shard of a build and check it against the catalog and build.json."""

from __future__ import annotations

import hashlib
import tarfile
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq

from slotmim_core.catalogs import BUILD_FILE, CATALOG_FILE, BadCatalog, BuildInfo, shard_path

from .shards import file_digest


def verify(build_dir: Path, on_image=None) -> list[str]:
    """Returns a list of problems (empty when everything matches). A damaged build (unreadable build.json or
    catalog, truncated tars) is reported as problems, never raised."""
    problems: list[str] = []
    try:
        info = BuildInfo.read(build_dir)
    except BadCatalog as exc:
        return [str(exc)]
    if info.images is None:
        return [f"{build_dir / BUILD_FILE}: not a build record (no images count); the build is unfinished or "
                "damaged: rerun `builders build`"]
    listed = {s.name: s for s in info.shards}
    try:
        tbl = pq.read_table(build_dir / CATALOG_FILE,
                            columns=["id", "shard", "key", "offset", "size", "sha256"])
    except Exception as exc:  # pyarrow raises its own types for every kind of damage
        return [f"{build_dir / CATALOG_FILE}: not a readable catalog ({type(exc).__name__}: {exc}); "
                "rerun `builders build` to rewrite it"]
    rows = defaultdict(list)
    for r in tbl.to_pylist():
        rows[r["shard"]].append(r)
    if tbl.num_rows != info.images:
        problems.append(f"catalog has {tbl.num_rows} rows, build.json says {info.images}")
    for name in set(rows) - set(listed):
        problems.append(f"catalog rows point to shard {name}, which build.json does not list")
    paths = {}
    for name in set(rows) | set(listed):  # the core's containment rule, links resolved: nothing outside is read
        try:
            paths[name] = shard_path(build_dir, name)
        except BadCatalog as exc:
            problems.append(f"{exc}; not read")
            rows.pop(name, None)
            listed.pop(name, None)
    for name, shard in listed.items():
        path = paths[name]
        if not path.is_file():
            problems.append(f"{path}: missing")
            continue
        size, digest = file_digest(path)
        if size != shard.bytes or digest != shard.sha256:
            problems.append(f"{path}: size/sha256 differ from build.json")
        shard_rows = rows.get(name, [])
        if len(shard_rows) != shard.count:
            problems.append(f"{path}: catalog has {len(shard_rows)} rows, build.json says {shard.count}")
        try:
            with tarfile.open(path) as tar:
                members = {m.name: m for m in tar.getmembers()}
        except (tarfile.TarError, EOFError, OSError) as exc:
            problems.append(f"{path}: not a readable tar ({type(exc).__name__}: {exc}); rerun `builders build` "
                            "to rewrite it")
            continue
        with open(path, "rb") as f:
            for r in shard_rows:
                m = members.get(f"{r['key']}.jpg")
                if m is None:
                    problems.append(f"{path}: member {r['key']}.jpg of {r['id']} is missing")
                    continue
                if m.offset_data != r["offset"] or m.size != r["size"]:
                    problems.append(f"{path}: {r['key']}.jpg is at {m.offset_data}+{m.size}, "
                                    f"catalog says {r['offset']}+{r['size']}")
                f.seek(r["offset"])
                if hashlib.sha256(f.read(r["size"])).hexdigest() != r["sha256"]:
                    problems.append(f"{path}: sha256 of {r['key']}.jpg ({r['id']}) does not match the catalog")
                if f"{r['key']}.json" not in members:
                    problems.append(f"{path}: member {r['key']}.json of {r['id']} is missing")
                if on_image:
                    on_image(1)
    return problems
