"""Raw trees in the real on-disk layouts of every DetSoup / Table-1 source, generated small.

Used by tests/test_sources_*.py and tests/test_detsoup*.py. Every file is what the real tool or
release writes: COCO/LVIS/Objects365 annotation JSON with the real top-level structure and fields,
img2dataset webdataset shards (`webdataset.TarWriter`, keys `SSSSSIIII`, a per-shard parquet with
failed rows, a `_stats.json`), the Open Images box CSV header, the VOC devkit tree. Images are small
procedural scenes (`builders.sample_data.render_scene`), all distinct, plus planted copies:

* `openimages/train/<id>.jpg` = byte copy of an ImageNet train image (exact cross-source duplicate)
* `objects365/train/patch1/objects365_v2_*.jpg` = byte copy of a COCO train2017 image
* `openimages` image = byte copy of an ImageNet val image (leakage into imagenet-val)
* a CC12M member = byte copy of a VOC 2012 val image (leakage into voc2012-val)
* `openimages` image = the same scene as an Objects365 image, re-encoded smaller (a near duplicate)
* LVIS val references COCO val2017 images (the leakage the issue describes)
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from builders.sample_data import render_scene, voc_maps

WNIDS = ("n01440764", "n01530575", "n02085620")


def jpeg(arr: np.ndarray, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


@dataclass
class World:
    root: Path
    facts: dict = field(default_factory=dict)


class Painter:
    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def scene(self, n_objects: int | None = None, w: int | None = None, h: int | None = None):
        w = w or int(self.rng.integers(72, 120))
        h = h or int(self.rng.integers(64, 100))
        n = n_objects if n_objects is not None else int(self.rng.integers(1, 4))
        return render_scene(self.rng, w, h, n, object_scale=(0.2, 0.35))

    def image(self, **kw) -> bytes:
        return jpeg(self.scene(**kw)[0])


def coco_doc(images: list[dict], annotations: list[dict], categories: list[dict], description: str) -> dict:
    return {"info": {"description": description, "url": "http://cocodataset.org", "version": "1.0", "year": 2017,
                     "contributor": "tests", "date_created": "2017/09/01"},
            "licenses": [{"url": "http://creativecommons.org/licenses/by/2.0/", "id": 4,
                          "name": "Attribution License"}],
            "images": images, "annotations": annotations, "categories": categories}


def bbox_ann(ann_id: int, image_id: int, cat: int, extra: dict | None = None) -> dict:
    x, y = (ann_id * 7) % 40, (ann_id * 3) % 30
    return {"id": ann_id, "image_id": image_id, "category_id": cat, "bbox": [x, y, 20.5, 14.25],
            "area": 292.6, "iscrowd": 0, **(extra or {})}


def write_imagenet(root: Path, p: Painter, facts: dict, train_per_class: int = 6, val_per_class: int = 2) -> None:
    n_val = 1
    facts["imagenet_train"], facts["imagenet_val"] = {}, {}
    for wnid in WNIDS:
        for j in range(train_per_class):
            path = root / "imagenet" / "train" / wnid / f"{wnid}_{j + 1}.JPEG"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(p.image(n_objects=1))
            facts["imagenet_train"][f"imagenet/train/{wnid}_{j + 1}"] = wnid
        for _ in range(val_per_class):
            path = root / "imagenet" / "val" / wnid / f"ILSVRC2012_val_{n_val:08d}.JPEG"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(p.image(n_objects=1))
            facts["imagenet_val"][str(path.relative_to(root))] = wnid
            n_val += 1


def write_coco(root: Path, p: Painter, facts: dict, counts=(("train2017", 12), ("unlabeled2017", 8), ("val2017", 6))):
    cats = [{"supercategory": "vehicle", "id": i, "name": f"class{i}"} for i in (1, 2, 3, 5, 90)]
    (root / "coco" / "annotations").mkdir(parents=True, exist_ok=True)
    image_id, ann_id = 30, 1000
    facts["coco"] = {}
    for split, count in counts:
        folder = root / "coco" / split
        folder.mkdir(parents=True, exist_ok=True)
        images, anns = [], []
        for j in range(count):
            image_id += 7 + j
            arr, objects = p.scene()
            fname = f"{image_id:012d}.jpg"
            (folder / fname).write_bytes(jpeg(arr))
            h, w = arr.shape[:2]
            images.append({"license": 4, "file_name": fname, "coco_url": f"http://images.cocodataset.org/{split}/{fname}",
                           "height": h, "width": w, "date_captured": "2013-11-14 17:02:52",
                           "flickr_url": f"http://farm4.staticflickr.com/{image_id}.jpg", "id": image_id})
            n = 0 if (split == "train2017" and j == 2) else len(objects) + (1 if j % 4 == 0 else 0)
            for k in range(n):  # j % 4 == 0: one extra crowd region, counted like COCO's 7.3/img
                ann_id += 1
                extra = {"segmentation": {"counts": [0, 5, 10], "size": [h, w]}, "iscrowd": 1} if k == len(objects) \
                    else {"segmentation": [[1.0, 2.0, 10.0, 2.0, 10.0, 9.0]]}
                anns.append(bbox_ann(ann_id, image_id, cats[k % len(cats)]["id"], extra))
            facts["coco"][f"coco/{split}/{image_id:012d}"] = {"num_objects": None if split == "unlabeled2017" else n,
                                                              "image_id": image_id, "split": split, "file": fname}
        if split == "unlabeled2017":
            doc = coco_doc(images, [], cats, "COCO 2017 Unlabeled")
            doc.pop("annotations")
            (root / "coco" / "annotations" / "image_info_unlabeled2017.json").write_text(json.dumps(doc))
        else:
            (root / "coco" / "annotations" / f"instances_{split}.json").write_text(
                json.dumps(coco_doc(images, anns, cats, "COCO 2017 Dataset"), indent=None))


def write_lvis(root: Path, facts: dict, train_ids: list[int], val_ids: list[tuple[int, str]]) -> None:
    """LVIS v1 JSON over COCO images: train from train2017, val from train2017 and val2017."""
    (root / "lvis").mkdir(parents=True, exist_ok=True)
    cats = [{"id": i + 1, "name": f"thing_{i}", "synset": f"thing.n.0{i + 1}", "synonyms": [f"thing_{i}"],
             "def": "a thing", "instance_count": 3, "image_count": 2, "frequency": "cfr"[i % 3]} for i in range(4)]
    coco = {v["image_id"]: v for v in facts["coco"].values()}
    facts["lvis"] = {}
    ann_id = 1
    for split, entries in (("train", [(i, "train2017") for i in train_ids]), ("val", val_ids)):
        images, anns = [], []
        for k, (image_id, coco_split) in enumerate(entries):
            c = coco[image_id]
            images.append({"date_captured": "2013-11-14 17:02:52", "neg_category_ids": [2], "id": image_id,
                           "license": 4, "height": 64, "width": 96, "flickr_url": "http://farm4.staticflickr.com/x.jpg",
                           "coco_url": f"http://images.cocodataset.org/{coco_split}/{c['file']}",
                           "not_exhaustive_category_ids": []})
            n = 1 + (k * 5) % 4
            for _ in range(n):
                anns.append({"area": 120.5, "id": ann_id, "segmentation": [[1.0, 1.0, 9.0, 1.0, 9.0, 8.0]],
                             "image_id": image_id, "bbox": [1.0, 1.0, 8.0, 7.0], "category_id": 1 + ann_id % 4})
                ann_id += 1
            facts["lvis"][f"lvis/{split}/{image_id:012d}"] = {"num_objects": n, "coco_split": coco_split,
                                                              "coco_id": f"coco/{coco_split}/{image_id:012d}"}
        doc = {"info": {"description": "LVIS v1", "version": "1.0", "year": 2020}, "licenses": [],
               "images": images, "annotations": anns, "categories": cats}
        (root / "lvis" / f"lvis_v1_{split}.json").write_text(json.dumps(doc))


def write_objects365_v2(root: Path, p: Painter, facts: dict, per_patch=(5, 4), copies: dict[str, bytes] | None = None,
                        missing: int = 1) -> None:
    base = root / "objects365"
    cats = [{"name": n, "id": i + 1} for i, n in enumerate(("Person", "Sneakers", "Chair", "Hat"))]
    images, anns = [], []
    facts["objects365"] = {}
    image_id, ann_id = 1, 1
    for patch, count in enumerate(per_patch):
        folder = base / "train" / f"patch{patch}"
        folder.mkdir(parents=True, exist_ok=True)
        for j in range(count):
            version = "v1" if patch == 0 else "v2"
            name = f"objects365_{version}_{image_id:08d}.jpg"
            data = (copies or {}).get(f"patch{patch}/{j}") or p.image()
            (folder / name).write_bytes(data)
            n = 1 + (image_id * 3) % 5
            images.append({"height": 80, "id": image_id, "license": 5, "width": 100,
                           "file_name": f"images/{version}/patch{patch}/{name}", "url": ""})
            for _ in range(n):
                anns.append(bbox_ann(ann_id, image_id, 1 + ann_id % 4, {"isfake": 0, "isreflected": 0}))
                ann_id += 1
            facts["objects365"][f"objects365/train/{name[:-4]}"] = n
            image_id += 1
    for _ in range(missing):  # listed in the JSON, not on disk (a patch archive that lost a file)
        name = f"objects365_v2_{image_id:08d}.jpg"
        images.append({"height": 80, "id": image_id, "license": 5, "width": 100,
                       "file_name": f"images/v2/patch1/{name}", "url": ""})
        anns.append(bbox_ann(ann_id, image_id, 1))
        facts.setdefault("objects365_missing", []).append(f"objects365/train/{name[:-4]}")
        image_id += 1
    (base / "zhiyuan_objv2_train.json").write_text(json.dumps(coco_doc(images, anns, cats, "Objects365 v2")))


def write_objects365_v1(root: Path, p: Painter, facts: dict, count: int = 5) -> None:
    base = root / "objects365"
    (base / "train").mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    facts["objects365_v1"] = {}
    ann_id = 1
    for image_id in range(1, count + 1):
        name = f"obj365_train_{image_id:012d}.jpg"
        (base / "train" / name).write_bytes(p.image())
        n = image_id % 3 + 1
        images.append({"file_name": name, "height": 80, "width": 100, "id": image_id})
        for _ in range(n):
            anns.append(bbox_ann(ann_id, image_id, 1))
            ann_id += 1
        facts["objects365_v1"][f"objects365/train/{name[:-4]}"] = n
    (base / "objects365_train.json").write_text(json.dumps(coco_doc(images, anns, [{"name": "person", "id": 1}],
                                                                    "Objects365 v1")))


BBOX_HEADER = ["ImageID", "Source", "LabelName", "Confidence", "XMin", "XMax", "YMin", "YMax", "IsOccluded",
               "IsTruncated", "IsGroupOf", "IsDepiction", "IsInside"]


def write_openimages(root: Path, p: Painter, facts: dict, count: int = 10, boxed: int = 7,
                     copies: list[bytes] = ()) -> None:
    folder = root / "openimages" / "train"
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    facts["openimages"] = {}
    blobs = [*copies, *(p.image() for _ in range(count - len(copies)))]
    for j, data in enumerate(blobs):
        image_id = f"{(j + 1) * 0x9e3779b97f4a7c15 % (1 << 64):016x}"
        (folder / f"{image_id}.jpg").write_bytes(data)
        n = (j % 3) + 1 if j < boxed else None
        for k in range(n or 0):
            rows.append([image_id, "xclick", "/m/01g317", "1", "0.1", "0.5", "0.2", "0.6", "0", "0", str(k % 2),
                         "0", "0"])
        facts["openimages"][f"openimages/train/{image_id}"] = n
    with open(root / "openimages" / "oidv6-train-annotations-bbox.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(BBOX_HEADER)
        w.writerows(rows)
    with open(root / "openimages" / "oidv7-class-descriptions-boxable.csv", "w", newline="") as f:
        csv.writer(f).writerows([["LabelName", "DisplayName"], ["/m/01g317", "Person"], ["/m/0k4j", "Car"]])


def write_cc12m(root: Path, p: Painter, facts: dict, shards=((8, 3), (5, 1)), incomplete: int = 2,
                copies: dict[int, bytes] | None = None) -> None:
    """img2dataset webdataset output: NNNNN.tar (successes only), NNNNN.parquet (every row),
    NNNNN_stats.json; plus `incomplete` tars without parquet (a shard still downloading)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    import webdataset as wds

    folder = root / "cc12m"
    folder.mkdir(parents=True, exist_ok=True)
    facts["cc12m"] = {}
    n_global = 0
    for shard_id, (total, failed) in enumerate([*shards, *[(3, 0)] * incomplete]):
        rows = {k: [] for k in ("url", "caption", "key", "status", "error_message", "width", "height",
                                "original_width", "original_height", "exif", "sha256")}
        with wds.TarWriter(str(folder / f"{shard_id:05d}.tar")) as sink:
            for i in range(total):
                key = f"{shard_id:05d}{i:04d}"
                url = f"https://example.org/cc12m/{shard_id}/{i}.jpg"
                caption = f"a photo of thing {shard_id}-{i} <PERSON> on a table"
                ok = i >= failed
                rows["url"].append(url)
                rows["caption"].append(caption)
                rows["key"].append(key)
                rows["status"].append("success" if ok else "failed_to_download")
                rows["error_message"].append(None if ok else "HTTP Error 404: Not Found")
                if ok:
                    data = (copies or {}).get(n_global) or p.image()
                    n_global += 1
                    img = Image.open(io.BytesIO(data))
                    meta = {"url": url, "caption": caption, "key": key, "status": "success", "error_message": None,
                            "width": img.width, "height": img.height, "original_width": img.width,
                            "original_height": img.height, "exif": "{}", "sha256": None}
                    sink.write({"__key__": key, "jpg": data, "txt": caption, "json": json.dumps(meta).encode()})
                    for k in ("width", "height", "original_width", "original_height"):
                        rows[k].append(meta[k])
                    if shard_id < len(shards):
                        facts["cc12m"][f"cc12m/{key}"] = {"caption": caption, "url": url, "tar": f"{shard_id:05d}.tar"}
                else:
                    for k in ("width", "height", "original_width", "original_height"):
                        rows[k].append(None)
                rows["exif"].append(None)
                rows["sha256"].append(None)
        if shard_id < len(shards):
            pq.write_table(pa.table(rows), folder / f"{shard_id:05d}.parquet")
            (folder / f"{shard_id:05d}_stats.json").write_text(json.dumps(
                {"count": total, "successes": total - failed, "failed_to_download": failed, "failed_to_resize": 0,
                 "status_dict": {"success": total - failed, "HTTP Error 404: Not Found": failed}}))


