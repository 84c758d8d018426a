"""Each source reader on a raw tree in its real layout: counts, labels, object counts, provenance,
builds read back, and the one-line exit-2 error for each kind of missing file."""

from __future__ import annotations

import json
import tarfile
from pathlib import Path

import duckdb
import pyarrow.parquet as pq
import pytest
import webdataset as wds
from typer.testing import CliRunner

from builders.build import BuildOptions, build
from builders.cli import app
from builders.sources import get_source
from builders.sources._cocoformat import read_images_and_counts
from tests.helpers.sources_raw import Painter, write_objects365_v1, write_world


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    return write_world(tmp_path_factory.mktemp("world"))


def recipe_file(tmp_path: Path, name: str, components: str, extra: str = "") -> str:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\ntype = "Scene"\nprovenance = "test"\n{extra}\n{components}')
    return str(path)


def component(source: str, splits=None, count="all", options: str = "") -> str:
    s = f'[[components]]\nsource = "{source}"\ncount = {json.dumps(count)}\n'
    if splits:
        s += f"splits = {json.dumps(splits)}\n"
    if options:
        s += f"options = {{ {options} }}\n"
    return s


def run_build(root, out, recipe, **kw):
    kw.setdefault("workers", 1)
    return build(BuildOptions(recipe=recipe, data_root=root, out=out, **kw))


def catalog(out: Path, name: str) -> list[dict]:
    return pq.read_table(out / name / "catalog.parquet").to_pylist()


def records(source: str, root: Path, splits, **options):
    src = get_source(source, options)
    src.check(root / src.dirname, splits)
    return src, list(src.records(root / src.dirname, splits))


# ------------------------------------------------------------------------------------------ readers

def test_imagenet_labels_and_listing(world):
    src, recs = records("imagenet", world.root, ["train"])
    assert {r.id: r.label for r in recs} == world.facts["imagenet_train"]
    wnids = sorted(set(world.facts["imagenet_train"].values()))
    assert all(r.label_index == wnids.index(r.label) for r in recs)
    listing = world.root / "imagenet" / "files.txt"
    listing.write_text("\n".join(str(p.relative_to(world.root / "imagenet"))
                                 for p in sorted((world.root / "imagenet").rglob("*.JPEG"))) + "\n")
    try:
        _, listed = records("imagenet", world.root, ["train", "val"], listing="files.txt")
    finally:
        listing.unlink()
    _, walked = records("imagenet", world.root, ["train", "val"])
    assert [r.to_row() for r in listed] == [r.to_row() for r in walked]


def test_coco_object_counts_and_streaming(world, monkeypatch):
    _, recs = records("coco", world.root, ["train2017", "unlabeled2017", "val2017"])
    facts = world.facts["coco"]
    assert {r.id: r.num_objects for r in recs} == {k: v["num_objects"] for k, v in facts.items()}
    assert all(r.meta["coco_image_id"] == facts[r.id]["image_id"] for r in recs)
    assert any(r.num_objects == 0 for r in recs if r.source_split == "train2017")  # listed, no annotation
    # The streaming JSON reader agrees with json.load, also when every element straddles a chunk.
    from builders.sources import _cocoformat
    monkeypatch.setattr(_cocoformat, "CHUNK", 61)
    path = world.root / "coco/annotations/instances_train2017.json"
    images, counts = read_images_and_counts(path, ("id", "file_name"))
    doc = json.loads(path.read_text())
    assert images == [{"id": i["id"], "file_name": i["file_name"]} for i in doc["images"]]
    assert sum(counts.values()) == len(doc["annotations"])


def test_lvis_resolves_coco_files(world):
    _, recs = records("lvis", world.root, ["train", "val"])
    facts = world.facts["lvis"]
    assert {r.id: r.num_objects for r in recs} == {k: v["num_objects"] for k, v in facts.items()}
    for r in recs:
        split = facts[r.id]["coco_split"]
        assert r.source_path == f"coco/{split}/{r.id.rsplit('/', 1)[1]}.jpg"
        assert (world.root / r.source_path).is_file()
        assert r.meta["coco_image_id"] == int(r.id.rsplit("/", 1)[1])
    assert sum(r.source_path.startswith("coco/val2017/") for r in recs) == 4


