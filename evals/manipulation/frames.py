"""The frame codec demo frames and rollout frames share: the builder's image stage (the core's image codec,
``slotmim_core.images``), then decode and resize.

Kept free of torch so rollout worker processes import it cheaply.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image

from slotmim_core import images


@dataclass(frozen=True)
class FrameCodec:
    """The builder's image stage (JPEG at ``quality``, shorter side at most ``max_side``) and our decode."""

    max_side: int = 512
    quality: int = 90

    def encode(self, frame: np.ndarray) -> bytes:
        stored = images.process(Image.fromarray(frame), self.max_side, self.quality)
        if not hasattr(stored, "data"):
            raise RuntimeError(f"the image stage rejected a rendered frame: {stored}")
        return stored.data

    @staticmethod
    def decode(data: bytes, img_size: int) -> np.ndarray:
        """JPEG bytes -> img_size x img_size x 3 uint8 (bicubic resize when the frame has another size)."""
        with Image.open(io.BytesIO(data)) as img:
            img = img.convert("RGB")
            if img.size != (img_size, img_size):
                img = img.resize((img_size, img_size), Image.Resampling.BICUBIC)
            return np.asarray(img, dtype=np.uint8)

    def roundtrip(self, frame: np.ndarray, img_size: int) -> np.ndarray:
        return self.decode(self.encode(frame), img_size)
