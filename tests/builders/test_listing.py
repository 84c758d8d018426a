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
