"""builders.sample_data: the generated sample tree."""

from __future__ import annotations

import json

import numpy as np
import pytest


def test_render_scene_leaves_out_objects_too_small_to_see():
    from builders.sample_data import render_scene

    img, objects = render_scene(np.random.default_rng(0), 12, 12, 3, object_scale=(0.1, 0.12))
    assert img.shape == (12, 12, 3) and objects == []  # every mask under 64 pixels
    img, objects = render_scene(np.random.default_rng(0), 96, 96, 2, object_scale=(0.2, 0.3))
    assert len(objects) == 2


def test_write_sample_tree_fills_an_existing_empty_folder(tmp_path, monkeypatch):
    from builders import sample_data

    def fake_writer(name):  # the generators themselves are tested by the demo build; this is the wrapper
        def write(root, rng, **progress):
            (root / name).mkdir()
            (root / name / "one.jpg").write_bytes(b"x")
            return 1
        return write

    for name in ("imagenet", "coco", "voc"):
        monkeypatch.setattr(sample_data, f"write_{name}", fake_writer(name))
    root = tmp_path / "sample"
    root.mkdir()
    assert sample_data.write_sample_tree(root) == {"imagenet": 1, "coco": 1, "voc": 1}
    assert sorted(p.name for p in root.iterdir()) == ["SAMPLE.json", "coco", "imagenet", "voc"]
    assert json.loads((root / "SAMPLE.json").read_text())["images"] == {"imagenet": 1, "coco": 1, "voc": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sample"]  # no temporary folder left
    with pytest.raises(FileExistsError, match="exists and is not empty"):
        sample_data.write_sample_tree(root)
