"""builders.sources.objects365: the version option, the image folder and nested files."""

from __future__ import annotations

import pytest


def test_objects365_version_option_image_folder_and_nested_files(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source

    root = tmp_path / "objects365"
    root.mkdir()
    with pytest.raises(LayoutError, match="option version = 'v3'"):
        get_source("objects365", {"version": "v3"}).version(root, ["train"])
    (root / "zhiyuan_objv2_train.json").write_text("{}")
    with pytest.raises(LayoutError, match=r"image folder .*train is missing"):
        get_source("objects365", {"version": "v2"}).check(root, ["train"])
    (root / "train" / "patch0").mkdir(parents=True)
    for rel in ("patch0/a.jpg", "patch0/notes.txt", "b.JPG", "c.txt"):
        (root / "train" / rel).write_bytes(b"x")
    assert get_source("objects365")._files_on_disk(root / "train") == {"a.jpg": "patch0/a.jpg", "b.JPG": "b.JPG"}
