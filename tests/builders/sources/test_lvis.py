"""builders.sources.lvis: COCO paths of LVIS images."""

from __future__ import annotations

import json

import pytest


def test_lvis_coco_relpath_from_url_file_name_or_neither():
    from builders.sources.lvis import coco_relpath

    assert coco_relpath({"coco_url": "http://images.cocodataset.org/val2017/000000000139.jpg"}) == \
        ("val2017", "000000000139.jpg")
    assert coco_relpath({"file_name": "train2017/000000000009.jpg"}) == ("train2017", "000000000009.jpg")
    assert coco_relpath({"coco_url": "http://x/abc.jpg", "file_name": "abc.jpg"}) is None
    assert coco_relpath({}) is None


def test_lvis_image_without_a_coco_path_is_a_layout_error(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source

    root = tmp_path / "lvis"
    root.mkdir()
    (root / "lvis_v1_train.json").write_text(json.dumps({
        "images": [{"id": 1, "coco_url": "http://images.cocodataset.org/train2017/000000000001.jpg"},
                   {"id": 2, "coco_url": "http://example.org/pictures/2.jpg"}], "annotations": []}))
    with pytest.raises(LayoutError, match=r"image 2 has no coco_url into train2017/val2017 "
                                          r"\('http://example.org/pictures/2.jpg'\)"):
        list(get_source("lvis").records(root, ["train"]))
