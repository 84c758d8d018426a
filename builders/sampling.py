"""Sampling as a function of (seed, id) only.

Every candidate record gets a rank: the first 8 bytes of BLAKE2b(seed, id) read as an unsigned
integer. A sample of size N is the N lowest ranks. Because the rank of a record never depends on the
other records, the result is independent of file-system order, worker count and interruptions, and a
smaller sample is always contained in a larger one drawn with the same seed (INet-241K inside
INet-1.28M, `--size 50` inside `--size 100`)."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence

from .sources.base import Record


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
