"""Two small measured gaps to the reference code (CVMI-Lab/SlotMIM) that docs/training.md lists.

- masks: the mean masked patches of `slotmim.masking.BlockMasking` (target `int(ratio * H * W)`) against
  the same generator with the reference's float target (data/datasets.py: `high = ratio * H * W`), on
  the 14x14 grid with the presets' settings (ratio U(0.1, 0.5), blocks >= 16, aspect 0.3), `--masks` each;
- blur: mean |PIL ImageFilter.GaussianBlur (the reference's) - slotmim.photometric.gaussian_blur| in 1/255
  per sigma, on 224 px resizes of generated JPEGs (PIL's uint8 rounding included).

    python benchmarks/bench_reference_gaps.py [--masks 60000] [--images 8]
"""

from __future__ import annotations

import argparse
import random
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageFilter

from slotmim.masking import BlockMasking
from slotmim.photometric import gaussian_blur

sys.path.insert(0, str(Path(__file__).parent))
from bench_train_loader import make_raw_tree  # noqa: E402


class FloatTargetMasking(BlockMasking):
    """BlockMasking with the reference's float target: blocks are added while count < ratio * H * W."""

    def __call__(self, rng: random.Random) -> np.ndarray:
        mask = np.zeros((self.height, self.width), dtype=bool)
        target = rng.uniform(self.ratio_min, self.ratio_max) * self.height * self.width
        count = 0
        while count < target:
            added = self._add_block(mask, target - count, rng)
            if added == 0:
                break
            count += added
        return mask


def masks(n: int) -> None:
    for cls in (BlockMasking, FloatTargetMasking):
        generator, rng = cls((14, 14), 0.1, 0.5, 16, 0.3), random.Random(0)
        counts = [int(generator(rng).sum()) for _ in range(n)]
        print(f"{cls.__name__:20s} {n} masks: mean {statistics.mean(counts):.2f} of 196 patches masked, "
              f"standard error {statistics.stdev(counts) / n ** 0.5:.3f}", flush=True)


def blur(num_images: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        make_raw_tree(Path(tmp), num_images, (640, 480))
        files = sorted(Path(tmp).rglob("*.JPEG"))[:num_images]
        images = [Image.open(f).convert("RGB").resize((224, 224), Image.BICUBIC) for f in files]
    for sigma in (0.1, 0.5, 1.0, 1.5, 2.0):
        diffs = []
        for img in images:
            pil = np.asarray(img.filter(ImageFilter.GaussianBlur(radius=sigma)), dtype=np.float64)
            x = torch.from_numpy(np.asarray(img, dtype=np.float32) / 255).permute(2, 0, 1)[None]
            ours = gaussian_blur(x, torch.tensor([sigma]))[0].permute(1, 2, 0).double().numpy() * 255
            diffs.append(np.abs(pil - ours).mean())
        print(f"blur sigma {sigma}: mean |PIL - ours| {np.mean(diffs):.2f}/255 over {len(images)} images")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--masks", type=int, default=60000)
    parser.add_argument("--images", type=int, default=8)
    args = parser.parse_args()
    blur(args.images)
    masks(args.masks)


if __name__ == "__main__":
    main()
