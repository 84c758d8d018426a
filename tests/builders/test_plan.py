"""builders.plan: merging components."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from builders.records import Record


def test_merge_components_without_same_file_keeps_shared_paths_and_drops_repeated_ids():
    from builders.plan import Plan, merge_components
    from builders.sampling import order_by_rank

    a = [Record(id="coco/1", source="coco", source_split="train", source_path="coco/1.jpg"),
         Record(id="coco/2", source="coco", source_split="train", source_path="coco/2.jpg")]
    b = [Record(id="coco/2", source="coco", source_split="train", source_path="coco/2.jpg"),
         Record(id="lvis/9", source="lvis", source_split="train", source_path="coco/1.jpg")]
    chosen = [order_by_rank(np.array([5, 1], np.uint64), a), order_by_rank(np.array([1, 3], np.uint64), b)]
    merged, removed = merge_components(chosen, same_file=False)
    assert [r.id for r in merged.records] == ["coco/2", "lvis/9", "coco/1"] and removed == []
    merged, removed = merge_components(chosen, same_file=True)
    assert [r.id for r in merged.records] == ["coco/2", "coco/1"]
    assert [(rank, row["id"], row["duplicate_of"]) for rank, row in removed] == [(3, "lvis/9", "coco/1")]
    plan = Plan("r", Path("."), {}, list(merged.records), offered={"coco": 2}, selected={"coco": 2})
    assert plan.source_counts() == {"coco": {"offered": 2, "selected": 2, "planned": 2,
                                             "removed_as_duplicate_of": {}}}  # no shard results: no kept/rejected
