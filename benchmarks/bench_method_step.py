"""Training-step time of MAE, DINO and iBOT against SlotMIM's, in the same run, same backbone and batch.

Each method runs the real `slotmim.train.train_step` (device-side photometric ops, teacher and student
forward, losses, backward, clipping, AdamW, EMA and centers) of its ViT-B/16 241K preset, with the
backbone swapped for `--arch` at `--img-size` (local crops scaled by 96/224) and `--batch-size` images:
SlotMIM 2 views, MAE 1 crop at 25% of the patches plus its decoder, DINO and iBOT 2 global + 10 local
crops with their 65536-d / 8192-d heads. The batch comes from the real loader over a generated catalog
(built with `builders build`), one per method, reused every step. Steps alternate between the methods
so that machine load hits all alike; medians are printed as ratios to SlotMIM's.

    python benchmarks/bench_method_step.py [--arch vit_small_patch16_224] [--img-size 224] [--batch-size 8] [--steps 3]

On a GPU it runs in the presets' bf16 autocast; on CPU in fp32 with one thread.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_train_loader import prepared_catalog  # noqa: E402

PRESETS = {"slotmim": "slotmim-vitb16-241k", "mae": "mae-vitb16-241k", "dino": "dino-vitb16-241k",
           "ibot": "ibot-vitb16-241k"}


class Runner:
    def __init__(self, preset: str, catalog: Path, args, device: torch.device):
        from slotmim.config import load_preset
        from slotmim.loader import StreamPlan, make_loader, open_catalog
        from slotmim.methods import build_method
        from slotmim.schedules import Schedules
        from slotmim.train import TrainState, build_optimizer

        cfg = load_preset(preset)
        cfg.model.arch, cfg.model.img_size, cfg.train.batch_size = args.arch, args.img_size, args.batch_size
        patch = 16 if cfg.model.patch_size is None else cfg.model.patch_size
        cfg.multicrop.local_size = max(patch, round(args.img_size * 96 / 224 / patch) * patch)
        cfg.train.shuffle_buffer = 16
        if device.type != "cuda":
            cfg.train.precision = "fp32"
        cfg.validate("benchmark")
        self.cfg, self.device = cfg, device
        torch.manual_seed(0)
        self.model = build_method(cfg).to(device).train()
        self.optimizer, self.scaler = build_optimizer(self.model, cfg, device)
        self.schedules = Schedules.from_config(cfg, 100, 10_000)
        self.state = TrainState(step=2000)  # past warm-up and last-layer freezing
        self.batch = next(iter(make_loader(open_catalog(catalog), cfg, 0, 1, StreamPlan(), num_workers=0,
                                           stream=self.model.stream)))

    def step(self) -> float:
        from slotmim.train import train_step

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
    parser.add_argument("--batch-size", type=int, default=8, help="images per step")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per method, after one warm-up step")
    parser.add_argument("--work", type=Path, help="where to put the generated catalog (default: a temp dir)")
    args = parser.parse_args()
    device = torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    if device.type == "cpu":
        torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        catalog = prepared_catalog(work, max(2 * args.batch_size, 16), (640, 480))
        runners = {name: Runner(preset, catalog, args, device) for name, preset in PRESETS.items()}
    for runner in runners.values():
        runner.step()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(args.steps):
        for name, runner in runners.items():
            times[name].append(runner.step())
    base = statistics.median(times["slotmim"])
    cfg = runners["dino"].cfg
    print(f"{args.arch} at {args.img_size}px (local crops {cfg.multicrop.local_size}px), batch {args.batch_size} on "
          f"{device.type}, {runners['slotmim'].cfg.train.precision}, median of {args.steps} steps")
    for name, runner in runners.items():
        t = statistics.median(times[name])
        print(f"{name:<8} ({PRESETS[name]:<20}) {t * 1e3:9.1f} ms/step  {t / base:5.2f}x SlotMIM")


if __name__ == "__main__":
    main()
