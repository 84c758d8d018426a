"""The embedded sample: a raw data tree in the real on-disk layouts, generated procedurally.

Every image is a scene of textured polygonal objects on a smooth background, drawn from a fixed seed,
so the exact object masks are known. What gets written under DIR:

    imagenet/train/<wnid>/<wnid>_<n>.JPEG   object-centric (one large object), 10 classes x 20
    imagenet/val/<wnid>/ILSVRC2012_val_<n>.JPEG   10 classes x 5
    coco/{train2017,val2017,unlabeled2017}/<12-digit id>.jpg   multi-object scenes
    coco/annotations/instances_{train,val}2017.json   COCO format: images, annotations (polygons,
                                                      bbox, area, iscrowd), categories
    voc/VOCdevkit/VOC2012/{JPEGImages,SegmentationClass,SegmentationObject,ImageSets/Segmentation}
                                                      palette PNGs, void (255) on object borders

Like the real datasets it also holds a few awkward files: CMYK JPEGs and a PNG saved as .JPEG (as in
ILSVRC-2012), a grayscale image (as in COCO), an EXIF-rotated JPEG, and sizes from 160 to 720 pixels.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from slotmim_core.voc import voc_palette

# The 20 Pascal VOC classes; each gets a shape, a colour and a texture, so they are learnable.
VOC_CLASSES = ("aeroplane", "bicycle", "bird", "boat", "bottle", "bus", "car", "cat", "chair", "cow",
               "diningtable", "dog", "horse", "motorbike", "person", "pottedplant", "sheep", "sofa",
               "train", "tvmonitor")
SHAPES = ("ellipse", "rectangle", "triangle", "star", "hexagon", "cross", "diamond")
IMAGENET_WNIDS = ("n01440764", "n01530575", "n01843383", "n02085620", "n02123045", "n02504458",
                  "n03085013", "n03417042", "n03954731", "n04254680")
SAMPLE_SEED = 20250611
SAMPLE_IMAGES = len(IMAGENET_WNIDS) * (20 + 5) + (100 + 30 + 60) + 60  # write_imagenet + write_coco + write_voc


def class_colour(class_index: int) -> np.ndarray:
    hue = (class_index * 0.61803) % 1.0
    h6 = hue * 6
    x = 1 - abs(h6 % 2 - 1)
    rgb = [(1, x, 0), (x, 1, 0), (0, 1, x), (0, x, 1), (x, 0, 1), (1, 0, x)][int(h6) % 6]
    return np.array([40 + 200 * v for v in rgb], dtype=np.float32)


@dataclass
class SceneObject:
    class_index: int  # 0-based into VOC_CLASSES
    polygon: list[tuple[float, float]]
    mask: np.ndarray  # bool, visible part after occlusion


def shape_polygon(shape: str, cx: float, cy: float, rx: float, ry: float, angle: float) -> list[tuple[float, float]]:
    if shape == "ellipse":
        pts = [(math.cos(t), math.sin(t)) for t in np.linspace(0, 2 * math.pi, 40, endpoint=False)]
    elif shape == "rectangle":
        pts = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    elif shape == "triangle":
        pts = [(0, -1), (1, 0.8), (-1, 0.8)]
    elif shape == "star":
        pts = [((1.0 if k % 2 == 0 else 0.45) * math.cos(k * math.pi / 5 - math.pi / 2),
                (1.0 if k % 2 == 0 else 0.45) * math.sin(k * math.pi / 5 - math.pi / 2)) for k in range(10)]
    elif shape == "hexagon":
        pts = [(math.cos(k * math.pi / 3), math.sin(k * math.pi / 3)) for k in range(6)]
    elif shape == "cross":
        a = 0.35
        pts = [(-a, -1), (a, -1), (a, -a), (1, -a), (1, a), (a, a), (a, 1), (-a, 1), (-a, a), (-1, a),
               (-1, -a), (-a, -a)]
    else:  # diamond
        pts = [(0, -1), (0.7, 0), (0, 1), (-0.7, 0)]
    ca, sa = math.cos(angle), math.sin(angle)
    return [(cx + rx * (x * ca - y * sa), cy + ry * (x * sa + y * ca)) for x, y in pts]


def background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A smooth two-colour gradient plus low-frequency noise, computed small and upsampled."""
    sw, sh = max(2, width // 16), max(2, height // 16)
    yy, xx = np.mgrid[0:sh, 0:sw].astype(np.float32)
    c0, c1 = rng.uniform(60, 200, 3), rng.uniform(60, 200, 3)
    direction = rng.uniform(0, 2 * math.pi)
    t = xx * math.cos(direction) + yy * math.sin(direction)
    t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    small = c0 * (1 - t[..., None]) + c1 * t[..., None] + rng.normal(0, 14, (sh, sw, 3))
    up = Image.fromarray(np.clip(small, 0, 255).astype(np.uint8)).resize((width, height), Image.Resampling.BICUBIC)
    return np.asarray(up, dtype=np.float32).copy()


def render_scene(rng: np.random.Generator, width: int, height: int, n_objects: int,
                 classes: list[int] | None = None, object_scale: tuple[float, float] = (0.12, 0.3),
                 centered: bool = False) -> tuple[np.ndarray, list[SceneObject]]:
    """RGB uint8 image and its objects (visible masks, back to front) for one procedural scene."""
    img = background(rng, width, height)
    occupied = np.zeros((height, width), dtype=np.int32) - 1
    objects: list[SceneObject] = []
    short = min(width, height)
    for k in range(n_objects):
        cls = classes[k] if classes else int(rng.integers(len(VOC_CLASSES)))
        shape = SHAPES[cls % len(SHAPES)]
        r = rng.uniform(*object_scale) * short
        rx, ry = r * rng.uniform(0.75, 1.3), r * rng.uniform(0.75, 1.3)
        if centered:
            cx, cy = width / 2 + rng.uniform(-0.1, 0.1) * width, height / 2 + rng.uniform(-0.1, 0.1) * height
        else:
            cx, cy = rng.uniform(rx, width - rx), rng.uniform(ry, height - ry)
        poly = shape_polygon(shape, cx, cy, rx, ry, rng.uniform(0, math.pi))
        canvas = Image.new("L", (width, height), 0)
        ImageDraw.Draw(canvas).polygon(poly, fill=255)
        mask = np.asarray(canvas) > 127
        if mask.sum() < 64:
            continue
        ys, xs = np.nonzero(mask)
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        colour = class_colour(cls) * rng.uniform(0.85, 1.15)
        # Texture: stripes for odd classes, blotches for even ones; plus shading toward one side.
        if cls % 2:
            period = 6 + cls % 5 * 3
            tex = 0.8 + 0.2 * np.sign(np.sin((xx + yy * (cls % 3 - 1)) * 2 * math.pi / period))
        else:
            tex = 0.85 + 0.15 * np.sin(xx / (4 + cls % 4)) * np.cos(yy / (5 + cls % 3))
        shade = 0.8 + 0.4 * ((xx - cx) / (2 * rx + 1) + 0.5).clip(0, 1)
        local = mask[y0:y1, x0:x1]
        region = img[y0:y1, x0:x1]
        region[local] = (colour[None] * (tex[local] * shade[local])[:, None]).clip(0, 255)
        occupied[mask] = len(objects)
        objects.append(SceneObject(cls, poly, mask))
    for i, obj in enumerate(objects):
        obj.mask = occupied == i
    grain = rng.integers(-3, 4, img.shape[:2], dtype=np.int16)[..., None]  # sensor-like grain
    return np.clip(img + grain, 0, 255).astype(np.uint8), objects


def voc_maps(objects: list[SceneObject], width: int, height: int, void_px: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """SegmentationClass (class index + 1) and SegmentationObject (instance id) maps with a void (255)
    band around each object's outline, the way the VOC annotators marked uncertain borders."""
    cls_map = np.zeros((height, width), dtype=np.uint8)
    inst_map = np.zeros((height, width), dtype=np.uint8)
    edge = np.zeros((height, width), dtype=bool)
    covered = np.zeros((height, width), dtype=bool)  # by objects in front of the current one
    for i in reversed(range(len(objects))):
        obj = objects[i]
        cls_map[obj.mask] = obj.class_index + 1
        inst_map[obj.mask] = i + 1
        outline = Image.new("L", (width, height), 0)
        ImageDraw.Draw(outline).line(obj.polygon + obj.polygon[:1], fill=255, width=2 * void_px, joint="curve")
        edge |= (np.asarray(outline) > 0) & ~covered
        covered |= obj.mask
    cls_map[edge] = 255
    inst_map[edge] = 255
    return cls_map, inst_map


def _jpeg(arr: np.ndarray, quality: int = 92, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=quality, **kw)
    return buf.getvalue()


def _palette_png(arr: np.ndarray, path: Path) -> None:
    img = Image.fromarray(arr, mode="P")
    img.putpalette(voc_palette())
    img.save(path)


def _polygon_annotation(obj: SceneObject, ann_id: int, image_id: int) -> dict:
    ys, xs = np.nonzero(obj.mask)
    x0, y0, x1, y1 = int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1
    return {"id": ann_id, "image_id": image_id, "category_id": obj.class_index + 1,
            "segmentation": [[round(v, 2) for p in obj.polygon for v in p]],
            "area": float(obj.mask.sum()), "bbox": [x0, y0, x1 - x0, y1 - y0], "iscrowd": 0}


def _tick(n: int) -> None:
    """The default per-image progress hook: nothing."""


def write_imagenet(root: Path, rng: np.random.Generator, train_per_class: int = 20, val_per_class: int = 5,
                   on_image: Callable[[int], None] = _tick) -> int:
    n = 0
    val_counter = 1
    for ci, wnid in enumerate(IMAGENET_WNIDS):
        for split, count in (("train", train_per_class), ("val", val_per_class)):
            folder = root / "imagenet" / split / wnid
            folder.mkdir(parents=True, exist_ok=True)
            for j in range(count):
                w, h = int(rng.integers(160, 721)), int(rng.integers(160, 601))
                arr, _ = render_scene(rng, w, h, 1, classes=[ci * 2], object_scale=(0.28, 0.4), centered=True)
                if split == "train":
                    path = folder / f"{wnid}_{j + 1}.JPEG"
                else:
                    path = folder / f"ILSVRC2012_val_{val_counter:08d}.JPEG"
                    val_counter += 1
                if split == "train" and ci == 1 and j < 2:  # CMYK JPEGs, as 22 files of ILSVRC-2012 train
                    buf = io.BytesIO()
                    Image.fromarray(arr).convert("CMYK").save(buf, format="JPEG", quality=92)
                    path.write_bytes(buf.getvalue())
                elif split == "train" and ci == 2 and j == 0:  # a PNG named .JPEG, as in ILSVRC-2012
                    Image.fromarray(arr).save(path, format="PNG")
                elif split == "train" and ci == 3 and j == 0:  # EXIF orientation 6 (rotate 90 on display)
                    exif = Image.Exif()
                    exif[0x0112] = 6
                    path.write_bytes(_jpeg(np.ascontiguousarray(np.rot90(arr, 1)), exif=exif.tobytes()))
                else:
                    path.write_bytes(_jpeg(arr))
                n += 1
                on_image(1)
    return n


def write_coco(root: Path, rng: np.random.Generator, counts: dict[str, int] | None = None,
               on_image: Callable[[int], None] = _tick) -> int:
    counts = counts or {"train2017": 100, "val2017": 30, "unlabeled2017": 60}
    categories = [{"id": i + 1, "name": c, "supercategory": "sample"} for i, c in enumerate(VOC_CLASSES)]
    (root / "coco" / "annotations").mkdir(parents=True, exist_ok=True)
    image_id = 9
    n = 0
    for split, count in counts.items():
        folder = root / "coco" / split
        folder.mkdir(parents=True, exist_ok=True)
        images, annotations = [], []
        for j in range(count):
            image_id += int(rng.integers(1, 40))
            w, h = int(rng.choice([640, 480, 500, 427, 612, 375])), int(rng.choice([480, 427, 640, 375, 333]))
            arr, objects = render_scene(rng, w, h, int(rng.integers(2, 7)))
            if split == "train2017" and j == 3:  # COCO has grayscale images
                arr = np.repeat(np.asarray(Image.fromarray(arr).convert("L"))[..., None], 3, axis=2)
                data = _jpeg(arr[..., 0])
            else:
                data = _jpeg(arr, quality=int(rng.integers(80, 96)))
            fname = f"{image_id:012d}.jpg"
            (folder / fname).write_bytes(data)
            images.append({"id": image_id, "file_name": fname, "width": w, "height": h, "license": 1,
                           "coco_url": f"http://images.cocodataset.org/{split}/{fname}",
                           "date_captured": "2013-11-14 16:28:13"})
            for obj in objects:
                if obj.mask.any():
                    annotations.append(_polygon_annotation(obj, len(annotations) + 1 + image_id * 100, image_id))
            n += 1
            on_image(1)
        if split != "unlabeled2017":
            doc = {"info": {"description": "slotmim-data procedural COCO-format sample", "version": "1.0",
                            "year": 2017}, "licenses": [{"id": 1, "name": "CC0", "url": ""}],
                   "images": images, "annotations": annotations, "categories": categories}
            (root / "coco" / "annotations" / f"instances_{split}.json").write_text(json.dumps(doc))
    return n


def write_voc(root: Path, rng: np.random.Generator, count: int = 60, val_count: int = 40,
              on_image: Callable[[int], None] = _tick) -> int:
    base = root / "voc" / "VOCdevkit" / "VOC2012"
    for sub in ("JPEGImages", "SegmentationClass", "SegmentationObject", "ImageSets/Segmentation"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    names = []
    for j in range(count):
        name = f"2007_{j * 7 + 27:06d}"
        w, h = int(rng.choice([500, 480, 375, 353])), int(rng.choice([375, 333, 500, 281]))
        arr, objects = render_scene(rng, w, h, int(rng.integers(1, 4)), object_scale=(0.15, 0.32))
        cls_map, inst_map = voc_maps(objects, w, h)
        (base / "JPEGImages" / f"{name}.jpg").write_bytes(_jpeg(arr))
        _palette_png(cls_map, base / "SegmentationClass" / f"{name}.png")
        _palette_png(inst_map, base / "SegmentationObject" / f"{name}.png")
        names.append(name)
        on_image(1)
    seg = base / "ImageSets" / "Segmentation"
    (seg / "val.txt").write_text("\n".join(names[:val_count]) + "\n")
    (seg / "train.txt").write_text("\n".join(names[val_count:]) + "\n")
    (seg / "trainval.txt").write_text("\n".join(names) + "\n")
    return count


def write_sample_tree(root: Path, seed: int = SAMPLE_SEED, on_image: Callable[[int], None] = _tick) -> dict[str, int]:
    """Write the whole sample tree under `root` (atomically: built in a temporary folder, then renamed);
    `on_image(1)` after each of its SAMPLE_IMAGES images (progress)."""
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} exists and is not empty; choose an empty or new folder")
    tmp = root.with_name(f".{root.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        counts = {
            "imagenet": write_imagenet(tmp, np.random.default_rng([seed, 1]), on_image=on_image),
            "coco": write_coco(tmp, np.random.default_rng([seed, 2]), on_image=on_image),
            "voc": write_voc(tmp, np.random.default_rng([seed, 3]), on_image=on_image),
        }
        (tmp / "SAMPLE.json").write_text(json.dumps({"generator": "builders.sample_data", "seed": seed,
                                                     "images": counts}, indent=1))
        if root.exists():
            root.rmdir()
        os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return counts
