"""builders.sources.openimages: listings."""

from __future__ import annotations


def test_openimages_listing_leaves_out_nested_names(tmp_path):
    from builders.sources import get_source

    root = tmp_path / "openimages"
    root.mkdir()
    (root / "list.txt").write_text("train/0001.jpg\ntrain/sub/0002.jpg\ntrain/0003.jpg\n")
    recs = list(get_source("openimages", {"listing": "list.txt"}).records(root, ["train"]))
    assert [r.id for r in recs] == ["openimages/train/0001", "openimages/train/0003"]
