"""Multi-crop views (DINO/iBOT: 2 global + 10 local crops; MAE: one crop), decoded in the loader.

Like `slotmim.views` for the two-view stream: the loader decodes each JPEG once (PIL `draft` at the
smallest DCT scale that still gives every crop at least its output resolution), cuts and resizes
every crop (bicubic) and flips it, and draws each crop's photometric parameters; the ops themselves
run batched on the device (`slotmim.photometric.apply`, per crop size). Crop boxes follow
torchvision's RandomResizedCrop (scale ranges per crop kind, ratio 3/4-4/3). Photometric
probabilities per crop kind are DINO's DataAugmentationDINO: blur 1.0 / 0.1 / 0.5 and solarisation
0 / 0.2 / 0 for global crop 1 / global crop 2 / local crops; jitter and grayscale as for SlotMIM.

iBOT's masks (loader.ImageFolderMask, blockwise) are drawn here for each global crop: one of the
`pred_ratio` entries is picked, r ~ U(ratio - var, ratio + var), and BEiT blocks of at least
(min(gh, gw) // 3)^2 patches are added until r * N patches are masked.

Every random choice comes from the per-sample `random.Random`, so resume stays exact.
"""

from __future__ import annotations

import io
import math
import random
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import torch
from PIL import Image

from slotmim import photometric
from slotmim.config import Config
from slotmim.layers import normalisation
from slotmim.loader import TwoViewStream
from slotmim.masking import BlockMasking
from slotmim.method_config import IBOTConfig, MultiCropConfig, model_patch_size
from slotmim.views import random_resized_crop, to_uint8_tensor


