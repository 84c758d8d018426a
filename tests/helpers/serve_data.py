"""Output roots for the `builders serve` tests: the demo build plus a hostile copy of it."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

HOSTILE = "<script>window.__pwned = 1</script><img src=x onerror=\"window.__pwned = 2\">"


def write_catalog(build: Path, tbl: pa.Table) -> None:
    tmp = build / ".catalog.parquet.tmp"
    pq.write_table(tbl, tmp)
    os.replace(tmp, build / "catalog.parquet")


def make_serve_root(demo_build: Path, root: Path) -> Path:
    """An output root: the demo build; `hostile`, a copy whose labels carry markup and whose first rows are
    frames of one video (so the time line has something to show), with a near-duplicates report."""
    out = root / "cats"
    shutil.copytree(demo_build, out / "demo")
    hostile = out / "hostile"
    shutil.copytree(demo_build, hostile)
    tbl = pq.read_table(hostile / "catalog.parquet").sort_by("id")
    n = tbl.num_rows
    labels = [HOSTILE if i % 3 == 0 else v for i, v in enumerate(tbl.column("label").to_pylist())]
    video = ["vid-<b>1</b>" if i < 8 else None for i in range(n)]
    times = [5.0 * i if i < 8 else None for i in range(n)]
    frames = [150 * i if i < 8 else None for i in range(n)]
    for name, values, typ in (("label", labels, pa.string()), ("video_uid", video, pa.string()),
                              ("frame_time_s", times, pa.float64()), ("frame_index", frames, pa.int64())):
        tbl = tbl.set_column(tbl.schema.get_field_index(name), name, pa.array(values, typ))
    write_catalog(hostile, tbl)
    ids = tbl.column("id").to_pylist()
    pq.write_table(pa.table({"id": ids[10:14], "source": ["imagenet"] * 4, "other_id": ids[20:24],
                             "other_source": ["coco"] * 4, "distance": pa.array([1, 2, 0, 3], pa.int32()),
                             "cross_source": [True] * 4}), hostile / "near_duplicates.parquet")
    return out


def make_results(res: Path) -> Path:
    """A results folder as slotmim-eval leaves one: objectness and manipulation result JSONs for three
    pre-training datasets (objectness and success exactly linear, so Pearson r = 1; one name holds markup)
    and a picture under pictures/."""
    import hashlib

    from PIL import Image

    from evals.results import make_record, write_result

    for ds, jac, succ in (("coco-plus", 41.0, 61.5), ("inet-241k", 35.0, 49.5), ("<i>x</i>", 30.0, 39.5)):
        tag = hashlib.md5(ds.encode()).hexdigest()[:6]
        rec = make_record("objectness", "timm:vit", "jaccard", jac, method="slotmim", pretrain_dataset=ds,
                          task="voc2012-val")
        write_result(res / f"obj-{tag}.json", "objectness", [rec])
        recs = [make_record("manipulation", "timm:vit", "success_rate", succ + s, method="slotmim",
                            pretrain_dataset=ds, task=t, seed=s) for t in ("door-open", "hammer") for s in (0, 1)]
        write_result(res / f"man-{tag}.json", "manipulation", recs)
    (res / "pictures").mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (40, 30), (200, 10, 10)).save(res / "pictures" / "maps.png")
    return res


# WordNet id -> ImageNet class name, as ILSVRC's LOC_synset_mapping.txt gives them, for the sample's classes
# (and two it does not have, as the real file lists all 1,000).
SYNSETS = {
    "n01440764": "tench, Tinca tinca", "n01443537": "goldfish, Carassius auratus",
    "n01530575": "brambling, Fringilla montifringilla", "n01843383": "toucan", "n02085620": "Chihuahua",
    "n02123045": "tabby, tabby cat", "n02504458": "African elephant, Loxodonta africana",
    "n03085013": "computer keyboard, keypad", "n03417042": "garbage truck, dustcart",
    "n03954731": "plane, carpenter's plane, woodworking plane", "n04254680": "soccer ball",
    "n15075141": "toilet tissue, toilet paper, bathroom tissue",
}


def make_named_build(sample_root: Path, root: Path) -> Path:
    """`builders build demo` from a copy of the sample tree that also carries ImageNet's synset mapping file
    (`imagenet/LOC_synset_mapping.txt`), as the Kaggle ILSVRC release does; returns the build folder."""
    from tests.helpers import run_cli

    data = root / "data"
    shutil.copytree(sample_root, data)
    (data / "sample" / "imagenet" / "LOC_synset_mapping.txt").write_text(
        "".join(f"{k} {v}\n" for k, v in sorted(SYNSETS.items())))
    run_cli("build", "demo", "--data-root", str(data), "--out", str(root / "cats"), "--workers", "2")
    return root / "cats" / "demo"
