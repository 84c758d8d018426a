"""slotmim_core.errors: what a path is, said in a message."""

from __future__ import annotations

import os

from slotmim_core.errors import path_kind, require_file


def test_path_kind_of_a_path_that_cannot_be_looked_up(tmp_path):
    """A path under a file (ENOTDIR) or through a symlink loop (ELOOP) is named as unreadable, with the reason."""
    (tmp_path / "file").write_text("x")
    assert path_kind(tmp_path / "file" / "child") == "cannot be read (Not a directory)"
    os.symlink(tmp_path / "loop", tmp_path / "loop")
    assert path_kind(tmp_path / "loop" / "x") == "cannot be read (Too many levels of symbolic links)"
    assert path_kind(tmp_path / "loop") == "cannot be read (Too many levels of symbolic links)"
    assert path_kind(tmp_path / "file") is None and path_kind(tmp_path / "gone") == "does not exist"
    os.symlink(tmp_path / "gone", tmp_path / "dangling")
    assert path_kind(tmp_path / "dangling") == "is a broken link"
    os.symlink(tmp_path, tmp_path / "to-folder")
    assert path_kind(tmp_path / "to-folder") == f"is a link to {tmp_path}, a folder, not a file"
    try:
        require_file(tmp_path / "file" / "child", "config", "give a file")
    except Exception as exc:  # noqa: BLE001 - checked below
        assert str(exc) == f"config {tmp_path / 'file' / 'child'} cannot be read (Not a directory); give a file"
    else:
        raise AssertionError("require_file accepted a path under a file")