def test_objects365_v2_and_v1(world, tmp_path):
    src, recs = records("objects365", world.root, ["train"])
    assert src.details["version"] == "v2"
    expected = dict(world.facts["objects365"])
    on_disk = {r.id: r.num_objects for r in recs if r.id not in world.facts["objects365_missing"]}
    assert on_disk == expected
    assert all(r.source_path.startswith("objects365/train/patch") for r in recs)
    v1 = tmp_path / "v1"
    facts: dict = {}
    write_objects365_v1(v1, Painter(3), facts)
    src, recs = records("objects365", v1, ["train"])
    assert src.details["version"] == "v1"
    assert {r.id: r.num_objects for r in recs} == facts["objects365_v1"]
    out = tmp_path / "out"
    info = run_build(v1, out, recipe_file(tmp_path, "o365", component("objects365")))
    assert info["sources"]["objects365"]["version"] == "v1"
    assert info["images"] == 5


def test_openimages_box_counts_and_require_boxes(world):
    _, recs = records("openimages", world.root, ["train"])
    assert {r.id: r.num_objects for r in recs} == world.facts["openimages"]
    _, boxed = records("openimages", world.root, ["train"], require_boxes=True)
    assert {r.id for r in boxed} == {k for k, v in world.facts["openimages"].items() if v}


def test_cc12m_reads_only_successes_by_offset(world, tmp_path):
    src, recs = records("cc12m", world.root, ["train"])
    facts = world.facts["cc12m"]
    assert {r.id for r in recs} == set(facts)  # no failed rows, no incomplete shard
    assert src.details["incomplete_shards"] == ["00002.tar", "00003.tar"]
    assert src.details["failed_downloads"] == 4
    loaded = dict((r.id, payload) for r, payload in src.load(world.root / "cc12m", recs))
    for r in recs:
        assert r.meta["caption"] == facts[r.id]["caption"] and r.meta["url"] == facts[r.id]["url"]
        with tarfile.open(world.root / "cc12m" / facts[r.id]["tar"]) as tf:
            assert loaded[r.id] == tf.extractfile(r.meta["member"]).read()
    # A full build: the caption and url reach the catalog and the shard's JSON sidecar.
    out = tmp_path / "out"
    info = run_build(world.root, out, recipe_file(tmp_path, "cc", component("cc12m")), check_leakage=False)
    assert info["images"] == len(facts) and info["sources"]["cc12m"]["incomplete_shards"] == ["00002.tar", "00003.tar"]
    rows = {r["id"]: r for r in catalog(out, "cc")}
    assert {k: json.loads(v["meta"])["caption"] for k, v in rows.items()} == {k: v["caption"] for k, v in facts.items()}
    assert all(r["source_path"] == f"cc12m/{facts[k]['tar']}" for k, r in rows.items())
    shards = sorted(str(p) for p in (out / "cc" / "shards").glob("*.tar"))
    for sample in wds.WebDataset(shards, shardshuffle=False):
        side = json.loads(sample["json"])
        assert side["meta"]["url"] == facts[side["id"]]["url"]


