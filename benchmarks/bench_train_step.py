"""Training-step time: SlotMIM vs. the iBOT-style baseline, same backbone, image size and batch.

Both run the real `slotmim.train.train_step` (photometric ops, teacher, student, losses, backward,
clipping, AdamW, EMA) on one fixed synthetic batch shaped like the loader's; the presets differ
only in what the paper changes: C=1024 (SlotMIM) vs 8192 (iBOT), cross-view and slot losses on/off.
Steps alternate between the two models so that machine load hits both alike; medians are printed.

    python benchmarks/bench_train_step.py [--arch vit_small_patch16_224] [--img-size 224] [--batch-size 8] [--steps 4]

On a GPU it runs in the preset's bf16 autocast; on CPU in fp32 with one thread per process.
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from slotmim.config import load_preset  # noqa: E402
from slotmim.masking import BlockMasking  # noqa: E402
from slotmim.model import SlotMIM  # noqa: E402
from slotmim.photometric import sample_params  # noqa: E402
from slotmim.schedules import Schedules  # noqa: E402
from slotmim.train import TrainState, build_optimizer, train_step  # noqa: E402
from slotmim.views import overlapping_crops  # noqa: E402


def synthetic_batch(cfg, batch_size: int, seed: int = 0) -> dict[str, torch.Tensor]:
    rng = random.Random(seed)
    size = cfg.model.img_size
    grid = size // 16 if cfg.model.patch_size is None else size // cfg.model.patch_size
    masking = BlockMasking((grid, grid), cfg.mask.ratio_min, cfg.mask.ratio_max, cfg.mask.min_patches, cfg.mask.aspect_min)
    g = torch.Generator().manual_seed(seed)
    crops = [overlapping_crops(640, 480, cfg.views, rng) for _ in range(batch_size)]
    batch = {
        "view1": torch.randint(0, 256, (batch_size, 3, size, size), dtype=torch.uint8, generator=g),
        "view2": torch.randint(0, 256, (batch_size, 3, size, size), dtype=torch.uint8, generator=g),
        "mask1": torch.stack([torch.from_numpy(masking(rng)) for _ in range(batch_size)]),
        "mask2": torch.stack([torch.from_numpy(masking(rng)) for _ in range(batch_size)]),
        "crop1": torch.tensor([[c[0][0] / 640, c[0][1] / 480, c[0][2] / 640, c[0][3] / 480] for c in crops]),
        "crop2": torch.tensor([[c[1][0] / 640, c[1][1] / 480, c[1][2] / 640, c[1][3] / 480] for c in crops]),
        "flip1": torch.tensor([rng.random() < 0.5 for _ in range(batch_size)]),
        "flip2": torch.tensor([rng.random() < 0.5 for _ in range(batch_size)]),
        "photometric1": torch.tensor([sample_params(cfg.views, 0, rng) for _ in range(batch_size)]),
        "photometric2": torch.tensor([sample_params(cfg.views, 1, rng) for _ in range(batch_size)]),
        "role": torch.tensor(0), "cursor": torch.tensor(0), "corrupt": torch.tensor(0),
    }
    return batch


class Runner:
    def __init__(self, preset: str, args, device: torch.device):
        cfg = load_preset(preset)
        cfg.model.arch, cfg.model.img_size, cfg.train.batch_size = args.arch, args.img_size, args.batch_size
        if device.type != "cuda":
            cfg.train.precision = "fp32"
        self.cfg, self.device = cfg, device
        torch.manual_seed(0)
        self.model = SlotMIM(cfg).to(device).train()
        self.optimizer, self.scaler = build_optimizer(self.model, cfg, device)
        self.schedules = Schedules.from_config(cfg, 100, 10_000)
        self.state = TrainState(step=2000)  # past warm-up and prototype freezing
        self.batch = synthetic_batch(cfg, args.batch_size)

    def step(self) -> float:
        sync = torch.cuda.synchronize if self.device.type == "cuda" else (lambda: None)
        sync()
        start = time.perf_counter()
        train_step(self.model, self.model.student, self.optimizer, self.scaler, self.schedules, self.state,
                   self.batch, self.device, self.cfg)
        sync()
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", default="vit_small_patch16_224")
    parser.add_argument("--img-size", type=int, default=224)
    parser.add_argument("--batch-size", type=int, default=8, help="images per step (each gives 2 views)")
    parser.add_argument("--steps", type=int, default=4, help="timed steps per model, after one warm-up step")
    parser.add_argument("--slotmim-preset", default="slotmim-vitb16-241k")
    parser.add_argument("--ibot-preset", default="ibot-vitb16-coco-plus")
    args = parser.parse_args()
    device = torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    if device.type == "cpu":
        torch.set_num_threads(1)
    runners = {"slotmim": Runner(args.slotmim_preset, args, device), "ibot": Runner(args.ibot_preset, args, device)}
    for runner in runners.values():
        runner.step()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(args.steps):
        for name, runner in runners.items():
            times[name].append(runner.step())
    slot, ibot = statistics.median(times["slotmim"]), statistics.median(times["ibot"])
    c_slot = runners["slotmim"].cfg.model.num_prototypes
    c_ibot = runners["ibot"].cfg.model.num_prototypes
    print(f"{args.arch} at {args.img_size}px, batch {args.batch_size} (x2 views) on {device.type}, "
          f"{runners['slotmim'].cfg.train.precision}, median of {args.steps} steps")
    print(f"iBOT-style step (C={c_ibot}, within-view only):  {ibot * 1e3:8.1f} ms")
    print(f"SlotMIM step (C={c_slot}, within+cross+slot):    {slot * 1e3:8.1f} ms")
    print(f"ratio SlotMIM / iBOT-style:                    {slot / ibot:8.2f}x   (target <= 1.25x)")


if __name__ == "__main__":
    main()
