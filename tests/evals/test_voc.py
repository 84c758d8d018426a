"""evals.voc: the VOC tree checks, one message each."""

from __future__ import annotations

import numpy as np

from evals.errors import EvalInputError
from evals.voc import VOCSegmentation, load_label_png, read_split_ids
from tests.helpers import one_line_error as _message
from tests.helpers.voc_trees import ORACLE_SCENES, write_voc_tree


def test_voc_tree_checks(tmp_path):
    root = write_voc_tree(tmp_path / "d", {"a": ORACLE_SCENES["2007_000001"]}, size=(64, 64), void_width=1)
    voc = root / "voc" / "VOCdevkit" / "VOC2012"
    assert _message(EvalInputError, read_split_ids, voc, "train") == (
        f"VOC split file {voc / 'ImageSets/Segmentation/train.txt'} is missing; "
        "the VOC2012 tree needs ImageSets/Segmentation/train.txt")
    (voc / "ImageSets/Segmentation/empty.txt").write_text("\n\n")
    assert _message(EvalInputError, read_split_ids, voc, "empty") == \
        f"VOC split file {voc / 'ImageSets/Segmentation/empty.txt'} lists no image ids"
    assert _message(EvalInputError, VOCSegmentation, root, size=0) == \
        "image size must be a positive number of pixels, got 0"
    assert _message(EvalInputError, VOCSegmentation, root, limit=0) == \
        "limit must be a positive number of images, got 0; leave it out to use every image"
    labels = load_label_png(voc / "SegmentationClass" / "a.png", 64)  # already that size: not resampled
    assert labels.shape == (64, 64) and set(np.unique(labels)) <= {0, 8, 255}
    (voc / "SegmentationObject" / "a.png").rename(voc / "a.png")
    (voc / "SegmentationObject").rmdir()
    assert _message(EvalInputError, read_split_ids, voc) == \
        f"VOC tree {voc} lacks SegmentationObject/; expected the VOCdevkit/VOC2012 layout"
