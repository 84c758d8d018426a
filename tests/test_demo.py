"""The demo end to end through the CLI: build, read every shard back with webdataset, SQL, stats, verify."""

from __future__ import annotations

import hashlib
import io
import json
import shutil

import duckdb
import pyarrow.parquet as pq
import pytest
import webdataset as wds
from PIL import Image

from tests.helpers import run_cli


def test_demo_build_outputs(demo_build):
    for name in ("catalog.parquet", "build.json", "rejects.parquet", "shards"):
        assert (demo_build / name).exists(), name
    info = json.loads((demo_build / "build.json").read_text())
    assert info["recipe"] == "demo" and info["images"] == 360
    assert info["sources"]["imagenet"]["kept"] == 200 and info["sources"]["coco"]["kept"] == 160
    assert len(info["shards"]) > 1  # the demo recipe asks for 2 MB shards
    assert sum(s["count"] for s in info["shards"]) == 360
    assert not list(demo_build.rglob("*.tmp*")), "temporary files left behind"
    tbl = pq.read_table(demo_build / "catalog.parquet")
    assert tbl.num_rows == 360
    assert len(set(tbl.column("id").to_pylist())) == 360


def test_every_image_reads_back_with_webdataset(demo_build):
    rows = {r["key"]: r for r in pq.read_table(demo_build / "catalog.parquet").to_pylist()}
    shards = sorted(str(p) for p in (demo_build / "shards").glob("*.tar"))
    seen = 0
    for sample in wds.WebDataset(shards, shardshuffle=False, empty_check=False):
        row = rows[sample["__key__"]]
        assert hashlib.sha256(sample["jpg"]).hexdigest() == row["sha256"]
        assert len(sample["jpg"]) == row["size"]
        side = json.loads(sample["json"])
        assert side["id"] == row["id"] and side["source"] == row["source"]
        img = Image.open(io.BytesIO(sample["jpg"]))
        assert img.format == "JPEG" and img.mode == "RGB"
        assert img.size == (row["width"], row["height"])
        assert min(img.size) <= 512
        with open(demo_build / "shards" / row["shard"], "rb") as f:  # the byte offset is exact
            f.seek(row["offset"])
            assert f.read(row["size"]) == sample["jpg"]
        seen += 1
    assert seen == len(rows)


def test_catalog_columns_and_provenance(demo_build, sample_root):
    con = duckdb.connect()
    cat = str(demo_build / "catalog.parquet")
    labels = con.execute(f"SELECT label, min(label_index), max(label_index), count(*) FROM '{cat}' "
                         "WHERE source = 'imagenet' GROUP BY label ORDER BY label").fetchall()
    assert len(labels) == 10 and all(r[3] == 20 and r[1] == r[2] for r in labels)
    assert [r[1] for r in labels] == list(range(10))
    coco = con.execute(f"SELECT source_split, count(*), count(num_objects), min(num_objects) FROM '{cat}' "
                       "WHERE source = 'coco' GROUP BY 1 ORDER BY 1").fetchall()
    assert coco == [("train2017", 100, 100, 2), ("unlabeled2017", 60, 0, None)] or \
        (coco[0][:3] == ("train2017", 100, 100) and coco[1][:3] == ("unlabeled2017", 60, 0))
    for row in con.execute(f"SELECT source_path, orig_width, orig_height, width, height FROM '{cat}'").fetchall():
        path, ow, oh, w, h = row
        assert (sample_root / "sample" / path).is_file()
        assert min(w, h) == min(min(ow, oh), 512)
    # The EXIF-rotated sample is stored upright: its stored size is the display size.
    rot = con.execute(f"SELECT orig_width, orig_height FROM '{cat}' WHERE id = 'imagenet/train/n02085620_1'").fetchone()
    with Image.open(sample_root / "sample/imagenet/train/n02085620/n02085620_1.JPEG") as im:
        assert rot == (im.size[1], im.size[0])