class IBOTMasking:
    """iBOT's per-crop prediction ratio, then BEiT blockwise masks on a [gh, gw] grid."""

    def __init__(self, grid: tuple[int, int], cfg: IBOTConfig):
        if len(cfg.pred_ratio) != len(cfg.pred_ratio_var):
            raise ValueError("ibot.pred_ratio and ibot.pred_ratio_var need the same length")
        self.grid = grid
        self.choices = list(zip(cfg.pred_ratio, cfg.pred_ratio_var))
        self.min_patches = (min(grid) // 3) ** 2  # iBOT loader.py: low = (min(H, W) // 3) ** 2
        self.aspect_min = cfg.pred_aspect_min

    def ratio(self, rng: random.Random) -> float:
        ratios = [rng.uniform(r - v, r + v) if v > 0 else r for r, v in self.choices]
        return rng.choice(ratios)

    def __call__(self, rng: random.Random) -> np.ndarray:
        r = self.ratio(rng)
        if r <= 0:
            return np.zeros(self.grid, dtype=bool)
        return BlockMasking(self.grid, r, r, self.min_patches, self.aspect_min)(rng)


@dataclass
class MultiCrops:
    globals_: list[torch.Tensor]  # 3 x S x S uint8 each
    locals_: list[torch.Tensor]  # 3 x s x s uint8 each
    photometric: list[list[float]]  # per crop (globals then locals); empty when off
    masks: list[np.ndarray] | None  # per global crop, [gh, gw] bool


class MultiCropTransform:
    def __init__(self, cfg: MultiCropConfig, global_size: int, masking: IBOTMasking | None = None, draft: bool = True):
        self.cfg = cfg
        self.global_size = global_size
        self.masking = masking
        self.draft = draft
        # `photometric.sample_params` reads blur_p / solarize_p at the crop kind's index
        self.photo = SimpleNamespace(jitter=cfg.jitter, jitter_p=cfg.jitter_p, grayscale_p=cfg.grayscale_p,
                                     blur_p=cfg.blur_p, solarize_p=cfg.solarize_p)

    def crops(self, width: int, height: int, rng: random.Random) -> list[tuple[tuple[int, int, int, int], int, int]]:
        """(box, output size, photometric kind) for every crop, globals first."""
        c = self.cfg
        out = [(random_resized_crop(width, height, c.global_scale, c.crop_ratio, rng), self.global_size, min(i, 1))
               for i in range(c.global_crops)]
        out += [(random_resized_crop(width, height, c.local_scale, c.crop_ratio, rng), c.local_size, 2)
                for _ in range(c.local_crops)]
        return out

    def __call__(self, jpeg: bytes, rng: random.Random) -> MultiCrops:
        img = Image.open(io.BytesIO(jpeg))
        width, height = img.size
        crops = self.crops(width, height, rng)
        if self.draft and img.format == "JPEG":
            reduce = min(min(box[2] - box[0], box[3] - box[1]) / size for box, size, _ in crops)
            if reduce >= 2:
                img.draft("RGB", (math.ceil(width / reduce), math.ceil(height / reduce)))
        img = img.convert("RGB")
        sx, sy = img.size[0] / width, img.size[1] / height
        views, params = [], []
        for (x0, y0, x1, y1), size, kind in crops:
            view = img.resize((size, size), Image.BICUBIC, box=(x0 * sx, y0 * sy, x1 * sx, y1 * sy), reducing_gap=3.0)
            if rng.random() < self.cfg.flip_p:
                view = view.transpose(Image.FLIP_LEFT_RIGHT)
            views.append(to_uint8_tensor(view))
            if self.cfg.photometric:
                params.append(photometric.sample_params(self.photo, kind, rng))
        masks = [self.masking(rng) for _ in range(self.cfg.global_crops)] if self.masking is not None else None
        g = self.cfg.global_crops
        return MultiCrops(globals_=views[:g], locals_=views[g:], photometric=params, masks=masks)


def patch_grid(cfg: Config) -> int:
    return cfg.model.img_size // model_patch_size(cfg.model)


class MultiCropStream(TwoViewStream):
    """The catalog stream of `slotmim.loader` (shards, roles, shuffle, exact resume) with multi-crop samples."""

    masked = False  # set by the method: iBOT draws masks for its global crops

    def __init__(self, shards, cfg: Config, steps_per_epoch: int, batch_size: int, rank: int, world_size: int, plan):
        super().__init__(shards, cfg, steps_per_epoch, batch_size, rank, world_size, plan)
        grid = patch_grid(cfg)
        masking = IBOTMasking((grid, grid), cfg.ibot) if self.masked else None
        self.transform = MultiCropTransform(cfg.multicrop, cfg.model.img_size, masking)

    def _collate(self, items, step: int, role: int, cursor: int, corrupt: int) -> dict[str, torch.Tensor]:
        batch = {
            "globals": torch.stack([torch.stack(it.globals_) for it in items]),  # B x G x 3 x S x S
            "step": torch.tensor(step),
            "role": torch.tensor(role),
            "cursor": torch.tensor(cursor),
            "corrupt": torch.tensor(corrupt),
        }
        if items[0].locals_:
            batch["locals"] = torch.stack([torch.stack(it.locals_) for it in items])  # B x L x 3 x s x s
        if items[0].photometric:
            batch["photometric"] = torch.tensor([it.photometric for it in items], dtype=torch.float32)  # B x (G+L) x P
        if items[0].masks is not None:
            batch["masks"] = torch.from_numpy(np.stack([np.stack(it.masks) for it in items]))  # B x G x gh x gw
        return batch


class MaskedMultiCropStream(MultiCropStream):
    masked = True


@dataclass
class Crops:
    """A multi-crop batch on the device, crop-major (crop 0 of every image, then crop 1, ...)."""

    globals_: torch.Tensor  # G*B x 3 x S x S float, normalised
    locals_: torch.Tensor | None  # L*B x 3 x s x s
    masks: torch.Tensor | None  # G*B x gh x gw bool
    num_globals: int
    num_locals: int

    @property
    def batch(self) -> int:
        return self.globals_.shape[0] // self.num_globals


def _crop_major(x: torch.Tensor) -> torch.Tensor:
    return x.transpose(0, 1).flatten(0, 1)


def to_crops(batch: dict[str, torch.Tensor], device: torch.device) -> Crops:
    """Loader batch -> device: photometric ops batched per crop size, then ImageNet normalisation.

    Each (pinned, on CUDA) loader tensor is copied to the device as it is and made crop-major there:
    a host-side transpose would make a pageable copy, which waits for the device.
    """
    mean, std = normalisation(device)
    num_globals = batch["globals"].shape[1]
    params = batch["photometric"].to(device, non_blocking=True) if "photometric" in batch else None

    def prepare(images: torch.Tensor, p: torch.Tensor | None) -> torch.Tensor:
        x = _crop_major(images.to(device, non_blocking=True)).float() / 255
        if p is not None:
            x = photometric.apply(x, _crop_major(p))
        return (x - mean) / std

    globals_ = prepare(batch["globals"], params[:, :num_globals] if params is not None else None)
    locals_, num_locals = None, 0
    if "locals" in batch:
        num_locals = batch["locals"].shape[1]
        locals_ = prepare(batch["locals"], params[:, num_globals:] if params is not None else None)
    masks = _crop_major(batch["masks"].to(device, non_blocking=True)) if "masks" in batch else None
    return Crops(globals_=globals_, locals_=locals_, masks=masks, num_globals=num_globals, num_locals=num_locals)
