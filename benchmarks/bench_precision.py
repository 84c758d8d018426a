"""Each training precision against fp32 on the same weights and inputs, per method; and the local crops'
position-embedding interpolation (DINO's formula against timm's).

Precision part: for SlotMIM, MAE, DINO and iBOT, the method's ViT-B/16 241K preset with the backbone swapped
for `--arch` at `--img-size` (DINO/iBOT local crops scaled by 96/224), one real loader batch of a generated
catalog, the same initial weights and the same random draws (drop-path, MAE's masking) in every precision.
The method's `compute_losses` runs under `torch.autocast` in bf16 and fp16 (the CPU's autocast op lists are
the GPU's for these ops) and plainly in fp32; then backward. Reported against fp32:

- score error: the largest |difference| of the teacher's cosine scores (SlotMIM: patch-prototype scores;
  DINO: [CLS] head outputs; iBOT: patch head outputs; MAE has none: its predicted pixels instead),
  and that error divided by the teacher temperature (the logit error the targets see);
- argmax flips: the share of rows (patches, or [CLS] tokens) whose teacher argmax changes;
- loss error: |loss - loss_fp32|;
- gradient error: ||g - g_fp32|| / ||g_fp32|| over all student parameters together, and the largest
  per-parameter relative error.

Position part (`--part pos`): the 14x14 -> 6x6 table of a ViT-B/16 at init, timm's resampling (antialias,
and without it) against DINO's `interpolate_pos_encoding`; then DINO's and iBOT's loss and gradient with
2 global (224 px) + 2 local (96 px) crops, timm's way against DINO's (`multicrop.pos_interp`).

    python benchmarks/bench_precision.py [--arch vit_small_patch16_224] [--img-size 112] [--batch-size 4]
    python benchmarks/bench_precision.py --part pos [--batch-size 2]

CPU, one thread; a few minutes each.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_train_loader import prepared_catalog  # noqa: E402

PRESETS = {"slotmim": "slotmim-vitb16-241k", "mae": "mae-vitb16-241k", "dino": "dino-vitb16-241k",
           "ibot": "ibot-vitb16-241k"}
DTYPES = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
CPU = torch.device("cpu")
STEP = 2000  # past the warm-ups and the last-layer freeze


def method_cfg(name: str, arch: str, img_size: int, batch_size: int, local_crops: int | None = None):
    from slotmim.config import load_preset

    cfg = load_preset(PRESETS[name])
    cfg.model.arch, cfg.model.img_size, cfg.train.batch_size = arch, img_size, batch_size
    patch = 16 if cfg.model.patch_size is None else cfg.model.patch_size
    cfg.multicrop.local_size = max(patch, round(img_size * 96 / 224 / patch) * patch)
    if local_crops is not None and name in ("dino", "ibot"):
        cfg.multicrop.local_crops = local_crops
    cfg.train.precision, cfg.train.shuffle_buffer = "fp32", 16
    cfg.validate("benchmark")
    return cfg


def first_batch(cfg, catalog: Path) -> dict[str, torch.Tensor]:
    from slotmim.loader import StreamPlan, make_loader, open_catalog
    from slotmim.methods import method_class

    stream = method_class(cfg.method).stream
    return next(iter(make_loader(open_catalog(catalog), cfg, 0, 1, StreamPlan(), num_workers=0, stream=stream)))


def teacher_scores(name: str, model, inputs) -> tuple[torch.Tensor, float | None]:
    """The teacher's cosine scores [rows, C] (MAE: the predicted pixels) and the temperature they meet."""
    from slotmim.methods.mae import random_masking

    cfg = model.cfg
    if name == "slotmim":
        return model.teacher.heads(inputs.images)[1].flatten(0, 1), cfg.loss.teacher_temp
    if name == "dino":
        return model.teacher(inputs.globals_), cfg.loss.teacher_temp
    if name == "ibot":
        return model.teacher.teacher_forward(inputs.globals_)[1].flatten(0, 1), cfg.ibot.teacher_patch_temp
    images = inputs.globals_
    num_patches = (images.shape[-1] // model.student.patch_size) ** 2
    ids_keep, ids_restore, _ = random_masking(images.shape[0], num_patches, cfg.mae.mask_ratio, images.device,
                                              torch.Generator().manual_seed(3))
    return model.student(images, ids_keep, ids_restore).flatten(0, 1), None


def run(name: str, cfg, batch, precision: str) -> dict:
    from slotmim.methods import build_method
    from slotmim.schedules import Schedules

    torch.manual_seed(0)
    model = build_method(cfg).train()
    schedules = Schedules.from_config(cfg, 100, 10_000)
    inputs = model.inputs(batch, CPU)
    dtype = DTYPES[precision]
    context = torch.autocast("cpu", dtype=dtype) if dtype is not None else contextlib.nullcontext()
    torch.manual_seed(1)  # drop-path and MAE's masking: the same draws in every precision
    with context:
        out = model.compute_losses(inputs, STEP, schedules)
    out["loss"].backward()
    grads = [p.grad.detach().float().flatten() if p.grad is not None else torch.zeros(p.numel())
             for p in model.student.parameters() if p.requires_grad]
    with torch.no_grad(), context:
        scores, temp = teacher_scores(name, model, inputs)
    return {"loss": out["loss"].detach().double(), "grads": grads, "scores": scores.detach().double(), "temp": temp}


def compare(ref: dict, got: dict) -> dict:
    err = (got["scores"] - ref["scores"]).abs().max().item()
    flips = None if ref["temp"] is None else (got["scores"].argmax(-1) != ref["scores"].argmax(-1)).double().mean()
    diff = torch.cat([g - r for g, r in zip(got["grads"], ref["grads"])]).double()
    total = torch.cat(ref["grads"]).double()
    per_param = [((g - r).norm() / r.norm()).item() for g, r in zip(got["grads"], ref["grads"]) if r.norm() > 0]
    return {"score": err, "logit": None if ref["temp"] is None else err / ref["temp"],
            "flips": None if flips is None else flips.item(), "loss": (got["loss"] - ref["loss"]).abs().item(),
            "grad": (diff.norm() / total.norm()).item(), "grad_max": max(per_param)}


def precision_table(args) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        catalog = prepared_catalog(args.work or Path(tmp), max(2 * args.batch_size, 16), (640, 480))
        cfgs = {name: method_cfg(name, args.arch, args.img_size, args.batch_size) for name in PRESETS}
        batches = {name: first_batch(cfg, catalog) for name, cfg in cfgs.items()}
    print(f"{args.arch} at {args.img_size} px (local crops {cfgs['dino'].multicrop.local_size} px), batch "
          f"{args.batch_size}, step {STEP}, CPU autocast; errors against fp32 on the same weights and inputs\n")
    print("| method | precision | score error (max abs) | / teacher temp | argmax flips | loss error | "
          "grad error (rel. L2) | grad error (max per parameter) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, cfg in cfgs.items():
        ref = run(name, cfg, batches[name], "fp32")
        for precision in ("bf16", "fp16"):
            try:
                c = compare(ref, run(name, cfg, batches[name], precision))
            except RuntimeError as exc:
                print(f"| {name} | {precision} | fails: {str(exc).splitlines()[0][:90]} | | | | | |")
                continue
            logit = "—" if c["logit"] is None else f"{c['logit']:.2g}"
            flips = "—" if c["flips"] is None else f"{100 * c['flips']:.2f}%"
            print(f"| {name} | {precision} | {c['score']:.2g} | {logit} | {flips} | {c['loss']:.2g} | "
                  f"{c['grad']:.2g} | {c['grad_max']:.2g} |", flush=True)
        print(f"| {name} | fp32 | 0 | 0 | 0% | 0 (loss {ref['loss'].item():.6g}) | 0 | 0 |", flush=True)


def pos_interp_figures(args) -> None:
    import timm
    from timm.layers import resample_abs_pos_embed

    from slotmim.layers import dino_pos_embed

    torch.manual_seed(0)
    vit = timm.create_model("vit_base_patch16_224", pretrained=False, num_classes=0, dynamic_img_size=True)
    table = vit.pos_embed.detach()
    dino = dino_pos_embed(table, 6, 6)[:, 1:]

    def rel(a: torch.Tensor, b: torch.Tensor) -> float:
        return ((a - b).norm() / b.norm()).item()

    print("ViT-B/16 at init, 14x14 -> 6x6 position table, relative L2 difference to DINO's formula:")
    print(f"  timm (antialias=True)  {rel(resample_abs_pos_embed(table, (6, 6), (14, 14), 1)[:, 1:], dino):.3g}")
    print(f"  timm (antialias=False) "
          f"{rel(resample_abs_pos_embed(table, (6, 6), (14, 14), 1, antialias=False)[:, 1:], dino):.3g}")
    with tempfile.TemporaryDirectory() as tmp:
        catalog = prepared_catalog(args.work or Path(tmp), max(2 * args.batch_size, 16), (640, 480))
        for name in ("dino", "ibot"):
            cfg = method_cfg(name, "vit_base_patch16_224", 224, args.batch_size, local_crops=2)
            batch = first_batch(cfg, catalog)
            runs = {}
            for mode in ("dino", "timm"):
                cfg.multicrop.pos_interp = mode
                runs[mode] = run(name, cfg, batch, "fp32")
            c = compare(runs["dino"], runs["timm"])
            print(f"{name}: ViT-B/16, 2 x 224 px + 2 x 96 px crops, batch {args.batch_size}: loss "
                  f"{runs['dino']['loss'].item():.6f} (dino) vs {runs['timm']['loss'].item():.6f} (timm), |diff| "
                  f"{c['loss']:.2g}; gradient rel. L2 {c['grad']:.2g}, max per parameter {c['grad_max']:.2g}",
                  flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=["precision", "pos"], default="precision")
    parser.add_argument("--arch", default="vit_small_patch16_224")
    parser.add_argument("--img-size", type=int, default=112)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--work", type=Path, help="where to put the generated catalog (default: a temp dir)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.part == "precision":
        precision_table(args)
    else:
        pos_interp_figures(args)


if __name__ == "__main__":
    main()
