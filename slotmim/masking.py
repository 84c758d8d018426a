"""Blockwise masks on the patch grid (BEiT's generator as used by iBOT; appendix A.1).

Per image a prediction ratio r ~ U(ratio_min, ratio_max) is drawn and rectangular blocks of at
least `min_patches` patches, aspect ratio log-uniform in (aspect_min, 1/aspect_min), are added
until r * N patches are masked (or no block fits).
"""

from __future__ import annotations

import math
import random

import numpy as np


class BlockMasking:
    def __init__(self, grid: tuple[int, int], ratio_min: float = 0.1, ratio_max: float = 0.5,
                 min_patches: int = 16, aspect_min: float = 0.3):
        self.height, self.width = grid
        self.ratio_min, self.ratio_max = ratio_min, ratio_max
        self.min_patches = min_patches
        self.log_aspect = (math.log(aspect_min), math.log(1 / aspect_min))

    def _add_block(self, mask: np.ndarray, max_patches: int, rng: random.Random) -> int:
        """Try (10 times) to mask one new block of at most `max_patches` new patches; return how many."""
        for _ in range(10):
            target_area = rng.uniform(self.min_patches, max_patches)
            aspect = math.exp(rng.uniform(*self.log_aspect))
            h = int(round(math.sqrt(target_area * aspect)))
            w = int(round(math.sqrt(target_area / aspect)))
            if w < self.width and h < self.height:
                top = rng.randint(0, self.height - h)
                left = rng.randint(0, self.width - w)
                block = mask[top: top + h, left: left + w]
                new = h * w - int(block.sum())
                if 0 < new <= max_patches:
                    block[:] = True
                    return new
        return 0

    def __call__(self, rng: random.Random) -> np.ndarray:
        """A [height, width] bool mask (True = masked)."""
        mask = np.zeros((self.height, self.width), dtype=bool)
        target = int(rng.uniform(self.ratio_min, self.ratio_max) * self.height * self.width)
        count = 0
        while count < target:
            added = self._add_block(mask, target - count, rng)
            if added == 0:
                break
            count += added
        return mask
