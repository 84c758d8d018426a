"""Training-step time: SlotMIM vs the iBOT-style baseline, and (with --reference) vs the reference code.

Ours runs the real `slotmim.train.train_step` (photometric ops on the device, teacher, student,
losses, backward, clipping, fused AdamW, EMA) on a fixed synthetic batch shaped like the loader's.
The iBOT-style baseline is the same code with C=8192 and only the within-view loss.

    python benchmarks/bench_train_step.py [--arch vit_small_patch16_224] [--img-size 224] [--batch-size 8] [--steps 4]
    python benchmarks/bench_train_step.py --reference /path/to/SlotMIM-checkout   # + the reference implementation

`--reference DIR` imports `models/slotmim.py` and `models/vision_transformer.py` from a checkout of
CVMI-Lab/SlotMIM that you hold (nothing of it is shipped here) and times its training iteration as
`main_pretrain_mim.py` runs it (forward with the EMA inside, loss sum, backward, per-parameter
clipping with a host read per tensor, AdamW), on the same batch (its photometric ops happen in its
loader, so they are not in its step; ours are in ours). It first loads our initial weights into it
and prints both total losses on identical inputs (drop-path off) as a parity check. Steps alternate
between the models so that machine load hits all alike; medians are printed, with the ratios.

On a GPU ours runs in its preset's bf16 autocast, the reference in fp16 autocast with its grad
scaler (as its scripts); on CPU both in fp32 with one thread.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import random
import re
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from slotmim.config import load_preset  # noqa: E402
from slotmim.masking import BlockMasking  # noqa: E402
from slotmim.methods import build_method  # noqa: E402
from slotmim.methods.slotmim import to_views  # noqa: E402
from slotmim.photometric import sample_params  # noqa: E402
from slotmim.schedules import Schedules  # noqa: E402
from slotmim.train import StepWindow, TrainState, build_optimizer, train_step  # noqa: E402
from slotmim.views import overlapping_crops  # noqa: E402


def synthetic_batch(cfg, batch_size: int, seed: int = 0) -> dict[str, torch.Tensor]:
    rng = random.Random(seed)
    size = cfg.model.img_size
    grid = size // 16 if cfg.model.patch_size is None else size // cfg.model.patch_size
    m = cfg.mask
    masking = BlockMasking((grid, grid), m.ratio_min, m.ratio_max, m.min_patches, m.aspect_min)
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


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


class Runner:
    """Our train_step on a fixed batch; `step()` returns its wall time (device synchronised around it)."""

    def __init__(self, preset: str, args, device: torch.device, compile_model: bool = False):
        cfg = load_preset(preset)
        cfg.model.arch, cfg.model.img_size, cfg.train.batch_size = args.arch, args.img_size, args.batch_size
        cfg.train.precision = getattr(args, "precision", None) or cfg.train.precision
        if device.type != "cuda":
            cfg.train.precision = "fp32"
        cfg.train.compile = compile_model
        self.cfg, self.device = cfg, device
        torch.manual_seed(0)
        self.model = build_method(cfg).to(device).train()
        if compile_model:
            self.model.compile_()
        self.optimizer, self.scaler = build_optimizer(self.model, cfg, device)
        self.schedules = Schedules.from_config(cfg, 100, 10_000)
        self.state = TrainState(step=2000)  # past warm-up and prototype freezing
        self.window = StepWindow(self.model, self.state, cfg, device, None)
        self.batch = synthetic_batch(cfg, args.batch_size)
        if device.type == "cuda":  # as the loader gives it (pin_memory on CUDA)
            self.batch = {k: v.pin_memory() for k, v in self.batch.items()}

    def step_only(self) -> None:
        """One train_step, nothing waited for (its metrics stay in the window until `window.flush()`)."""
        self.window.add(train_step(self.model, self.model.student, self.optimizer, self.scaler, self.schedules,
                                   self.state, self.batch, self.device, self.cfg))

    def step(self) -> float:
        sync(self.device)
        start = time.perf_counter()
        self.step_only()
        sync(self.device)
        elapsed = time.perf_counter() - start
        self.window.flush()  # outside the timed region: a log step's host copy, every log_every steps in training
        return elapsed


# --------------------------------------------------------------------------------------------------
# The reference implementation, imported from a checkout the user holds (never shipped with this code).


def reference_arch(arch: str) -> str:
    """timm's `vit_small_patch16_224` -> the reference's constructor name `vit_small_patch16`."""
    return re.sub(r"_\d+$", "", arch)


def import_reference(directory: Path):
    directory = directory.resolve()
    if not (directory / "models" / "slotmim.py").is_file():
        sys.exit(f"bench_train_step: {directory} has no models/slotmim.py; pass a checkout of CVMI-Lab/SlotMIM")
    sys.path.insert(0, str(directory))
    try:
        return importlib.import_module("models.slotmim"), importlib.import_module("models.vision_transformer")
    finally:
        sys.path.remove(str(directory))


def init_single_process_group() -> None:
    import torch.distributed as dist

    if not dist.is_initialized():  # the reference calls all_reduce / all_gather / get_rank unconditionally
        os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
        os.environ.setdefault("MASTER_PORT", str(29500 + os.getpid() % 1000))
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo", rank=0, world_size=1)


def reference_coords(crops: torch.Tensor, other: torch.Tensor, flips: torch.Tensor) -> torch.Tensor:
    """The reference loader's boxes: the crops' intersection in each view's [0, 1] coordinates, mirrored if flipped."""
    x0, y0 = torch.maximum(crops[:, 0], other[:, 0]), torch.maximum(crops[:, 1], other[:, 1])
    x1 = torch.maximum(torch.minimum(crops[:, 2], other[:, 2]), x0)
    y1 = torch.maximum(torch.minimum(crops[:, 3], other[:, 3]), y0)
    w, h = crops[:, 2] - crops[:, 0], crops[:, 3] - crops[:, 1]
    left, top = crops[:, 0], crops[:, 1]
    box = torch.stack([(x0 - left) / w, (y0 - top) / h, (x1 - left) / w, (y1 - top) / h], 1)
    mirrored = torch.stack([1 - box[:, 2], box[:, 1], 1 - box[:, 0], box[:, 3]], 1)
    return torch.where(flips.view(-1, 1), mirrored, box)