def test_query_formats(demo_build):
    out = str(demo_build.parent)
    csv = run_cli("query", "SELECT source, count(*) AS n FROM demo GROUP BY source ORDER BY source",
                  "--out", out, "--format", "csv").stdout
    assert csv.splitlines() == ["source,n", "coco,160", "imagenet,200"]
    js = json.loads(run_cli("query", "SELECT count(*) AS n FROM catalogs WHERE catalog = 'demo'",
                            "--out", out, "--format", "json").stdout)
    assert js == [{"n": 360}]
    table = run_cli("query", "SELECT label, count(*) FROM demo WHERE label IS NOT NULL GROUP BY 1",
                    "--out", out).stdout
    assert "n01440764" in table
    pq_out = demo_build.parent / "q.parquet"
    run_cli("query", "SELECT id, sha256 FROM demo", "--out", out, "--format", "parquet", "--output", str(pq_out))
    assert pq.read_table(pq_out).num_rows == 360
    pq_out.unlink()


def test_query_is_read_only(demo_build, tmp_path):
    out = str(demo_build.parent)
    for sql in ("CREATE TABLE x AS SELECT 1", f"COPY (SELECT 1) TO '{tmp_path}/x.csv'", "DROP VIEW demo",
                "INSERT INTO demo SELECT * FROM demo"):
        proc = run_cli("query", sql, "--out", out, check=False)
        assert proc.returncode == 2 and "only read queries" in proc.stderr, sql
    assert not (tmp_path / "x.csv").exists()
    proc = run_cli("query", "SELECT * FROM nope", "--out", out, check=False)
    assert proc.returncode == 2 and "demo" in proc.stderr  # names the views that exist


def test_stats_table1(demo_build, sample_root):
    out = str(demo_build.parent)
    st = json.loads(run_cli("stats", "demo", "--out", out, "--json").stdout)
    assert st["table1"]["#Image"] == 360
    assert st["table1"]["#Class"] == 10
    assert st["table1"]["Video"] is False
    # #Obj/Img is over the images whose object count is known: the COCO train2017 images, counted here from
    # the instances file the generator wrote (independently of the readers and of the stats code)
    ann = json.loads((sample_root / "sample" / "coco" / "annotations" / "instances_train2017.json").read_text())
    per_image = {img["id"]: 0 for img in ann["images"]}
    for a in ann["annotations"]:
        per_image[a["image_id"]] += 1
    want = sum(per_image.values()) / len(per_image)
    assert st["table1"]["#Obj/Img"] == pytest.approx(want, abs=0.05) and want > 1
    text = run_cli("stats", "demo", "--out", out).stdout
    assert "#Obj/Img" in text and "per source" in text


def test_verify_ok_and_detects_corruption(demo_build, tmp_path):
    out = str(demo_build.parent)
    assert "ok" in run_cli("verify", "demo", "--out", out).stderr
    copy = tmp_path / "demo"
    shutil.copytree(demo_build, copy)
    row = pq.read_table(copy / "catalog.parquet").slice(5, 1).to_pylist()[0]
    with open(copy / "shards" / row["shard"], "r+b") as f:  # flip one byte inside one image
        f.seek(row["offset"] + row["size"] // 2)
        b = f.read(1)
        f.seek(row["offset"] + row["size"] // 2)
        f.write(bytes([b[0] ^ 0xFF]))
    proc = run_cli("verify", str(copy), check=False)
    assert proc.returncode == 1
    assert row["key"] in proc.stderr and "sha256" in proc.stderr
    (copy / "shards" / row["shard"]).unlink()
    proc = run_cli("verify", str(copy), check=False)
    assert proc.returncode == 1 and "missing" in proc.stderr


def test_list_shows_recipes_and_sources(sample_root):
    text = run_cli("list", "--data-root", str(sample_root / "sample")).stdout
    for name in ("demo", "inet-241k", "coco-plus", "imagenet", "coco"):
        assert name in text
    assert "241,690" in text


def test_build_demo_without_arguments(tmp_path):
    """`builders build demo` on a fresh folder creates the sample tree under ./datasets/sample."""
    run_cli("build", "demo", cwd=tmp_path, env={"SLOTMIM_DATA": None, "SLOTMIM_CATALOGS": None})
    assert (tmp_path / "datasets/sample/imagenet/train").is_dir()
    assert (tmp_path / "catalogs/demo/build.json").is_file()
    csv = run_cli("query", "SELECT count(*) AS n FROM demo", "--format", "csv", cwd=tmp_path).stdout
    assert csv.split() == ["n", "360"]
