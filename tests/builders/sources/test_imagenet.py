"""builders.sources.imagenet: listings and the split layout."""

from __future__ import annotations

import pytest


def test_imagenet_listing_with_dot_slash_lines_skips_nested_and_bare_entries(tmp_path):
    from builders.sources import get_source

    root = tmp_path / "imagenet"
    root.mkdir()
    (root / "files.txt").write_text("./train/n01/a.JPEG\n./train/n01/deep/b.JPEG\n./train/n02\n"
                                    "./train/n02/c.jpg\n./val/n01/v.JPEG\n")
    src = get_source("imagenet", {"listing": "files.txt"})
    src.check(root, ["train"])  # a listing replaces the folder checks
    recs = list(src.records(root, ["train"]))
    assert [(r.id, r.source_path, r.label_index) for r in recs] == [
        ("imagenet/train/a", "imagenet/train/n01/a.JPEG", 0), ("imagenet/train/c", "imagenet/train/n02/c.jpg", 1)]


def test_imagenet_split_without_class_folders_is_a_layout_error(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source

    (tmp_path / "imagenet" / "train").mkdir(parents=True)
    (tmp_path / "imagenet" / "train" / "loose.JPEG").write_bytes(b"x")
    with pytest.raises(LayoutError, match=r"train has no class folders"):
        get_source("imagenet").check(tmp_path / "imagenet", ["train"])