class ReferenceRunner:
    """The reference model and its training iteration, configured like our preset."""

    def __init__(self, directory: Path, ours: Runner, epochs: int = 800, epoch: int = 100):
        init_single_process_group()
        slotmim_ref, vit_ref = import_reference(directory)
        cfg, self.device = ours.cfg, ours.device
        if cfg.model.patch_size is not None or cfg.model.depth is not None:
            sys.exit("bench_train_step: --reference needs a stock timm arch (no patch_size/depth override)")
        m, loss, optim = cfg.model, cfg.loss, cfg.optim
        # the reference builds the predictor with --dim-hidden (so projector and predictor widths must agree)
        if m.projector_hidden_dim != m.predictor_hidden_dim:
            sys.exit("bench_train_step: the reference has one hidden width for projector and predictor")
        batch = cfg.train.batch_size
        self.args = SimpleNamespace(
            arch=reference_arch(m.arch), dim_hidden=m.projector_hidden_dim, dim_hidden_slot=4096, dim_out=m.out_dim,
            num_prototypes=m.num_prototypes, teacher_momentum=optim.teacher_momentum,
            warmup_teacher_temp=loss.warmup_teacher_temp, teacher_temp=loss.teacher_temp,
            warmup_teacher_temp_epochs=loss.warmup_teacher_temp_epochs, student_temp=loss.student_temp,
            center_momentum=loss.center_momentum, group_loss_weight=0.5, drop_path_rate=m.drop_path_rate,
            use_sinkhorn=cfg.slotmim.teacher_assign == "sinkhorn", use_cross_patch_loss=cfg.slotmim.use_cross,
            use_masked_patch_loss=cfg.slotmim.use_within, mask_loss_weight=1.0, cross_loss_weight=1.0,
            epochs=epochs, num_instances=100 * batch * epochs, world_size=1, batch_size=batch, start_epoch=epoch + 1,
        )
        self.slotmim_ref, self.vit_ref, self.epoch = slotmim_ref, vit_ref, epoch
        self.model = self.build(self.args)
        groups = ([], [])
        for name, p in self.model.named_parameters():
            if p.requires_grad:
                groups[name.endswith(".bias") or p.ndim == 1].append(p)
        self.optimizer = torch.optim.AdamW([{"params": groups[0]}, {"params": groups[1], "weight_decay": 0.0}])
        self.fp16 = self.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda") if self.fp16 else None
        self.lr, self.wd = ours.schedules.lr(ours.state.step), ours.schedules.weight_decay_at(ours.state.step)
        self.clip = optim.clip_grad
        with torch.no_grad():
            self.inputs = self.reference_inputs(to_views(ours.batch, self.device))

    def build(self, args):
        encoder = getattr(self.vit_ref, args.arch)
        return self.slotmim_ref.SlotMIM(encoder, args).to(self.device).train()

    @staticmethod
    def reference_inputs(views):
        b = views.batch
        other = torch.cat([views.crops[b:], views.crops[:b]])
        coords = reference_coords(views.crops, other, views.flips)
        masks = views.masks
        return ([views.images[:b], views.images[b:]], [coords[:b], coords[b:]], [views.flips[:b], views.flips[b:]],
                [masks[:b], masks[b:]])

    def forward(self, model, inputs, epoch):
        crops, coords, flags, masks = inputs
        with torch.autocast("cuda", dtype=torch.float16, enabled=self.fp16):
            return model(list(crops), list(coords), list(flags), list(masks), epoch)

    def step(self) -> float:
        """One iteration of the reference's train loop (its order of operations, its host reads)."""
        sync(self.device)
        start = time.perf_counter()
        for i, group in enumerate(self.optimizer.param_groups):
            group["lr"] = self.lr
            if i == 0:
                group["weight_decay"] = self.wd
        losses = self.forward(self.model, self.inputs, self.epoch)
        if any(torch.isnan(v).any() for v in losses.values() if isinstance(v, torch.Tensor)):
            self.optimizer.zero_grad()
        else:
            loss = sum(v for k, v in losses.items() if "loss" in k)
            self.optimizer.zero_grad()
            if self.scaler is not None:
                self.scaler.scale(loss).backward()
                self.scaler.unscale_(self.optimizer)
            else:
                loss.backward()
            total = 0.0
            for p in self.model.parameters():  # per-parameter clipping with one host read per tensor
                if p.grad is not None:
                    norm = p.grad.norm(2)
                    total += norm.item() ** 2
                    coef = self.clip / (norm + 1e-6)
                    if coef < 1:
                        p.grad.mul_(coef)
            if self.scaler is not None:
                self.scaler.step(self.optimizer)
                self.scaler.update()
            else:
                self.optimizer.step()
            float(loss.item()), math.sqrt(total), [float(v.item()) for v in losses.values()]
        sync(self.device)
        return time.perf_counter() - start


