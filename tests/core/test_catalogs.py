"""slotmim_data.catalogs: the catalogs root and names that would leave it."""

from __future__ import annotations

import pytest

from slotmim_data.catalogs import BadName, catalogs_root, inside


def test_catalogs_root_and_names_that_leave_the_root(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOTMIM_CATALOGS", str(tmp_path / "env"))
    assert catalogs_root(tmp_path / "given") == tmp_path / "given"
    assert catalogs_root("") == tmp_path / "env"
    root = tmp_path / "out"
    root.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (root / "demo").symlink_to(tmp_path / "elsewhere" / "x")
    with pytest.raises(BadName) as info:
        inside(root, "demo")
    assert str(info.value) == (f"build name 'demo' resolves to {(tmp_path / 'elsewhere' / 'x').resolve()}, outside "
                               f"the output root {root.resolve()}")
    assert inside(root, "other") == root.resolve() / "other"
