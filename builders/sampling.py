"""Sampling as a function of (seed, id) only.

Every candidate record gets a rank: the first 8 bytes of BLAKE2b(seed, id) read as an unsigned
integer. A sample of size N is the N lowest ranks. Because the rank of a record never depends on the
other records, the result is independent of file-system order, worker count and interruptions, and a
smaller sample is always contained in a larger one drawn with the same seed (INet-241K inside
INet-1.28M, `--size 50` inside `--size 100`)."""

from __future__ import annotations

import contextlib
import gc
import hashlib
import heapq
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from operator import itemgetter

import numpy as np

from slotmim_core.errors import UserError

from .records import Record


class DuplicateId(UserError):
    """Two different files of one build got the same id."""


def rank_of(seed: int, record_id: str) -> int:
    digest = hashlib.blake2b(record_id.encode(), digest_size=8, key=str(seed).encode()).digest()
    return int.from_bytes(digest, "big")


def ranked(records: Iterable[Record], seed: int) -> list[tuple[int, str, Record]]:
    """(rank, id, record) sorted by rank; the id breaks (astronomically unlikely) ties."""
    key = str(seed).encode()
    out = []
    for rec in records:
        digest = hashlib.blake2b(rec.id.encode(), digest_size=8, key=key).digest()
        out.append((int.from_bytes(digest, "big"), rec.id, rec))
    out.sort(key=lambda t: (t[0], t[1]))
    return out


def lowest(ranked_records: Sequence[tuple[int, str, Record]], count: int | None) -> list[tuple[int, str, Record]]:
    """The `count` lowest-ranked records (all of them when count is None)."""
    return list(ranked_records) if count is None else list(ranked_records[:count])


@dataclass
class Ranked:
    """Records in rank order with their ranks as one uint64 array (8 bytes per record instead of a
    (rank, id, record) tuple and an int object: ~100 bytes less per record at 4M)."""

    ranks: np.ndarray
    records: list[Record]

    def __len__(self) -> int:
        return len(self.records)

    def head(self, n: int) -> "Ranked":
        return Ranked(self.ranks[:n], self.records[:n])


def order_by_rank(ranks: np.ndarray, records: list[Record]) -> Ranked:
    """Sort by (rank, id): numpy sorts the ranks; only runs of equal ranks (astronomically rare at
    64 bits, or the same record twice) are ordered by id in Python."""
    order = np.argsort(ranks, kind="stable")
    ranks = ranks[order]
    records = [records[i] for i in order.tolist()]
    dup = np.flatnonzero(ranks[1:] == ranks[:-1])
    if len(dup):
        pairs = sorted(zip(ranks.tolist(), records), key=lambda t: (t[0], t[1].id))
        records = [r for _, r in pairs]
        # The same id twice has the same rank, so it sits in one of these runs: ids are unique per build.
        for i in dup.tolist():
            a, b = records[i], records[i + 1]
            if a.id == b.id and a is not b and a.source_path != b.source_path:
                raise DuplicateId(
                    f"two files have the id {a.id!r} ({a.source_path} and {b.source_path}); a build needs unique "
                    "ids: rename one of them (ImageNet-style ids are the file stem, unique across class folders)")
    return Ranked(ranks, records)


def select(records: Iterable[Record], seed: int, count: int | None,
           on_listed: Callable[[int], None] | None = None) -> tuple[Ranked, int]:
    """The `count` lowest-ranked records (all when None) in (rank, id) order, and how many were offered.

    Streams: with a count, only a heap of `count` records is held (CC-241K from 10M+ CC12M samples keeps
    241,690 records, not 10M); without one, ranks are collected as bytes and sorted by numpy."""
    key = str(seed).encode()
    blake2b = hashlib.blake2b
    offered = 0

    def counted():
        nonlocal offered
        for rec in records:
            offered += 1
            if on_listed and not offered & 4095:
                on_listed(4096)
            yield rec

    if count is None:
        recs = list(counted())
        digests = b"".join([blake2b(rec.id.encode(), digest_size=8, key=key).digest() for rec in recs])
        ranks = np.frombuffer(digests, dtype=">u8").astype(np.uint64)
    else:
        from_bytes = int.from_bytes
        stream = ((from_bytes(blake2b(rec.id.encode(), digest_size=8, key=key).digest(), "big"), rec.id, rec)
                  for rec in counted())
        best = heapq.nsmallest(count, stream, key=itemgetter(0))
        ranks = np.array([t[0] for t in best], dtype=np.uint64)
        recs = [t[2] for t in best]
    if on_listed and offered & 4095:
        on_listed(offered & 4095)
    return order_by_rank(ranks, recs), offered


class gc_paused(contextlib.ContextDecorator):
    """Pause CPython's cyclic garbage collector (context manager or decorator). Planning allocates
    millions of small objects (records, ranks) that form no cycles; with the collector on, each growth
    of the heap by a quarter triggers a full scan of all of them, about doubling the planning time of
    4M records. Reference counting still frees everything as usual."""

    def __enter__(self):
        self._was_enabled = gc.isenabled()
        gc.disable()
        return self

    def __exit__(self, *exc):
        if self._was_enabled:
            gc.enable()
        return False