def load_ours_into_reference(ours, ref_model) -> None:
    """Our weights under the reference's names (student -> *_q, teacher -> *_k, predictor -> predictor_slot)."""
    state = {}
    for prefix, side in (("student", "q"), ("teacher", "k")):
        module = getattr(ours, prefix)
        for key, value in module.backbone.state_dict().items():
            state[f"encoder_{side}.{key}"] = value
        for key, value in module.projector.state_dict().items():
            state[f"projector_{side}.mlp.{key}"] = value
        state[f"grouping_{side}.prototypes_patch.weight"] = module.prototype_layer.weight.detach()
    if ours.student.mask_token is not None:
        state["encoder_q.mask_token"] = ours.student.mask_token.detach()
    for key, value in ours.student.predictor.state_dict().items():
        state[f"predictor_slot.mlp.{key}"] = value
    missing, unexpected = ref_model.load_state_dict(state, strict=False)
    missing = [k for k in missing if k not in ("center", "encoder_k.mask_token")]
    if missing or unexpected:
        sys.exit(f"bench_train_step: weight mapping failed: missing {missing[:5]}, unexpected {unexpected[:5]}")


def parity(directory: Path, args, device: torch.device) -> tuple[float, float]:
    """Total loss of ours and of the reference on identical weights and inputs (drop-path off, epoch 0)."""
    ours = Runner(args.slotmim_preset, args, device)
    ours.cfg.model.drop_path_rate = 0.0
    torch.manual_seed(0)
    ours.model = build_method(ours.cfg).to(device).train()
    ours.model.slot_capacity = ours.model.slot_capacity_limit  # room for every slot: the exact loss
    ref = ReferenceRunner(directory, ours, epoch=0)
    ref.args.drop_path_rate = 0.0
    ref.model = ref.build(ref.args)
    load_ours_into_reference(ours.model, ref.model)
    views = to_views(ours.batch, device)
    with torch.no_grad():
        mine = ours.model.losses(views, teacher_temp=ours.cfg.loss.warmup_teacher_temp)["loss"].item()
        theirs = ref.forward(ref.model, ref.reference_inputs(views), 0)
        theirs = float(sum(v for k, v in theirs.items() if "loss" in k))
    return mine, theirs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", default="vit_small_patch16_224")
    parser.add_argument("--img-size", type=int, default=224)
    parser.add_argument("--batch-size", type=int, default=8, help="images per step (each gives 2 views)")
    parser.add_argument("--steps", type=int, default=4, help="timed steps per model, after one warm-up step")
    parser.add_argument("--slotmim-preset", default="slotmim-vitb16-241k")
    parser.add_argument("--ibot-preset", default="ibot-vitb16-coco-plus")
    parser.add_argument("--reference", type=Path, metavar="DIR",
                        help="a checkout of CVMI-Lab/SlotMIM to time (and check the loss) against; never shipped")
    parser.add_argument("--no-ibot", action="store_true", help="skip the iBOT-style baseline")
    args = parser.parse_args()
    device = torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    if device.type == "cpu":
        torch.set_num_threads(1)
    if args.reference is not None:
        mine, theirs = parity(args.reference, args, device)
        print(f"loss parity on identical weights and inputs: ours {mine:.6f}  reference {theirs:.6f}  "
              f"relative difference {abs(mine - theirs) / abs(theirs):.2e}")
    runners: dict[str, object] = {"slotmim": Runner(args.slotmim_preset, args, device)}
    if not args.no_ibot:
        runners["ibot"] = Runner(args.ibot_preset, args, device)
    if args.reference is not None:
        runners["reference"] = ReferenceRunner(args.reference, runners["slotmim"])
    for runner in runners.values():
        runner.step()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(args.steps):
        for name, runner in runners.items():
            times[name].append(runner.step())
    med = {name: statistics.median(t) for name, t in times.items()}
    slot_cfg = runners["slotmim"].cfg
    print(f"{args.arch} at {args.img_size}px, batch {args.batch_size} (x2 views) on {device.type}, "
          f"{slot_cfg.train.precision}, median of {args.steps} steps")
    print(f"SlotMIM step (C={slot_cfg.model.num_prototypes}, within+cross+slot):    {med['slotmim'] * 1e3:8.1f} ms")
    if "ibot" in med:
        c_ibot = runners["ibot"].cfg.model.num_prototypes
        print(f"iBOT-style step (C={c_ibot}, within-view only):  {med['ibot'] * 1e3:8.1f} ms")
        print(f"ratio SlotMIM / iBOT-style:                    {med['slotmim'] / med['ibot']:8.2f}x   "
              "(target <= 1.25x)")
    if "reference" in med:
        print(f"reference step (CVMI-Lab/SlotMIM, same config):  {med['reference'] * 1e3:8.1f} ms")
        print(f"ratio ours / reference:                        {med['slotmim'] / med['reference']:8.2f}x   "
              f"(target <= 0.9x)")


if __name__ == "__main__":
    main()