def test_cc12m_missing_member_is_a_reject(world, tmp_path):
    import shutil
    root = tmp_path / "data"
    shutil.copytree(world.root / "cc12m", root / "cc12m")
    tar = root / "cc12m" / "00001.tar"
    data = tar.read_bytes()
    tar.write_bytes(data[: len(data) // 2])  # a tar truncated by a killed download
    out = tmp_path / "out"
    info = run_build(root, out, recipe_file(tmp_path, "cc", component("cc12m")), check_leakage=False)
    assert info["rejects"].get("missing tar member", 0) >= 1
    rejects = pq.read_table(out / "cc" / "rejects.parquet").to_pylist()
    assert all(r["source_path"] == "cc12m/00001.tar" for r in rejects)


def test_lvis_build_provenance(world, tmp_path):
    out = tmp_path / "out"
    run_build(world.root, out, recipe_file(tmp_path, "lv", component("lvis")), check_leakage=False)
    rows = catalog(out, "lv")
    assert {r["id"]: r["num_objects"] for r in rows} == {k: v["num_objects"] for k, v in world.facts["lvis"].items()}
    assert {(r["source"], r["source_split"]) for r in rows} == {("lvis", "train"), ("lvis", "val")}
    con = duckdb.connect()
    n = con.execute("SELECT count(*) FROM read_parquet(?) WHERE source_path LIKE 'coco/val2017/%' "
                    "AND json_extract(meta, '$.coco_split') = '\"val2017\"'",
                    [str(out / "lv/catalog.parquet")]).fetchone()[0]
    assert n == 4


# ------------------------------------------------------------------------------- missing-file errors

def cli_error(root: Path, out: Path, recipe: str) -> str:
    result = CliRunner().invoke(app, ["build", recipe, "--data-root", str(root), "--out", str(out)])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip().startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    assert not any(out.rglob("build.json")) if out.exists() else True
    return lines[0]


def test_missing_files_one_line_exit_2(world, tmp_path):
    import shutil
    r = tmp_path / "d"
    out = tmp_path / "out"
    cases = []

    def fresh(*names):
        shutil.rmtree(r, ignore_errors=True)
        r.mkdir()
        for n in names:
            shutil.copytree(world.root / n, r / n)
        return r

    def rf(src, **kw):
        return recipe_file(tmp_path, f"t{len(cases)}", component(src, **kw))

    # coco: image folder, annotation file
    fresh("coco")
    shutil.rmtree(r / "coco/unlabeled2017")
    cases.append((cli_error(r, out, "coco-plus"), "unlabeled2017"))
    fresh("coco")
    (r / "coco/annotations/instances_train2017.json").unlink()
    cases.append((cli_error(r, out, "coco-plus"), "instances_train2017.json"))
    # lvis: annotation file, the COCO folder its images live in
    fresh("lvis", "coco")
    (r / "lvis/lvis_v1_val.json").unlink()
    cases.append((cli_error(r, out, rf("lvis")), "lvis_v1_val.json"))
    fresh("lvis", "coco")
    shutil.rmtree(r / "coco/val2017")
    cases.append((cli_error(r, out, rf("lvis")), "val2017"))
    # objects365: annotation file, patch folders
    fresh("objects365")
    (r / "objects365/zhiyuan_objv2_train.json").unlink()
    cases.append((cli_error(r, out, rf("objects365")), "zhiyuan_objv2_train.json"))
    fresh("objects365")
    for p in (r / "objects365/train").glob("patch*"):
        shutil.rmtree(p)
    cases.append((cli_error(r, out, rf("objects365")), "patch"))
    fresh("objects365")
    cases.append((cli_error(r, out, rf("objects365", options='version = "v1"')), "objects365_train.json"))
    # openimages: image folder; box CSV when require_boxes
    fresh("openimages")
    shutil.rmtree(r / "openimages/train")
    cases.append((cli_error(r, out, rf("openimages")), "openimages/train"))
    fresh("openimages")
    (r / "openimages/oidv6-train-annotations-bbox.csv").unlink()
    cases.append((cli_error(r, out, rf("openimages", options="require_boxes = true")), "annotations-bbox.csv"))
    # cc12m: no tars, no parquet, a parquet whose tar is gone
    fresh("cc12m")
    for p in (r / "cc12m").glob("*.tar"):
        p.unlink()
    cases.append((cli_error(r, out, "cc-241k"), "*.tar"))
    fresh("cc12m")
    for p in (r / "cc12m").glob("*.parquet"):
        p.unlink()
    cases.append((cli_error(r, out, "cc-241k"), "*.parquet"))
    fresh("cc12m")
    (r / "cc12m/00001.tar").unlink()
    cases.append((cli_error(r, out, "cc-241k"), "00001.tar"))
    # imagenet: split folder; listing file named by the recipe but absent
    fresh("imagenet")
    shutil.rmtree(r / "imagenet/train")
    cases.append((cli_error(r, out, "inet-241k"), "imagenet/train"))
    fresh("imagenet")
    cases.append((cli_error(r, out, rf("imagenet", options='listing = "nope.txt"')), "nope.txt"))
    # a whole source folder of a multi-source recipe
    fresh("imagenet", "coco", "openimages", "lvis")
    cases.append((cli_error(r, out, "detsoup"), "objects365"))
    # a broken annotation file: one line, no traceback
    fresh("coco")
    p = r / "coco/annotations/instances_train2017.json"
    p.write_text(p.read_text()[:-100])
    cases.append((cli_error(r, out, "coco-plus"), "not a valid COCO-format JSON"))
    for line, needle in cases:
        assert needle in line, (needle, line)