def write_voc(root: Path, p: Painter, facts: dict, count: int = 6, val: int = 4) -> list[bytes]:
    base = root / "voc" / "VOCdevkit" / "VOC2012"
    for sub in ("JPEGImages", "SegmentationClass", "SegmentationObject", "ImageSets/Segmentation"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    names, val_bytes = [], []
    for j in range(count):
        name = f"2008_{j * 11 + 5:06d}"
        arr, objects = p.scene()
        data = jpeg(arr)
        (base / "JPEGImages" / f"{name}.jpg").write_bytes(data)
        cls_map, inst_map = voc_maps(objects, arr.shape[1], arr.shape[0])
        Image.fromarray(cls_map, mode="L").save(base / "SegmentationClass" / f"{name}.png")
        Image.fromarray(inst_map, mode="L").save(base / "SegmentationObject" / f"{name}.png")
        names.append(name)
        if j < val:
            val_bytes.append(data)
    (base / "ImageSets/Segmentation/val.txt").write_text("\n".join(names[:val]) + "\n")
    (base / "ImageSets/Segmentation/train.txt").write_text("\n".join(names[val:]) + "\n")
    facts["voc_val"] = [f"voc/VOCdevkit/VOC2012/JPEGImages/{n}.jpg" for n in names[:val]]
    return val_bytes


def write_world(root: Path, seed: int = 7) -> World:
    """The DetSoup world: every source, the evaluation sets, and the planted copies."""
    root = Path(root)
    p = Painter(seed)
    facts: dict = {}
    write_imagenet(root, p, facts)
    write_coco(root, p, facts)
    voc_val = write_voc(root, p, facts)
    coco = facts["coco"]
    train_ids = [v["image_id"] for v in coco.values() if v["split"] == "train2017"]
    val_ids = [v["image_id"] for v in coco.values() if v["split"] == "val2017"]
    # LVIS train: 8 COCO train2017 images; LVIS val: 3 more train2017 images + 4 val2017 images.
    write_lvis(root, facts, train_ids[:8], [(i, "train2017") for i in train_ids[8:11]] +
               [(i, "val2017") for i in val_ids[:4]])
    inet_train = sorted((root / "imagenet" / "train").rglob("*.JPEG"))
    inet_val = sorted((root / "imagenet" / "val").rglob("*.JPEG"))
    coco_train = sorted((root / "coco" / "train2017").glob("*.jpg"))
    # Near duplicate: the same scene in Objects365 (original) and Open Images (smaller, re-encoded).
    near_arr, _ = p.scene(n_objects=3, w=112, h=96)
    near_o365 = jpeg(near_arr, quality=95)
    near_oi = Image.fromarray(near_arr).resize((100, 86), Image.Resampling.BICUBIC)
    buf = io.BytesIO()
    near_oi.save(buf, format="JPEG", quality=80)
    oi_copies = [inet_train[4].read_bytes(), inet_val[1].read_bytes(), buf.getvalue()]
    write_openimages(root, p, facts, copies=oi_copies)
    write_objects365_v2(root, p, facts, copies={"patch1/0": coco_train[5].read_bytes(), "patch0/2": near_o365})
    write_cc12m(root, p, facts, copies={2: voc_val[0]})
    oi_ids = list(facts["openimages"])
    facts["planted"] = {
        "exact": [(oi_ids[0], f"imagenet/train/{inet_train[4].stem}"),
                  ("objects365/train/objects365_v2_00000006", f"coco/train2017/{coco_train[5].stem}")],
        "imagenet_val_leak": (oi_ids[1], str(inet_val[1].relative_to(root))),
        "near": (oi_ids[2], "objects365/train/objects365_v1_00000003"),
        "voc_leak": str(facts["voc_val"][0]),
        "lvis_val2017": [f"lvis/val/{i:012d}" for i in val_ids[:4]],
        "lvis_in_coco": len(train_ids[:8]) + 3,
    }
    return World(root, facts)


def copy_world(world: World, dest: Path, only: tuple[str, ...]) -> Path:
    """A data root with only some of the world's source folders (for missing-file tests)."""
    dest.mkdir(parents=True, exist_ok=True)
    for name in only:
        shutil.copytree(world.root / name, dest / name)
    return dest
