"""builders.sampling: listing progress and the paused collector."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from builders import sampling
from builders.records import Record


def test_select_reports_listing_progress_in_blocks_of_4096():
    from builders.sampling import select

    calls = []
    recs = (Record(id=f"x/{i}", source="x", source_split="train", source_path=f"x/{i}.jpg") for i in range(4100))
    ranked, offered = select(recs, 0, 10, on_listed=calls.append)
    assert offered == 4100 and calls == [4096, 4] and len(ranked) == 10


def test_gc_paused_leaves_a_disabled_collector_disabled():
    import gc

    from builders.sampling import gc_paused

    gc.disable()
    try:
        with gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()
    finally:
        gc.enable()
    with gc_paused():
        assert not gc.isenabled()
    assert gc.isenabled()


def _rec(i: int | str, source: str = "demo") -> Record:
    rid = f"{source}/{i}"
    return Record(id=rid, source=source, source_split="train", source_path=f"{source}/{i}.jpg")


def _independent_rank(seed: int, rid: str) -> int:
    """The documented rule, written out again: the first 8 bytes of BLAKE2b keyed by the seed, big-endian."""
    digest = hashlib.blake2b(rid.encode(), digest_size=8, key=str(seed).encode()).digest()
    return sum(b << (8 * (7 - k)) for k, b in enumerate(digest))


def test_select_is_the_n_lowest_blake2b_ranks():
    records = [_rec(i) for i in range(300)]
    seed = 7
    expected = sorted(records, key=lambda r: (_independent_rank(seed, r.id), r.id))
    assert sampling.rank_of(seed, "demo/5") == _independent_rank(seed, "demo/5")
    listed = []
    head, offered = sampling.select(iter(records), seed, 40, on_listed=listed.append)
    assert offered == 300 and sum(listed) == 300
    assert [r.id for r in head.records] == [r.id for r in expected[:40]]
    assert head.ranks.tolist() == [_independent_rank(seed, r.id) for r in expected[:40]]
    every, offered = sampling.select(iter(records), seed, None)
    assert offered == 300 and [r.id for r in every.records] == [r.id for r in expected]
    other, _ = sampling.select(iter(records), 8, 40)
    assert [r.id for r in other.records] != [r.id for r in head.records]  # the seed matters


def test_equal_ranks_are_ordered_by_id_and_a_repeated_id_is_refused():
    a, b, c = _rec("b"), _rec("a"), _rec("c")
    ranked = sampling.order_by_rank(np.array([5, 5, 3], dtype=np.uint64), [a, b, c])
    assert [r.id for r in ranked.records] == ["demo/c", "demo/a", "demo/b"]
    twin = Record(id="demo/a", source="demo", source_split="train", source_path="other/a.jpg")
    with pytest.raises(sampling.DuplicateId, match="two files have the id 'demo/a'"):
        sampling.order_by_rank(np.array([5, 5], dtype=np.uint64), [b, twin])
