"""The plan: which records a build stores, in which shard, under which key, fixed before any decode.

    plan = sample(recipe, readers, root, seed, size)   # enumerate, rank, same-file merge, --size cut
    content.check(plan, ...)                           # exact / near duplicates, evaluation leakage
    plan.lay_out(max_side, shard_size_mb)              # stored-bytes estimate -> shards
    plan.seal(params)                                  # the digest a resumed build must match

A `Plan` owns the per-source counts (offered, selected, planned, removed as a duplicate of which
source, decontaminated) and the removed rows (`duplicates.parquet`); stages remove records only
through `Plan.drop`, so every count is derived from what the plan holds. Kept and rejected counts
come from the shard results (`Plan.source_counts(results)`).

Same-file merge (no I/O): records of different sources that read the same file count once, the record
of the earlier recipe component winning. LVIS images are COCO-2017 files (LVIS image id = COCO image
id, resolved to `coco/<split>/<file>`), so in DetSoup an LVIS image already in COCO+ is removed as a
duplicate of `coco`. It runs before `--size`, so the pool a size is cut from does not depend on it.
"""

from __future__ import annotations

import hashlib
import io
import json
import stat
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image

from . import images, sampling
from .records import BuildError, Record

if TYPE_CHECKING:
    from .recipes import Component
    from .sources.base import Source


def duplicate_row(rec: Record, kept: Record, kind: str, distance: int | None = None) -> dict:
    """A row of duplicates.parquet (`schemas.DUPLICATES`): `rec` removed as a duplicate of `kept`."""
    return {"id": rec.id, "source": rec.source, "source_path": rec.source_path, "kind": kind,
            "duplicate_of": kept.id, "duplicate_of_source": kept.source, "duplicate_of_path": kept.source_path,
            "distance": distance}


