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


def test_data_root_given_or_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOTMIM_DATA", str(tmp_path / "env"))
    assert catalogs.data_root(tmp_path / "given") == tmp_path / "given"
    assert catalogs.data_root("") == catalogs.data_root(None) == tmp_path / "env"
    monkeypatch.delenv("SLOTMIM_DATA")
    assert catalogs.data_root() == catalogs.Path("datasets")


def test_a_build_json_that_is_not_a_file_is_no_build(demo_build, tmp_path):
    import shutil

    copy = tmp_path / "out" / "copy"
    copy.mkdir(parents=True)
    shutil.copy(demo_build / "catalog.parquet", copy / "catalog.parquet")
    (copy / "build.json").mkdir()
    assert not catalogs.is_finished(copy) and catalogs.finished_builds(tmp_path / "out") == {}
    (copy / "build.json").rmdir()
    shutil.copy(demo_build / "build.json", copy / "build.json")
    assert catalogs.is_finished(copy) and catalogs.finished_builds(tmp_path / "out") == {"copy": copy}


def test_catalog_columns_damage_and_missing_shards_are_one_line(demo_build, tmp_path):
    """read_table: the columns asked for, a one-line BadCatalog for a column the file lacks or a file that is not
    Parquet; read_image: a shard file that is gone is one line too (the descriptor opens lazily)."""
    import shutil

    from tests.helpers import one_line_error

    cat = catalogs.Catalog.open(demo_build)
    assert repr(cat) == f"Catalog({str(demo_build)!r})"
    assert cat.read_table(["id", "shard"]).column_names == ["id", "shard"]
    assert cat.read_table().num_rows == cat.num_rows
    assert one_line_error(catalogs.BadCatalog, cat.read_table, ["id", "no_such", "nor_this"]) == (
        f"catalog {cat.path} lacks columns no_such, nor_this; rebuild it with `builders build`")
    copy = tmp_path / "copy"
    shutil.copytree(demo_build, copy)
    damaged = catalogs.Catalog.open(copy)
    row = damaged.read_table(["shard", "offset", "size"]).slice(0, 1).to_pylist()[0]
    (copy / "shards" / row["shard"]).unlink()
    assert one_line_error(catalogs.BadCatalog, damaged.read_image, row) == (
        f"catalog {copy}: shard {row['shard']} cannot be opened (No such file or directory); rebuild or copy the "
        "shards folder")
    damaged.close()


def test_a_catalog_whose_pages_are_damaged_is_one_line(demo_build, tmp_path):
    import shutil

    from tests.helpers import one_line_error

    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("catalog.parquet", "build.json"):
        shutil.copy(demo_build / name, copy / name)
    data = (copy / "catalog.parquet").read_bytes()
    (copy / "catalog.parquet").write_bytes(data[:4] + b"\0" * 64 + data[68:])  # the footer (schema) stays whole
    damaged = catalogs.Catalog.open(copy)
    message = one_line_error(catalogs.BadCatalog, damaged.read_table, ["id"])
    assert message.startswith(f"catalog {damaged.path} could not be read as Parquet (") and "builders build" in message


def test_a_shard_name_that_is_a_symlink_loop_is_one_line(tmp_path):
    (tmp_path / "shards").mkdir()
    (tmp_path / "shards" / "loop.tar").symlink_to(tmp_path / "shards" / "loop.tar")
    with pytest.raises(catalogs.BadCatalog) as info:
        catalogs.shard_path(tmp_path, "loop.tar")
    assert str(info.value).startswith(f"catalog {tmp_path}: shard 'loop.tar' cannot be resolved (")
    assert str(info.value).endswith("); rebuild it with `builders build`") and "\n" not in str(info.value)
def test_read_bytes_is_the_one_checked_reader_of_stored_bytes(demo_build, tmp_path):
    """`Catalog.read_bytes` (behind `read_image` and the viewer's image bytes): a row's bytes at its offset; a bad
    byte range, a range past the end of the shard, a shard that is a folder or a FIFO (never waited on), a shard
    name that leaves shards/ are each one line; one descriptor per shard stays open until `close`."""
    import os
    import shutil

    import numpy as np

    build = tmp_path / "demo"
    shutil.copytree(demo_build, build)
    cat = catalogs.Catalog.open(build)
    row = cat.read_table(["id", "shard", "offset", "size"]).to_pylist()[0]
    data = cat.read_image(row)
    assert len(data) == row["size"] and data[:2] == b"\xff\xd8"  # a JPEG's start of image
    assert cat.read_bytes(row["shard"], np.int64(row["offset"]), np.int32(row["size"])) == data  # numpy ints too
    assert list(cat._fds) == [row["shard"]]  # opened once for both reads

    def one_line(*args, **kwargs) -> str:
        with pytest.raises(catalogs.BadCatalog) as info:
            cat.read_bytes(*args, **kwargs)
        assert "\n" not in str(info.value)
        return str(info.value)

    for offset, size in ((-1, 10), (0, 0), ("3", 10), (0, None), (1.0, 10), (0, 1 << 40)):
        assert one_line(row["shard"], offset, size, item="image x") == (
            f"catalog {build}: image x: byte range {offset!r}+{size!r} is not valid (at most "
            f"{catalogs.MAX_IMAGE_BYTES} bytes from an offset of 0 or more); run `builders verify`")
    assert "is not valid (at most 100 bytes" in one_line(row["shard"], 0, 101, max_bytes=100)
    length = (build / "shards" / row["shard"]).stat().st_size
    assert one_line(row["shard"], length - 10, 11, item="image y") == \
        f"shard {build / 'shards' / row['shard']} is truncated at image y"
    assert cat.read_bytes(row["shard"], length - 10, 10) == (build / "shards" / row["shard"]).read_bytes()[-10:]
    (build / "shards" / "a-folder").mkdir()
    os.mkfifo(build / "shards" / "a-fifo.tar")
    for name in ("a-folder", "a-fifo.tar"):
        assert one_line(name, 0, 10) == \
            f"catalog {build}: shard {name} is not a regular file; rebuild or copy the shards folder"
    assert "cannot be opened (No such file or directory)" in one_line("missing.tar", 0, 10)
    assert "leaves the catalog's shards/ folder" in one_line("../catalog.parquet", 0, 10)
    assert "is not a file name under shards/" in one_line(["a", "list"], 0, 10)
    (build / "shards" / "inside-link.tar").symlink_to(build / "shards" / row["shard"])  # resolves inside: read
    assert cat.read_bytes("inside-link.tar", row["offset"], row["size"]) == data
    (build / "shards" / "outside-link.tar").symlink_to(build / "catalog.parquet")
    assert "(a link out of the build)" in one_line("outside-link.tar", 0, 10)
    assert sorted(cat._fds) == sorted([row["shard"], "inside-link.tar"])  # failures keep no descriptor
    fds = [fd for fd, _ in cat._fds.values()]
    cat._pid = -1  # as in a forked worker: its own descriptors
    assert cat.read_image(row) == data and len(cat._fds) == 1
    cat.close()
    assert cat._fds == {}
    for fd in fds:
        os.close(fd)  # the parent's, as a fork would still hold them
