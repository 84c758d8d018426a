"""slotmim_core.catalogs: the catalogs root and names that would leave it."""

from __future__ import annotations

import pytest

from slotmim_core import catalogs
from slotmim_core.catalogs import BadName, catalogs_root, inside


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


def test_one_catalog_rule_for_every_command(demo_build, tmp_path, monkeypatch):
    folder, root = demo_build, demo_build.parent
    parquet = folder / "catalog.parquet"
    assert catalogs.resolve_catalog(folder) == folder
    assert catalogs.resolve_catalog(parquet) == folder
    assert catalogs.resolve_catalog("demo", root=root) == folder
    monkeypatch.setenv("SLOTMIM_CATALOGS", str(root))
    assert catalogs.resolve_catalog("demo") == folder
    assert catalogs.catalog_file("demo") == parquet
    with pytest.raises(catalogs.CatalogNotFound, match=r"catalog nope not found.*builders build nope"):
        catalogs.resolve_catalog("nope")
    with pytest.raises(catalogs.CatalogNotFound, match="has no catalog.parquet"):
        catalogs.resolve_catalog(tmp_path)
    # a name never escapes the root: "../demo" is a path (relative to the cwd), not a name
    monkeypatch.chdir(tmp_path)
    with pytest.raises(catalogs.CatalogNotFound, match="check the path"):
        catalogs.resolve_catalog("../nowhere/demo")
    # the same name works in all three CLIs (slotmim-eval kbar used to need a folder path)
    from evals.catalogs import read_catalog
    from slotmim.loader import open_catalog

    assert read_catalog("demo").path == parquet
    assert open_catalog("demo").path == parquet


def test_build_names_are_checked():
    for good in ("demo", "inet-241k", "inet-1.28m", "a_b", "0x"):
        assert catalogs.check_name(good) == good
    for bad in ("", ".", "..", "../victim/rt", "/abs/path", "Demo", "-rf", "a b", "z' AS catalog", 5, "a/b"):
        with pytest.raises(catalogs.BadName):
            catalogs.check_name(bad)
    with pytest.raises(catalogs.BadName):
        catalogs.inside("/tmp", "../x")
