"""builders.listing: walking image folders."""

from __future__ import annotations

import os


def test_walk_images_skips_undecodable_names_and_other_files(tmp_path, caplog):
    from builders.listing import walk_images

    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "a.jpg").write_bytes(b"x")
    (tmp_path / "d" / "notes.txt").write_bytes(b"x")
    with open(os.path.join(os.fsencode(tmp_path / "d"), b"bad\xff.jpg"), "wb") as f:
        f.write(b"x")
    (tmp_path / "b.PNG").write_bytes(b"x")
    assert list(walk_images(tmp_path)) == ["b.PNG", "d/a.jpg"]


def test_class_folders_are_folders_only_and_a_missing_folder_lists_nothing(tmp_path, caplog):
    from builders.listing import class_folders, walk_images

    for name in ("n02", "n01"):
        (tmp_path / name).mkdir()
    (tmp_path / "LOC_synset_mapping.txt").write_text("n01 tench\n")
    (tmp_path / "n03").symlink_to(tmp_path / "n01")  # a linked class folder counts
    assert class_folders(tmp_path) == ["n01", "n02", "n03"]
    with caplog.at_level("WARNING", logger="builders.listing"):
        assert list(walk_images(tmp_path / "gone")) == []
    assert [r.getMessage() for r in caplog.records] == [f"cannot list {tmp_path / 'gone'} (No such file or "
                                                        "directory); skipped"]
