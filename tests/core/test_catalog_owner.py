"""The core's catalog (slotmim_core.catalogs): the build record written by the builder and read back through
BuildInfo, the one definition of a finished build, the one shard containment rule as training, the evaluations,
`builders verify` and the viewer apply it, and row access at the tar offset against what webdataset reads."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import webdataset as wds

from builders.query import built_catalogs
from builders.verify import verify
from evals.catalogs import CatalogImages, read_catalog
from evals.manipulation.demos import read_demos
from slotmim.loader import open_catalog
from slotmim_core.catalogs import (
    BUILD_FORMAT,
    BadCatalog,
    BuildInfo,
    Catalog,
    CatalogNotFound,
    ShardInfo,
    finished_builds,
    is_finished,
    shard_path,
)
from slotmim_core.errors import UserError
from tests.helpers import run_cli
from viewer.store import BadRow, Store


def _copy(demo_build: Path, dest: Path) -> Path:
    shutil.copytree(demo_build, dest)
    return dest


def _one_line(fn, *args, error=UserError) -> str:
    with pytest.raises(error) as info:
        fn(*args)
    text = str(info.value)
    assert "\n" not in text and text
    return text


# ------------------------------------------------------------------------------------------- BuildInfo
def test_build_info_round_trip_on_the_demo_build(demo_build, tmp_path):
    raw = (demo_build / "build.json").read_bytes()
    info = BuildInfo.read(demo_build)
    # written by the builder through BuildInfo: the typed record gives back the very bytes
    assert (json.dumps(info.to_dict(), indent=1) + "\n").encode() == raw
    assert info.to_dict() == json.loads(raw) and BuildInfo.from_dict(info.to_dict()) == info
    assert info.recipe == "demo" and info.images == pq.read_metadata(demo_build / "catalog.parquet").num_rows
    assert info.format == BUILD_FORMAT and "format" not in json.loads(raw)  # format 1 writes no key
    assert all(isinstance(s, ShardInfo) for s in info.shards) and sum(s.count for s in info.shards) == info.images
    info.write(tmp_path)
    assert BuildInfo.read(tmp_path) == info and (tmp_path / "build.json").read_bytes() == raw


def test_older_and_newer_build_records(demo_build, tmp_path):
    data = json.loads((demo_build / "build.json").read_text())
    old = {k: v for k, v in data.items() if k not in ("shard_layout", "engine", "resumed_shards", "images_per_s")}
    old["made_by"] = "an older builder"  # a key this version does not know: kept, written back
    info = BuildInfo.from_dict(old)
    assert info.shard_layout == "rank order" and not info.grouped and info.extra == {"made_by": "an older builder"}
    assert info.to_dict()["made_by"] == "an older builder"
    assert BuildInfo.from_dict({"recipe": "hand-made"}).images is None  # every key optional on read
    where = tmp_path / "build.json"
    assert _one_line(BuildInfo.from_dict, {**data, "format": BUILD_FORMAT + 1}, where).startswith(
        f"{where}: build record format {BUILD_FORMAT + 1}, this version reads formats 1 to {BUILD_FORMAT}")
    assert _one_line(BuildInfo.from_dict, {**data, "images": "many"}, where) == (
        f"{where}: images is 'many', expected int or null; the build is damaged: rerun `builders build`")
    assert "shard entry" in _one_line(BuildInfo.from_dict, {**data, "shards": [{"name": "x.tar"}]}, where)
    assert "expected a JSON object" in _one_line(BuildInfo.from_dict, [1, 2], where)


# ------------------------------------------------------------------------------------------- finished builds
def test_a_folder_without_build_json_is_refused_everywhere(demo_build, tmp_path):
    out = tmp_path / "out"
    unfinished = _copy(demo_build, out / "unfinished")
    (unfinished / "build.json").unlink()
    damaged = _copy(demo_build, out / "damaged")
    (damaged / "build.json").write_text("{")
    _copy(demo_build, out / "demo")

    expected = (f"catalog {unfinished}: {unfinished / 'build.json'} is missing, so it is not a finished build (an "
                f"interrupted or hand-made one); rerun `builders build RECIPE --out {out}` to finish it")
    assert _one_line(Catalog.open, unfinished, error=CatalogNotFound) == expected
    assert _one_line(open_catalog, unfinished, error=CatalogNotFound) == expected  # training
    assert _one_line(read_catalog, unfinished) == expected  # the evaluations
    assert _one_line(read_demos, unfinished) == expected  # the manipulation demos
    assert _one_line(Catalog.open, "unfinished", out) == expected.replace(f"catalog {unfinished}:",
                                                                           "catalog unfinished:")
    for command in ("stats", "verify"):  # builders
        proc = run_cli(command, str(unfinished), check=False)
        assert proc.returncode == 2 and " ".join(proc.stderr.split()) == f"error: {expected}", proc.stderr
    # a damaged build.json: not a finished build either (verify names what is wrong with it)
    assert _one_line(Catalog.open, damaged, error=BadCatalog).startswith(f"{damaged / 'build.json'}: not JSON")
    assert not is_finished(unfinished) and not is_finished(damaged) and is_finished(out / "demo")
    assert list(finished_builds(out)) == ["demo"]
    assert list(built_catalogs(out)) == ["demo"]  # builders query, and so the viewer, list only that one
    assert Store(out).names == ["demo"]


# ------------------------------------------------------------------------------------------- containment
def _with_first_shard(build: Path, name: str) -> str:
    tbl = pq.read_table(build / "catalog.parquet")
    shards = tbl.column("shard").to_pylist()
    first = shards[0]
    shards = [name if s == first else s for s in shards]
    pq.write_table(tbl.set_column(tbl.schema.get_field_index("shard"), "shard", pa.array(shards, pa.string())),
                   build / "catalog.parquet")
    return name


@pytest.mark.parametrize("case", ["symlink", "sub-folder", "dotdot"])
def test_one_containment_rule_in_training_evaluations_verify_and_the_viewer(case, demo_build, tmp_path):
    out = tmp_path / "out"
    build = _copy(demo_build, out / "hostile")
    if case == "symlink":  # a shard of the catalog whose file is a link out of the build
        name = sorted(p.name for p in (build / "shards").iterdir())[0]
        outside = tmp_path / "outside.tar"
        shutil.move(build / "shards" / name, outside)
        (build / "shards" / name).symlink_to(outside)
    else:
        name = _with_first_shard(build, "a/b.tar" if case == "sub-folder" else "../../outside.tar")
        if case == "sub-folder":  # the file is even there: still not a shard of a build
            (build / "shards" / "a").mkdir()
            shutil.copy(demo_build / "shards" / "000000.tar", build / "shards" / "a" / "b.tar")
    message = _one_line(shard_path, build, name, error=BadCatalog)
    assert message.startswith(f"catalog {build}: shard") and "rebuild it with `builders build`" in message
    assert {"symlink": "resolves to", "sub-folder": "not a file name directly under shards/",
            "dotdot": "leaves the catalog's shards/ folder"}[case] in message

    assert _one_line(open_catalog, build, error=UserError) == message  # training
    rows = read_catalog(build)
    assert _one_line(CatalogImages, rows, error=BadCatalog) == message  # the evaluations' image reader
    assert f"{message}; not read" in verify(build)  # builders verify
    with pytest.raises(BadRow) as info:  # the viewer
        Store(out).shard_path("hostile", name)
    assert str(info.value) == message


# ------------------------------------------------------------------------------------------- row access
def test_read_image_returns_the_bytes_webdataset_reads(demo_build):
    catalog = Catalog.open(demo_build)
    rows = catalog.read_table(["id", "shard", "key", "offset", "size", "sha256"]).to_pylist()
    by_key = {(r["shard"], r["key"]): r for r in rows}
    seen = 0
    for path, count in catalog.shards:
        name = Path(path).name
        for sample in wds.WebDataset(path, shardshuffle=False, empty_check=False):
            row = by_key[(name, sample["__key__"])]
            assert catalog.read_image(row) == sample["jpg"]
            seen += 1
    assert seen == len(rows) == catalog.num_rows == catalog.info.images
    # a row whose byte range runs past the end of its shard: one line, never a short image
    last = max(rows, key=lambda r: r["offset"])
    bad = {**last, "offset": last["offset"] + 10_000_000}
    assert "is truncated at image" in _one_line(catalog.read_image, bad, error=BadCatalog)
