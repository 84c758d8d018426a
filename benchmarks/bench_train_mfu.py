"""GPU throughput: ViT-B/16 SlotMIM training images/s and model FLOP utilisation (MFU), bf16.

Runs the real `train_step` on a fixed synthetic batch (see bench_train_step.py), counts the FLOPs
of one step with torch's FlopCounterMode (matmuls, attention, convolutions: forward + backward +
teacher forward), and divides achieved FLOP/s by the accelerator's dense bf16 peak.

    python benchmarks/bench_train_mfu.py [--batch-size 128] [--steps 20] [--peak-tflops 989]

Aim: 35%+ MFU on an H100 at batch 128 (per GPU). The iBOT-style baseline is measured in the same
run for a ratio. Without CUDA it refuses, unless --allow-cpu (a tiny functional check only).
"""

from __future__ import annotations

import argparse
import statistics
import sys

from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).parent))
from bench_train_step import Runner  # noqa: E402

PEAK_BF16_TFLOPS = {"H100": 989.4, "H200": 989.4, "A100": 312.0}  # dense, SXM


def measure(runner: Runner, steps: int) -> tuple[float, float]:
    counter = FlopCounterMode(display=False)
    with counter:
        runner.step()
    flops = counter.get_total_flops()
    for _ in range(3):
        runner.step()
    times = [runner.step() for _ in range(steps)]
    return flops, statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", default="vit_base_patch16_224")
    parser.add_argument("--img-size", type=int, default=224)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--peak-tflops", type=float, help="dense bf16 peak of the accelerator (default: by GPU name)")
    parser.add_argument("--slotmim-preset", default="slotmim-vitb16-241k")
    parser.add_argument("--ibot-preset", default="ibot-vitb16-coco-plus")
    parser.add_argument("--allow-cpu", action="store_true", help="run anyway without CUDA (functional check)")
    args = parser.parse_args()
    if not torch.cuda.is_available() and not args.allow_cpu:
        sys.exit("bench_train_mfu: no CUDA device; this benchmark needs a GPU (use --allow-cpu for a functional check)")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    peak = args.peak_tflops
    if peak is None and device.type == "cuda":
        name = torch.cuda.get_device_name()
        peak = next((v for k, v in PEAK_BF16_TFLOPS.items() if k in name), None)
    torch.backends.cuda.matmul.allow_tf32 = True
    results = {}
    for label, preset in (("SlotMIM", args.slotmim_preset), ("iBOT-style", args.ibot_preset)):
        runner = Runner(preset, args, device)
        flops, step_s = measure(runner, args.steps)
        memory = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
        results[label] = (flops, step_s)
        mfu = f"{flops / step_s / (peak * 1e12):6.1%}" if peak else "n/a (pass --peak-tflops)"
        print(f"{label:10s} {args.arch} batch {args.batch_size} {runner.cfg.train.precision}: "
              f"{args.batch_size / step_s:8.1f} images/s  {step_s * 1e3:7.1f} ms/step  "
              f"{flops / 1e12:6.2f} TFLOP/step  MFU {mfu}  peak mem {memory:.1f} GiB")
        del runner
        if device.type == "cuda":
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
    print(f"step-time ratio SlotMIM / iBOT-style: {results['SlotMIM'][1] / results['iBOT-style'][1]:.2f}x")


if __name__ == "__main__":
    main()