@dataclass
class Plan:
    recipe: str
    root: Path  # the data root the readers read under
    readers: dict[str, "Source"]  # by source name
    records: list[Record]  # what will be stored, in (rank, id) order
    offered: dict[str, int] = field(default_factory=dict)
    selected: dict[str, int] = field(default_factory=dict)
    details: dict[str, dict] = field(default_factory=dict)  # Source.details after enumeration
    removed: list[dict] = field(default_factory=list)  # duplicates.parquet rows, in removal order
    decontaminated: Counter = field(default_factory=Counter)
    est_bytes: float | None = None  # mean stored bytes per image (lay_out)
    shards: list[list[Record]] = field(default_factory=list)
    params: dict[str, Any] = field(default_factory=dict)
    digest: str = ""
    # lay_out grouped records by locality: the shard tasks write each shard in a shuffled order
    # (shard_task.write_order), so a shard read front to back is not one video after another.
    grouped: bool = False

    def __len__(self) -> int:
        return len(self.records)

    def drop(self, rows: list[dict], as_duplicates: bool = True) -> None:
        """Remove the records named by `rows` (their "id"): duplicates.parquet rows by default, else
        evaluation images (counted as decontaminated)."""
        if not rows:
            return
        gone = {r["id"] for r in rows}
        if as_duplicates:
            self.removed += rows
        else:
            self.decontaminated.update(Counter(r["source"] for r in {r["id"]: r for r in rows}.values()))
        self.records = [r for r in self.records if r.id not in gone]

    def removed_count(self, kind: str) -> int:
        return sum(1 for r in self.removed if r["kind"] == kind)

    def source_counts(self, results: list | None = None) -> dict[str, dict[str, Any]]:
        """build.json's `sources`: per source, offered, selected, the reader's details, planned,
        removed_as_duplicate_of, decontaminated and (given the shard results) kept and rejected."""
        planned = Counter(r.source for r in self.records)
        by: dict[str, Counter] = {}
        for row in self.removed:
            by.setdefault(row["source"], Counter())[row["duplicate_of_source"]] += 1
        kept: Counter = Counter()
        rejected: Counter = Counter()
        for res in results or ():
            kept.update(res.kept_by_source)
            rejected.update(res.rejected_by_source)
        out = {}
        for name in self.offered:
            entry: dict[str, Any] = {"offered": self.offered[name], "selected": self.selected[name]}
            entry.update(self.details.get(name) or {})
            entry["planned"] = planned.get(name, 0)
            entry["removed_as_duplicate_of"] = dict(by.get(name, {}))
            if self.decontaminated.get(name):
                entry["decontaminated"] = self.decontaminated[name]
            if results is not None:
                entry["kept"] = kept.get(name, 0)
                entry["rejected"] = rejected.get(name, 0)
            out[name] = entry
        return out

    def lay_out(self, max_side: int, shard_size_mb: float) -> None:
        """Shards of about `shard_size_mb` from the stored-bytes estimate, cut from the records in
        `layout_order`."""
        self.est_bytes = estimate_stored_bytes(self.records, self.root, max_side)
        order = self.layout_order()
        self.grouped = order is not self.records
        self.shards = plan_shards(order, self.est_bytes, shard_size_mb)

    def layout_order(self) -> list[Record]:
        """The order shards are cut from: rank order, except that records whose reader gives them a
        `locality` key (Ego4D: video, then time) come after the others, sorted by (source, key). So a
        video's chosen frames are consecutive: each video is opened about once per build instead of
        once per shard (at ego-241k ~25 shards, ~9,600 videos: ~240K opens), and a video cut by a shard
        boundary continues in the next shard where the previous one stopped. The layout fixes which
        shard a record goes to; the order inside a shard's tar is `shard_task.write_order`."""
        keyed: list[tuple[tuple, Record]] = []
        rest: list[Record] = []
        for rec in self.records:
            reader = self.readers.get(rec.source)
            key = reader.locality(rec) if reader is not None else None
            if key is None:
                rest.append(rec)
            else:
                keyed.append(((rec.source, *key), rec))
        if not keyed:
            return self.records
        keyed.sort(key=lambda kr: kr[0])
        return rest + [rec for _, rec in keyed]

    def seal(self, params: dict[str, Any]) -> str:
        self.params = dict(params)
        self.digest = plan_digest(self.params, self.shards)
        return self.digest

    def first_keys(self) -> list[int]:
        """Key of each shard's first record: keys count up through the shards in plan order."""
        keys, k = [], 0
        for shard in self.shards:
            keys.append(k)
            k += len(shard)
        return keys


# --------------------------------------------------------------------------- enumerate + sample

@sampling.gc_paused()
def sample(recipe: str, components: list[tuple["Component", "Source", tuple[str, ...]]], root: Path, seed: int,
           size: int | None, same_file: bool = True, on_listed: Callable[[int], None] | None = None) -> Plan:
    """Enumerate every component's records, keep each component's `count` lowest ranks, merge them
    (same id once; same file once, see module doc) and cut to the `size` lowest ranks.
    `components`: (recipe component, its opened and checked reader, its splits)."""
    chosen: list[sampling.Ranked] = []
    offered: dict[str, int] = {}
    selected: dict[str, int] = {}
    details: dict[str, dict] = {}
    for comp, src, splits in components:
        # Streamed: with a count only the `count` lowest ranks are held (see sampling.select).
        ranked, n = sampling.select(src.records(root / src.dirname, splits), seed, comp.count, on_listed)
        if comp.count is not None and n < comp.count and size is None:
            raise BuildError(
                f"recipe {recipe}: source {src.name} ({', '.join(splits)}) has {n} images "
                f"under {root / src.dirname}, the recipe needs {comp.count}; pass --size N for a smaller "
                "nested subset")
        offered[src.name] = offered.get(src.name, 0) + n
        selected[src.name] = selected.get(src.name, 0) + len(ranked)
        details[src.name] = dict(src.details)  # e.g. objects365: which version was read
        chosen.append(ranked)

    unique, same_file_removed = merge_components(chosen, same_file, [s for _, s, _ in components])
    del chosen
    if size is not None:
        if size > len(unique):
            raise BuildError(f"recipe {recipe}: --size {size} is more than the {len(unique)} images "
                             f"the sources offer under {root}; pass --size {len(unique)} or less")
        unique = unique.head(size)
    last = int(unique.ranks[-1]) if len(unique) else -1
    readers = {s.name: s for _, s, _ in components}
    return Plan(recipe, Path(root), readers, unique.records, offered, selected, details,
                removed=[row for rank, row in same_file_removed if rank <= last])  # those that made the cut


