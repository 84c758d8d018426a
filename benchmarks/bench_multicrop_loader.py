"""Loader throughput of the methods' views: DINO/iBOT's 2 global 224 + 10 local 96 crops and MAE's one
crop vs SlotMIM's two-view stream, on the same catalog, in one process on one core.

Every stream is the real `slotmim.loader` stream (shards, shuffle buffer, JPEG draft decoding, crop +
resize + flip in the loader, photometric parameters drawn there); the photometric ops themselves run
on the device in training, so the first figure leaves them out and the second charges them to this
CPU (batched `slotmim.photometric.apply`, per crop size).

    python benchmarks/bench_multicrop_loader.py [--images 160] [--raw-size 1024x768] [--batches 3] [--rounds 4]
                                                 [--work DIR]

The raw tree and catalog are built under --work with the real `builders build`, as in
bench_train_loader.py; the figures are ratios against the two-view stream measured in the same run.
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

torch.set_num_threads(1)

STREAMS = [  # (label, preset)
    ("SlotMIM two views 224 + 2 masks", "slotmim-vitb16-coco-plus"),
    ("MAE one crop 224", "mae-vitb16-241k"),
    ("DINO 2x224 + 10x96 crops", "dino-vitb16-241k"),
    ("iBOT 2x224 + 10x96 crops + 2 masks", "ibot-vitb16-241k"),
]


def loader(catalog_path: Path, preset: str, batch_size: int):
    from slotmim.config import load_preset
    from slotmim.loader import StreamPlan, make_loader, open_catalog
    from slotmim.methods import method_class

    cfg = load_preset(preset)
    cfg.train.batch_size = batch_size
    cfg.train.shuffle_buffer = 64
    stream = method_class(cfg.method).stream  # the method's multi-crop stream
    return make_loader(open_catalog(catalog_path), cfg, 0, 1, StreamPlan(), num_workers=0, stream=stream), cfg


class Stream:
    """One preset's loader iterator; `time(batches)` gives samples/s over the next batches."""

    def __init__(self, preset: str, catalog: Path, batch_size: int, with_photometric: bool):
        from slotmim.methods import build_method

        data, cfg = loader(catalog, preset, batch_size)
        self.method = build_method(cfg) if with_photometric else None
        self.batch_size = batch_size
        self.it = iter(data)
        next(self.it)  # warm-up (shuffle buffer fill, first decode)

    def time(self, batches: int) -> float:
        start = time.perf_counter()
        for _ in range(batches):
            batch = next(self.it)
            if self.method is not None:
                self.method.inputs(batch, torch.device("cpu"))  # photometric ops + normalisation as on a GPU
        return batches * self.batch_size / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=160)
    parser.add_argument("--raw-size", default="1024x768", help="original size of the raw JPEGs, WxH")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--batches", type=int, default=3, help="batches per timed round")
    parser.add_argument("--rounds", type=int, default=4, help="timed rounds per stream (medians are printed)")
    parser.add_argument("--work", type=Path, help="where to put the raw tree and catalog (default: a temp dir)")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.raw_size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        catalog = prepared_catalog(work, args.images, size)
        streams = {(label, photo): Stream(preset, catalog, args.batch_size, photo)
                   for label, preset in STREAMS for photo in (False, True)}
        rates: dict = {key: [] for key in streams}
        for _ in range(args.rounds):  # interleaved, so that machine load hits every stream alike
            for key, stream in streams.items():
                rates[key].append(stream.time(args.batches))
        rows = [(label, statistics.median(rates[(label, False)]), statistics.median(rates[(label, True)]))
                for label, _ in STREAMS]
    print(f"raw JPEGs {size[0]}x{size[1]}, shards at shorter side <= 512, batch {args.batch_size}, 1 process, "
          "1 thread, "
          f"median of {args.rounds} interleaved rounds of {args.batches} batches")
    print(f"{'stream':<38} {'loader only':>22} {'+ photometric on this CPU':>30}")
    base, base_cpu = rows[0][1], rows[0][2]
    for label, ours, ours_cpu in rows:
        print(f"{label:<38} {ours:7.1f} samples/s ({ours / base:4.2f}x) "
              f"{ours_cpu:12.1f} samples/s ({ours_cpu / base_cpu:4.2f}x)")


if __name__ == "__main__":
    main()
