"""Loader throughput: two views + masks per second per core, from shards vs. ImageFolder + PIL.

Both pipelines produce the same thing (two 224 views with iBOT's augmentations and two blockwise
masks per image) in one process on one core. The baseline reads the raw JPEGs at their original
size with torchvision's ImageFolder and applies torchvision transforms; ours streams the catalog's
shards (images stored with the shorter side <= 512) through `slotmim.loader`. Our loader leaves the
photometric ops to the device (`slotmim.photometric.apply`, batched); the second ratio charges
their cost on this CPU to the loader too, for CPU-only training.

    python benchmarks/bench_train_loader.py [--images 160] [--raw-size 1024x768] [--work DIR]

The raw tree (ImageNet layout, procedurally generated) and its catalog are built under --work with
the real `builders build`; the figures are printed as a ratio measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image, ImageDraw, ImageFilter  # noqa: E402

torch.set_num_threads(1)


def make_raw_tree(root: Path, num_images: int, size: tuple[int, int], seed: int = 0) -> None:
    """imagenet/train/<wnid>/*.JPEG with smooth multi-object scenes at the given original size."""
    rng = np.random.default_rng(seed)
    width, height = size
    for i in range(num_images):
        wnid = f"n{1000000 + i % 8:08d}"
        folder = root / "imagenet" / "train" / wnid
        folder.mkdir(parents=True, exist_ok=True)
        base = rng.integers(0, 255, (6, 8, 3)).astype(np.uint8)
        img = Image.fromarray(base).resize((width, height), Image.BICUBIC)
        draw = ImageDraw.Draw(img)
        for _ in range(6):
            x0, y0 = rng.integers(0, width - 50), rng.integers(0, height - 50)
            x1, y1 = x0 + rng.integers(40, width // 3), y0 + rng.integers(40, height // 3)
            draw.ellipse((x0, y0, x1, y1), fill=tuple(int(v) for v in rng.integers(0, 255, 3)))
        img = img.filter(ImageFilter.GaussianBlur(1.0))
        noise = rng.normal(0, 6, (height, width, 3))
        img = Image.fromarray(np.clip(np.asarray(img) + noise, 0, 255).astype(np.uint8))
        img.save(folder / f"{wnid}_{i}.JPEG", quality=90)


def build_catalog(work: Path) -> Path:
    recipe = work / "bench.toml"
    recipe.write_text('name = "bench"\ndescription = "loader benchmark"\ntype = "Object"\nprovenance = "generated"\n'
                      '[defaults]\nshard_size_mb = 4\n'
                      '[[components]]\nsource = "imagenet"\nsplits = ["train"]\ncount = "all"\n')
    builders = Path(sys.executable).parent / "builders"
    subprocess.run([str(builders), "build", str(recipe), "--data-root", str(work / "raw"),
                    "--out", str(work / "catalogs"), "--workers", "1"], check=True, capture_output=True)
    return work / "catalogs" / "bench" / "catalog.parquet"


def prepared_catalog(work: Path, num_images: int, size: tuple[int, int]) -> Path:
    """The benchmark catalog under ``work``: the raw tree and the build made only where they are missing
    (so a ``--work`` folder is reused across runs)."""
    if not (work / "raw").exists():
        make_raw_tree(work / "raw", num_images, size)
    catalog = work / "catalogs" / "bench" / "catalog.parquet"
    return catalog if catalog.is_file() else build_catalog(work)


def baseline_loader(raw: Path, batch_size: int):
    """ImageFolder + PIL + torchvision transforms (iBOT's two global crops) + BEiT masks."""
    from torchvision import datasets, transforms

    from slotmim.masking import BlockMasking

    class GaussianBlur:  # DINO/iBOT's PIL blur
        def __init__(self, p):
            self.p = p

        def __call__(self, img):
            return img.filter(ImageFilter.GaussianBlur(random.uniform(0.1, 2.0))) if random.random() < self.p else img

    class Solarize:
        def __init__(self, p):
            self.p = p

        def __call__(self, img):
            from PIL import ImageOps

            return ImageOps.solarize(img) if random.random() < self.p else img

    flip_jitter = [transforms.RandomHorizontalFlip(),
                   transforms.RandomApply([transforms.ColorJitter(0.4, 0.4, 0.2, 0.1)], p=0.8),
                   transforms.RandomGrayscale(p=0.2)]
    crop = transforms.RandomResizedCrop(224, scale=(0.08, 1.0), interpolation=transforms.InterpolationMode.BICUBIC)
    to_tensor = transforms.PILToTensor()
    view1 = transforms.Compose([crop, *flip_jitter, GaussianBlur(1.0), to_tensor])
    view2 = transforms.Compose([crop, *flip_jitter, GaussianBlur(0.1), Solarize(0.2), to_tensor])
    masking = BlockMasking((14, 14))
    rng = random.Random(0)

    def two_views(img):
        return view1(img), view2(img), torch.from_numpy(masking(rng)), torch.from_numpy(masking(rng))

    dataset = datasets.ImageFolder(str(raw / "imagenet" / "train"), transform=two_views)
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=0, drop_last=True)


def ours_loader(catalog_path: Path, batch_size: int):
    from slotmim.config import load_preset
    from slotmim.loader import StreamPlan, make_loader, open_catalog

    cfg = load_preset("slotmim-vitb16-coco-plus")
    cfg.train.batch_size = batch_size
    cfg.train.shuffle_buffer = 64
    return make_loader(open_catalog(catalog_path), cfg, 0, 1, StreamPlan(), num_workers=0)


def samples_per_s(loader, batch_size: int, batches: int, with_photometric: bool = False) -> float:
    from slotmim import photometric

    it = iter(loader)
    next(it)  # warm-up (shuffle buffer fill, first decode)
    start = time.perf_counter()
    for _ in range(batches):
        batch = next(it)
        if with_photometric:
            for v in ("1", "2"):
                photometric.apply(batch["view" + v].float() / 255, batch["photometric" + v])
    return batches * batch_size / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=160)
    parser.add_argument("--raw-size", default="1024x768", help="original size of the raw JPEGs, WxH")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--work", type=Path, help="where to put the raw tree and catalog (default: a temp dir)")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.raw_size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        catalog = prepared_catalog(work, args.images, size)
        base = samples_per_s(baseline_loader(work / "raw", args.batch_size), args.batch_size, args.batches)
        ours = samples_per_s(ours_loader(catalog, args.batch_size), args.batch_size, args.batches)
        ours_cpu = samples_per_s(ours_loader(catalog, args.batch_size), args.batch_size, args.batches, True)
    print(f"raw JPEGs {size[0]}x{size[1]}, shards at shorter side <= 512, two 224 views + 2 masks, 1 process, 1 thread")
    print(f"baseline ImageFolder+PIL+torchvision:          {base:7.1f} samples/s/core")
    print(f"slotmim loader (photometric on the device):    {ours:7.1f} samples/s/core  "
          f"ratio {ours / base:5.2f}x (target >= 1.5x)")
    print(f"slotmim loader + photometric on this CPU:      {ours_cpu:7.1f} samples/s/core  "
          f"ratio {ours_cpu / base:5.2f}x")


if __name__ == "__main__":
    main()