def merge_components(chosen: list[sampling.Ranked], same_file: bool = True, readers: list | None = None):
    """Union of the per-component samples (each a `sampling.Ranked`), in (rank, id) order, and the
    same-file removals as (rank, duplicates row).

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
        dirs = [set(r.top_dirs) for r in readers]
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
                    removed.append((int(comp.ranks[i]), duplicate_row(rec, first, "same file")))
                    keep[i] = False
                    continue
            records.append(rec)
        ranks.append(comp.ranks[keep])
    del by_path, seen_ids
    all_ranks = np.concatenate(ranks) if ranks else np.zeros(0, dtype=np.uint64)
    return sampling.order_by_rank(all_ranks, records), removed


# ------------------------------------------------------------------------------------ shard plan

def estimate_stored_bytes(records: list[Record], root: Path, max_side: int, probe: int = 256) -> float:
    """Mean stored bytes per image, from the file sizes and headers (no decode) of a fixed probe set:
    the lowest-ranked `probe` records. JPEG bytes scale roughly with pixel count."""
    sizes = []
    for rec in records[:probe]:
        path = root / rec.source_path
        member = rec.meta or {}
        try:
            st = path.stat()
            if not stat.S_ISREG(st.st_mode):  # a FIFO would block the open below; the shard task rejects it
                continue
            if member.get("member_size") is not None and member.get("member_offset") is not None:
                # An image inside a container file (cc12m: a tar member): its own size and header.
                nbytes = int(member["member_size"])
                with open(path, "rb") as f:
                    f.seek(int(member["member_offset"]))
                    head = f.read(min(nbytes, 1 << 16))
                with Image.open(io.BytesIO(head)) as img:
                    w, h = img.size
            else:
                nbytes = st.st_size
                with Image.open(path) as img:
                    w, h = img.size
        except Exception:  # PIL's plugins raise anything on hostile bytes; a probe only skips
            continue  # missing, not an image (a video, a tar), unreadable: the image stage will say
        scale = 1.0 if max_side <= 0 or min(w, h) <= max_side else (max_side / min(w, h)) ** 2
        sizes.append(nbytes * scale)
    if sizes:
        return sum(sizes) / len(sizes)
    meta = (records[0].meta or {}) if records else {}
    if meta.get("width") and meta.get("height"):  # renders whose source states their size
        width, height = images.target_size(int(meta["width"]), int(meta["height"]), max_side)
        return 0.3 * width * height
    side = max_side or 512  # frames/renders: ~0.3 byte per pixel at quality 90
    return 0.3 * side * side * 4 / 3


def plan_shards(records: list[Record], est_bytes: float, shard_size_mb: float) -> list[list[Record]]:
    per_shard = max(1, int(shard_size_mb * 1e6 // max(est_bytes, 1.0)))
    return [records[i:i + per_shard] for i in range(0, len(records), per_shard)]


def plan_digest(params: dict, shards: list[list[Record]]) -> str:
    """SHA-256 over the build parameters and every shard's record ids, in order."""
    h = hashlib.sha256(json.dumps(params, sort_keys=True).encode())
    for i, shard in enumerate(shards):
        h.update(f"#{i}".encode())
        for rec in shard:
            h.update(rec.id.encode() + b"\0")
    return h.hexdigest()
