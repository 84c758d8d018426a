"""Generated Pascal VOC 2012 trees (real VOCdevkit layout, palette PNGs, VOC colormap) with known masks.

Used by the evals tests; scenes are rectangles whose geometry the tests control exactly, so oracle maps and
hand-computed Jaccard values are possible. (The project's `builders sample-data` writes a VOC tree too; this
one exists for exact control: patch-aligned objects, void rings of known width.)
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from evals.voc import voc_colormap

VOID = 255


@dataclass
class Box:
    """An object: VOC class index, box (x0, y0, x1, y1) in pixels of the stored image, fill colour."""

    cls: int
    box: tuple[int, int, int, int]
    color: tuple[int, int, int]


def save_palette_png(labels: np.ndarray, path: Path) -> None:
    img = Image.fromarray(labels.astype(np.uint8), mode="P")
    img.putpalette(voc_colormap().ravel().tolist())
    img.save(path)


def render_scene(objects: list[Box], size: tuple[int, int], void_width: int, background=(128, 128, 128)):
    """RGB image, class map, instance map; void is a ring of ``void_width`` px inside each box's border."""
    width, height = size
    rgb = np.empty((height, width, 3), dtype=np.uint8)
    rgb[:] = background
    classes = np.zeros((height, width), dtype=np.uint8)
    instances = np.zeros((height, width), dtype=np.uint8)
    for instance_id, obj in enumerate(objects, start=1):
        x0, y0, x1, y1 = obj.box
        rgb[y0:y1, x0:x1] = obj.color
        classes[y0:y1, x0:x1] = obj.cls
        instances[y0:y1, x0:x1] = instance_id
    for obj in objects:  # void drawn after all fills, like VOC's border strokes
        x0, y0, x1, y1 = obj.box
        if void_width:
            ring = np.zeros((height, width), dtype=bool)
            ring[y0:y1, x0:x1] = True
            ring[y0 + void_width : y1 - void_width, x0 + void_width : x1 - void_width] = False
            classes[ring] = VOID
            instances[ring] = VOID
    return rgb, classes, instances


def write_voc_tree(root: Path, scenes: dict[str, list[Box]], size=(448, 448), void_width: int = 4) -> Path:
    """Write ``root/voc/VOCdevkit/VOC2012`` with the given scenes as the ``val`` split; returns the data root."""
    voc = Path(root) / "voc" / "VOCdevkit" / "VOC2012"
    for sub in ("JPEGImages", "SegmentationClass", "SegmentationObject", "ImageSets/Segmentation"):
        (voc / sub).mkdir(parents=True, exist_ok=True)
    for image_id, objects in scenes.items():
        rgb, classes, instances = render_scene(objects, size, void_width)
        Image.fromarray(rgb).save(voc / "JPEGImages" / f"{image_id}.jpg", quality=95)
        save_palette_png(classes, voc / "SegmentationClass" / f"{image_id}.png")
        save_palette_png(instances, voc / "SegmentationObject" / f"{image_id}.png")
    (voc / "ImageSets" / "Segmentation" / "val.txt").write_text("".join(f"{i}\n" for i in scenes))
    return Path(root)


# Patch-aligned scenes: boxes at multiples of 32 px in a 448×448 image, i.e. of 16 px after the 224 resize.
RED, GREEN, BLUE = (230, 20, 20), (20, 230, 20), (20, 20, 230)
ORACLE_SCENES = {
    "2007_000001": [Box(8, (64, 96, 224, 288), RED)],  # cat: 5×6 patches at 224
    "2007_000002": [Box(12, (32, 32, 160, 160), GREEN), Box(7, (256, 224, 416, 416), BLUE)],  # dog, car
    "2007_000003": [Box(15, (0, 0, 96, 448), RED), Box(3, (288, 64, 448, 192), GREEN)],  # person, bird
}


def random_scenes(count: int, size=(480, 360), seed: int = 0) -> dict[str, list[Box]]:
    """Non-square images with 1-3 random boxes each (unaligned), for end-to-end runs of real encoders."""
    rng = np.random.default_rng(seed)
    width, height = size
    scenes = {}
    for i in range(count):
        objects = []
        for _ in range(int(rng.integers(1, 4))):
            w = int(rng.integers(width // 8, width * 5 // 12))
            h = int(rng.integers(height // 6, height * 5 // 9))
            x0, y0 = int(rng.integers(0, width - w)), int(rng.integers(0, height - h))
            colour = tuple(int(v) for v in rng.integers(0, 256, 3))
            objects.append(Box(int(rng.integers(1, 21)), (x0, y0, x0 + w, y0 + h), colour))
        scenes[f"2008_{i:06d}"] = objects
    return scenes


# ---------------------------------------------------------------------- labelled toy catalogs
def _jpeg_bytes(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def write_toy_catalog(out_dir: Path, images: list[np.ndarray], labels: list[str | None], name: str = "toy") -> Path:
    """A catalog in the builders' contract: ``out_dir/name/catalog.parquet`` + one webdataset tar shard,
    written with the builders' own shard writer and catalog schema."""
    from builders import schemas
    from builders.shards import ShardWriter
    from slotmim_core.catalogs import BuildInfo

    recipe_dir = Path(out_dir) / name
    shard_dir = recipe_dir / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    shard_name = f"{name}-000000.tar"
    rows = []
    writer = ShardWriter(shard_dir / shard_name)
    for i, (rgb, label) in enumerate(zip(images, labels)):
        key = f"{i:08d}"
        data = _jpeg_bytes(rgb)
        offset = writer.add(key, data, json.dumps({"id": f"toy/{key}", "label": label}).encode())
        rows.append({"id": f"toy/{key}", "source": "toy", "source_split": "train", "source_path": f"toy/{key}.jpg",
                     "label": label, "orig_width": rgb.shape[1], "orig_height": rgb.shape[0],
                     "width": rgb.shape[1], "height": rgb.shape[0], "sha256": hashlib.sha256(data).hexdigest(),
                     "shard": shard_name, "key": key, "offset": offset, "size": len(data)})
    writer.finish()
    schemas.write_table(rows, schemas.CATALOG, recipe_dir / "catalog.parquet")
    BuildInfo(images=len(rows)).write(recipe_dir)  # a finished build (build.json last); no recipe: named by its folder
    return recipe_dir


def separable_images(count_per_class: int, classes: list[tuple[int, int, int]], seed: int = 0, size: int = 96):
    """Images of flat class colours with mild noise: trivially separable by any encoder's features."""
    rng = np.random.default_rng(seed)
    images, labels = [], []
    for class_index, color in enumerate(classes):
        for _ in range(count_per_class):
            noise = rng.integers(-12, 13, size=(size, size, 3))
            images.append(np.clip(np.array(color)[None, None, :] + noise, 0, 255).astype(np.uint8))
            labels.append(f"n{class_index:08d}")
    return images, labels
