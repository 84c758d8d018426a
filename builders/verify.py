"""Re-read every shard of a build and check it against the catalog and build.json."""

from __future__ import annotations

import hashlib
import json
import tarfile
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq

from .shards import file_digest


def verify(build_dir: Path, on_image=None) -> list[str]:
    """Returns a list of problems (empty when everything matches)."""
    problems: list[str] = []
    info = json.loads((build_dir / "build.json").read_text())
    tbl = pq.read_table(build_dir / "catalog.parquet", columns=["id", "shard", "key", "offset", "size", "sha256"])
    rows = defaultdict(list)
    for r in tbl.to_pylist():
        rows[r["shard"]].append(r)
    if tbl.num_rows != info["images"]:
        problems.append(f"catalog has {tbl.num_rows} rows, build.json says {info['images']}")
    listed = {s["name"]: s for s in info["shards"]}
    for name in set(rows) - set(listed):
        problems.append(f"catalog rows point to shard {name}, which build.json does not list")
    for name, shard in listed.items():
        path = build_dir / "shards" / name
        if not path.is_file():
            problems.append(f"{path}: missing")
            continue
        size, digest = file_digest(path)
        if size != shard["bytes"] or digest != shard["sha256"]:
            problems.append(f"{path}: size/sha256 differ from build.json")
        shard_rows = rows.get(name, [])
        if len(shard_rows) != shard["count"]:
            problems.append(f"{path}: catalog has {len(shard_rows)} rows, build.json says {shard['count']}")
        with tarfile.open(path) as tar:
            members = {m.name: m for m in tar.getmembers()}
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
