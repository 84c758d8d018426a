"""Inputs a careless or hostile user produces, through the real `builders build`: malformed COCO-format
JSON is one line naming the file, the JSON path and what was expected (exit 2, nothing written)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import BIN, run_cli
from tests.helpers.sources_raw import jpeg


def _coco_tree(root: Path, doc: bytes | dict) -> Path:
    folder = root / "coco" / "train2017"
    folder.mkdir(parents=True)
    (folder / "000000000001.jpg").write_bytes(jpeg(np.full((32, 48, 3), 120, np.uint8)))
    (root / "coco" / "annotations").mkdir()
    data = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
    (root / "coco" / "annotations" / "instances_train2017.json").write_bytes(data)
    recipe = root / "c.toml"
    recipe.write_text('name = "c"\n[[components]]\nsource = "coco"\nsplits = ["train2017"]\n')
    return recipe


IMAGE = {"id": 1, "file_name": "000000000001.jpg", "width": 48, "height": 32}
CASES = {
    "annotation without image_id": ({"images": [IMAGE], "annotations": [{"id": 5, "bbox": [0, 0, 1, 1]}]},
                                    "annotations[0].image_id must be an integer image id, got 'None'"),
    "images not a list": ({"images": {"id": 1}, "annotations": []}, "top-level 'images' must be a JSON array"),
    "file_name not a string": ({"images": [{**IMAGE, "file_name": 7}], "annotations": []},
                               "images[0].file_name must be a non-empty string, got '7'"),
    "image id missing": ({"images": [{"file_name": "x.jpg"}], "annotations": []}, "images[0].id must be an integer"),
    "image not an object": ({"images": [IMAGE, 3], "annotations": []}, "images[1] must be an object, got '3'"),
    "no images key": ({"annotations": [{"image_id": 1}]}, "no 'images' array"),
    "latin-1 bytes": ('{"images": [{"id": 1, "file_name": "caf\xe9.jpg"}]}'.encode("latin-1"), "not UTF-8 text (byte"),
    "broken json": (b'{"images": [{"id": 1,, }]}', "not a valid COCO-format JSON file"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_malformed_coco_json_is_one_line(tmp_path, case):
    doc, message = CASES[case]
    recipe = _coco_tree(tmp_path / "data", doc)
    out = tmp_path / "out"
    proc = run_cli("build", str(recipe), "--data-root", str(tmp_path / "data"), "--out", str(out),
                   "--workers", "1", check=False)
    err = " ".join(proc.stderr.split())
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and message in err and "instances_train2017.json" in err
    assert not (out / "c" / "catalog.parquet").exists()


def test_well_formed_coco_still_counts_objects(tmp_path):
    doc = {"images": [IMAGE], "annotations": [{"id": 1, "image_id": 1}, {"id": 2, "image_id": 1}]}
    recipe = _coco_tree(tmp_path / "data", doc)
    run_cli("build", str(recipe), "--data-root", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
            "--workers", "1")
    rows = run_cli("query", "SELECT num_objects FROM c", "--out", str(tmp_path / "out"), "--format", "csv").stdout
    assert rows.split() == ["num_objects", "2"]


# ------------------------------------------------------------------ one file must not stop a build (15.10, 15.11)

def _imagenet_zoo(root: Path) -> Path:
    from tests.builders.test_images_fuzz import _dds_unsupported

    cls = root / "imagenet" / "train" / "n01440764"
    cls.mkdir(parents=True)
    img = jpeg(np.full((40, 60, 3), 90, np.uint8))
    (cls / "good_1.JPEG").write_bytes(img)
    (cls / "anim.JPEG").write_bytes(img)  # same stem, two extensions: two ids
    import io

    from PIL import Image
    buf = io.BytesIO()
    Image.new("RGB", (30, 20), (1, 2, 3)).save(buf, "PNG")
    (cls / "anim.png").write_bytes(buf.getvalue())
    (cls / "dds.JPEG").write_bytes(_dds_unsupported())  # a decoder that raises NotImplementedError
    os.mkfifo(cls / "fifo.JPEG")  # reading it would block forever
    (cls / "zero.JPEG").symlink_to("/dev/zero")  # reading it would never end
    (cls / "loop.JPEG").symlink_to(cls / "loop.JPEG")  # ELOOP
    (cls / os.fsdecode(b"caf\xe9.JPEG")).write_bytes(img)  # not UTF-8: cannot be an id or a tar name
    (cls / "up").symlink_to(root / "imagenet")  # a folder loop (must not be walked forever)
    val = root / "imagenet" / "val" / "n01440764"  # the leakage check walks imagenet/val
    val.mkdir(parents=True)
    (val / "v_1.JPEG").write_bytes(img)
    (val / "back").symlink_to(root / "imagenet" / "val")
    recipe = root / "zoo.toml"
    recipe.write_text('name = "zoo"\n[[components]]\nsource = "imagenet"\nsplits = ["train"]\n')
    return recipe


def test_hostile_files_become_rejects_and_the_build_completes(tmp_path):
    recipe = _imagenet_zoo(tmp_path / "data")
    out = tmp_path / "out"
    proc = subprocess.run([str(BIN / "builders"), "build", str(recipe), "--data-root", str(tmp_path / "data"),
                           "--out", str(out), "--workers", "2"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "not UTF-8" in " ".join(proc.stderr.split())  # the skipped name is reported
    import pyarrow.parquet as pq

    kept = pq.read_table(out / "zoo" / "catalog.parquet").to_pylist()
    rejects = {r["id"]: r["reason"] for r in pq.read_table(out / "zoo" / "rejects.parquet").to_pylist()}
    assert sorted(r["id"] for r in kept) == ["imagenet/train/anim", "imagenet/train/anim.png",
                                             "imagenet/train/good_1"]
    assert rejects == {"imagenet/train/dds": "undecodable image", "imagenet/train/fifo": "not a regular file",
                       "imagenet/train/zero": "not a regular file", "imagenet/train/loop": "unreadable file"}
    assert run_cli("verify", "zoo", "--out", str(out)).returncode == 0


def test_duplicate_ids_across_folders_are_an_error(tmp_path):
    root = tmp_path / "data"
    for wnid in ("n1", "n2"):
        (root / "imagenet" / "train" / wnid).mkdir(parents=True)
        (root / "imagenet" / "train" / wnid / "1.JPEG").write_bytes(jpeg(np.zeros((8, 8, 3), np.uint8)))
    recipe = root / "d.toml"
    recipe.write_text('name = "d"\n[[components]]\nsource = "imagenet"\nsplits = ["train"]\n')
    proc = run_cli("build", str(recipe), "--data-root", str(root), "--out", str(tmp_path / "out"), check=False)
    err = " ".join(proc.stderr.split())
    assert proc.returncode == 2 and "two files have the id 'imagenet/train/1'" in err and "Traceback" not in err


# ------------------------------------------------------------------ verify reports damage, never crashes (15.15)

def test_verify_reports_damaged_builds(demo_build, tmp_path):
    import shutil

    import pyarrow.parquet as pq

    def damaged(name: str) -> Path:
        copy = tmp_path / name
        shutil.copytree(demo_build, copy)
        return copy

    cases = []
    a = damaged("a")  # a truncated shard
    shard = sorted((a / "shards").iterdir())[0]
    shard.write_bytes(shard.read_bytes()[:700])
    cases.append((a, "not a readable tar"))
    b = damaged("b")
    (b / "build.json").write_text("{")
    cases.append((b, "build.json: not JSON"))
    b2 = damaged("b2")
    (b2 / "build.json").write_text("[1, 2]")
    cases.append((b2, "build.json: expected a JSON object"))
    c = damaged("c")
    (c / "catalog.parquet").write_bytes(b"PAR1 garbage")
    cases.append((c, "catalog.parquet: not a readable catalog"))
    d = damaged("d")  # a shard name that points outside shards/
    tbl = pq.read_table(d / "catalog.parquet")
    shards = tbl.column("shard").to_pylist()
    shards[0] = "../../../../etc/hostname"
    import pyarrow as pa
    pq.write_table(tbl.set_column(tbl.schema.get_field_index("shard"), "shard", pa.array(shards)),
                   d / "catalog.parquet")
    cases.append((d, "leaves the catalog's shards/ folder"))
    e = damaged("e")  # issue 26 item 13: a shard symlinked out of the build, as training and the viewer refuse it
    first = sorted((e / "shards").iterdir())[0]
    outside = tmp_path / "outside.tar"
    shutil.move(first, outside)
    first.symlink_to(outside)
    cases.append((e, "resolves to"))
    for folder, message in cases:
        proc = run_cli("verify", str(folder), check=False)
        err = " ".join(proc.stderr.split())
        assert proc.returncode == 1 and message in err and "Traceback" not in proc.stderr, (folder, proc.stderr)


@pytest.mark.parametrize("args, message", [
    (["--name", "../victim/rt"], "build name '../victim/rt' is not allowed"),
    (["--name", "/abs/path"], "build name '/abs/path' is not allowed"),
    (["--shard-size-mb", "nan"], "--shard-size-mb nan: expected a positive number"),
    (["--shard-size-mb", "inf"], "--shard-size-mb inf: expected a positive number"),
])
def test_names_and_sizes_are_checked_before_anything_is_written(sample_root, tmp_path, args, message):
    victim = tmp_path / "victim" / "rt"
    victim.mkdir(parents=True)
    (victim / "mine.txt").write_text("keep")
    out = tmp_path / "out"
    proc = run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), *args, check=False)
    assert proc.returncode == 2 and message in " ".join(proc.stderr.split()) and "Traceback" not in proc.stderr
    assert not out.exists() and (victim / "mine.txt").read_text() == "keep"


def test_a_class_folder_whose_name_is_not_utf8_is_skipped_with_a_warning(tmp_path):
    """Issue 26 item 5: a class folder named in latin-1 became a label that Parquet cannot hold: the build
    died in schemas.py after writing a shard (a tar and no build.json). It is skipped, and said so."""
    root = tmp_path / "data"
    img = jpeg(np.full((40, 60, 3), 90, np.uint8))
    for k, wnid in enumerate(("n01440764", os.fsdecode(b"n0\xe9bad"), "n01443537")):
        cls = root / "imagenet" / "train" / wnid
        cls.mkdir(parents=True)
        for i in range(3):
            (cls / f"c{k}_{i}.JPEG").write_bytes(img)  # UTF-8 file names: only the folder's name is not
    recipe = root / "zoo.toml"
    recipe.write_text('name = "zoo"\n[[components]]\nsource = "imagenet"\nsplits = ["train"]\n')
    out = tmp_path / "out"
    proc = subprocess.run([str(BIN / "builders"), "build", str(recipe), "--data-root", str(root), "--out", str(out),
                           "--workers", "1"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    err = " ".join(proc.stderr.split())
    assert "skipped 1 folder name(s)" in err and "not UTF-8" in err, proc.stderr
    import pyarrow.parquet as pq

    kept = pq.read_table(out / "zoo" / "catalog.parquet").to_pylist()
    assert sorted({r["label"] for r in kept}) == ["n01440764", "n01443537"] and len(kept) == 6
    assert sorted({r["label_index"] for r in kept}) == [0, 1]
    assert run_cli("verify", "zoo", "--out", str(out)).returncode == 0


def test_coco_json_stream_empty_object_not_an_object_and_bad_annotations(tmp_path):
    from builders.records import LayoutError
    from builders.sources._cocoformat import iter_top_level, read_images_and_counts

    (tmp_path / "empty.json").write_text("  {  }\n")
    assert list(iter_top_level(tmp_path / "empty.json", {"images"})) == []
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(LayoutError, match=r"not a valid COCO-format JSON file \(expected '\{' at character 0\)"):
        list(iter_top_level(tmp_path / "list.json", {"images"}))
    (tmp_path / "ann.json").write_text(json.dumps({"images": [{"id": 1, "file_name": "a.jpg"}],
                                                   "annotations": [{"image_id": 1}, 7]}))
    with pytest.raises(LayoutError, match=r"annotations\[1\].*an object"):
        read_images_and_counts(tmp_path / "ann.json", ("file_name",))


def test_coco_json_stream_refuses_a_missing_key_or_separator(tmp_path):
    """A file cut after its '{', an array without a comma, two keys without one: one line naming what was expected."""
    from builders.records import LayoutError
    from builders.sources._cocoformat import iter_top_level

    for text, expected in (("{", "expected a key at character 1"),
                           ('{"images": [1 2]}', "expected ',' or ']' in an array at character 14"),
                           ('{"a": 1 "images": []}', "expected ',' or '}' at character 8")):
        path = tmp_path / "bad.json"
        path.write_text(text)
        with pytest.raises(LayoutError) as info:
            list(iter_top_level(path, {"images"}))
        assert f"{path}: not a valid COCO-format JSON file ({expected})" in str(info.value), str(info.value)
        assert "\n" not in str(info.value)


def test_coco_json_stream_values_across_read_chunks(tmp_path, monkeypatch):
    """Numbers and strings cut by the read buffer's edge (8 MiB in a real file; 5 characters here) decode whole: a
    number ending exactly at the edge is not taken before the next chunk says where it ends."""
    from builders.sources import _cocoformat

    doc = {"info": 1234567890123, "images": [{"id": 98765, "file_name": "a-long-file-name.jpg"}, 4444444],
           "licenses": [7], "count": 31415926}
    path = tmp_path / "chunks.json"
    path.write_text(json.dumps(doc, separators=(",", ":")))
    for chunk in (1, 4, 5, 7):
        monkeypatch.setattr(_cocoformat, "CHUNK", chunk)
        got = list(_cocoformat.iter_top_level(path, {"images"}))
        assert got == [("info", 1234567890123), ("images", doc["images"][0]), ("images", 4444444),
                       ("count", 31415926)], chunk
