"""The training step as a GPU would run it, checked on CPU: it never waits for the device between log
steps (every host synchronisation is counted), the deferred center equals the immediate update, and
`train.compile=true` gives the eager losses."""

import contextlib
import math
import random

import pytest
import torch

from slotmim.config import load_preset
from slotmim.masking import BlockMasking
from slotmim.methods import build_method
from slotmim.photometric import sample_params
from slotmim.schedules import Schedules
from slotmim.train import StepWindow, TrainState, build_optimizer, train_step
from slotmim.views import overlapping_crops
from tests.helpers import REPO

torch.set_num_threads(1)
CPU = torch.device("cpu")


def tiny_cfg(preset: str = "cpu-smoke"):
    cfg = load_preset(preset)
    m = cfg.model
    m.img_size, m.patch_size, m.depth, m.num_prototypes = 32, 8, 1, 16
    m.projector_hidden_dim = m.predictor_hidden_dim = 64
    cfg.mask.min_patches = 2
    cfg.train.batch_size = 4
    return cfg


def loader_like_batch(cfg, seed: int) -> dict[str, torch.Tensor]:
    """What the loader yields (uint8 views, masks, crops, flips, photometric draws), from a seed."""
    rng = random.Random(seed)
    g = torch.Generator().manual_seed(seed)
    size, n = cfg.model.img_size, cfg.train.batch_size
    grid = size // cfg.model.patch_size
    m = cfg.mask
    masking = BlockMasking((grid, grid), m.ratio_min, m.ratio_max, m.min_patches, m.aspect_min)
    crops = [overlapping_crops(96, 80, cfg.views, rng) for _ in range(n)]
    box = [[[c[v][0] / 96, c[v][1] / 80, c[v][2] / 96, c[v][3] / 80] for c in crops] for v in range(2)]
    return {
        "view1": torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=g),
        "view2": torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=g),
        "mask1": torch.stack([torch.from_numpy(masking(rng)) for _ in range(n)]),
        "mask2": torch.stack([torch.from_numpy(masking(rng)) for _ in range(n)]),
        "crop1": torch.tensor(box[0]), "crop2": torch.tensor(box[1]),
        "flip1": torch.tensor([rng.random() < 0.5 for _ in range(n)]),
        "flip2": torch.tensor([rng.random() < 0.5 for _ in range(n)]),
        "photometric1": torch.tensor([sample_params(cfg.views, 0, rng) for _ in range(n)]),
        "photometric2": torch.tensor([sample_params(cfg.views, 1, rng) for _ in range(n)]),
    }


class Trainer:
    def __init__(self, cfg, compiled: bool = False, slot_capacity: int | None = None):
        torch.manual_seed(0)
        self.cfg = cfg
        self.model = build_method(cfg).train()
        if slot_capacity is not None:
            self.model.slot_capacity = slot_capacity
        if compiled:
            self.model.compile_()
        self.optimizer, self.scaler = build_optimizer(self.model, cfg, CPU)
        self.schedules = Schedules.from_config(cfg, 10, 100)
        self.state = TrainState(step=12)  # past the lr warm-up and the prototype freeze
        self.window = StepWindow(self.model, self.state, cfg, CPU, None, self.redo)

    def step(self, batch) -> None:
        torch.manual_seed(1000 + self.state.step)  # drop-path draws, the same for both trainers
        self.window.add(train_step(self.model, self.model.student, self.optimizer, self.scaler, self.schedules,
                                   self.state, batch, CPU, self.cfg))

    def redo(self, batch, step):
        torch.manual_seed(1000 + step)  # the first try's draws
        return train_step(self.model, self.model.student, self.optimizer, self.scaler, self.schedules, self.state,
                          batch, CPU, self.cfg, redo_of=step)


@contextlib.contextmanager
def count_host_syncs():
    """Count every call that would make the host wait for a GPU: reading values (.item, .tolist, .cpu,
    .numpy, bool/int/float of a tensor) and data-dependent shapes (nonzero, boolean-mask indexing,
    masked_select, unique). On CPU nothing waits, so the calls themselves are what is counted."""
    calls: list[str] = []
    patched = []

    def wrap(owner, name, when=None):
        original = getattr(owner, name)

        def counting(*args, **kwargs):
            if when is None or when(*args, **kwargs):
                calls.append(name)
            return original(*args, **kwargs)

        patched.append((owner, name, original))
        setattr(owner, name, counting)

    def bool_index(self, index):
        items = index if isinstance(index, tuple) else (index,)
        return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)

    for name in ("item", "tolist", "cpu", "numpy", "__bool__", "__int__", "__float__", "nonzero", "masked_select",
                 "unique"):
        wrap(torch.Tensor, name)
    for name in ("nonzero", "masked_select", "unique", "argwhere"):
        wrap(torch, name)
    wrap(torch.Tensor, "__getitem__", bool_index)
    try:
        yield calls
    finally:
        for owner, name, original in reversed(patched):
            setattr(owner, name, original)


@pytest.mark.parametrize("preset", ["cpu-smoke", "slotmim-vitb16-coco-plus-sinkhorn"])
def test_steps_between_log_steps_never_wait_for_the_device(preset):
    cfg = tiny_cfg(preset)
    trainer = Trainer(cfg)
    batches = [loader_like_batch(cfg, seed) for seed in range(4)]
    trainer.step(batches[0])  # the first step (optimizer state is created)
    with count_host_syncs() as calls:
        for batch in batches[1:]:
            trainer.step(batch)
    assert calls == [], calls  # zero per step
    with count_host_syncs() as calls:
        records = trainer.window.flush()  # the log step: one copy to the host, then host-side reads
    assert calls.count("cpu") == 1 and len(calls) <= 3, calls
    assert records["step"] == 16 and trainer.state.skipped_steps == 0
    assert trainer.model.slot_capacity >= 1


def tiny_method_cfg(method: str):
    cfg = load_preset(f"{method}-cpu-smoke")
    cfg.model.img_size, cfg.model.depth = 32, 1
    cfg.train.batch_size = 4
    if method != "mae":
        cfg.multicrop.local_crops, cfg.multicrop.local_size = 2, 16
        cfg.head.out_dim, cfg.head.hidden_dim, cfg.head.bottleneck_dim = 32, 32, 16
    else:
        cfg.mae.decoder_dim, cfg.mae.decoder_depth, cfg.mae.decoder_heads = 32, 1, 2
    return cfg


def multicrop_batch(cfg, seed: int) -> dict[str, torch.Tensor]:
    """What the multi-crop loader yields (slotmim.multicrop.MultiCropStream), from a seed."""
    from slotmim.multicrop import IBOTMasking, MultiCropTransform

    rng = random.Random(seed)
    g = torch.Generator().manual_seed(seed)
    mc, n, size = cfg.multicrop, cfg.train.batch_size, cfg.model.img_size
    batch = {"globals": torch.randint(0, 256, (n, mc.global_crops, 3, size, size), dtype=torch.uint8, generator=g),
             "step": torch.tensor(0), "role": torch.tensor(0), "cursor": torch.tensor(0), "corrupt": torch.tensor(0)}
    if mc.local_crops:
        batch["locals"] = torch.randint(0, 256, (n, mc.local_crops, 3, mc.local_size, mc.local_size),
                                        dtype=torch.uint8, generator=g)
    if mc.photometric:
        kinds = [min(i, 1) for i in range(mc.global_crops)] + [2] * mc.local_crops
        photo = MultiCropTransform(mc, size).photo
        batch["photometric"] = torch.tensor([[sample_params(photo, k, rng) for k in kinds] for _ in range(n)])
    if cfg.method == "ibot":
        grid = size // cfg.model.patch_size
        masking = IBOTMasking((grid, grid), cfg.ibot)
        batch["masks"] = torch.stack([torch.stack([torch.from_numpy(masking(rng)) for _ in range(mc.global_crops)])
                                      for _ in range(n)])
    return batch


@pytest.mark.parametrize("method", ["mae", "dino", "ibot"])
def test_the_other_methods_steps_never_wait_for_the_device_either(method):
    cfg = tiny_method_cfg(method)
    trainer = Trainer(cfg)
    batches = [multicrop_batch(cfg, seed) for seed in range(3)]
    trainer.step(batches[0])
    with count_host_syncs() as calls:
        for batch in batches[1:]:
            trainer.step(batch)
    assert calls == [], calls
    records = trainer.window.flush_all()
    assert [r["step"] for r in records] == [13, 14, 15] and trainer.state.skipped_steps == 0
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in records) and "kbar" not in records[-1]


def test_the_deferred_center_equals_the_immediate_update():
    cfg = tiny_cfg()
    trainer = Trainer(cfg)
    expected = trainer.model.center.clone()
    for seed in range(3):
        batch = loader_like_batch(cfg, seed)
        trainer.model.apply_pending_center()
        center_before = trainer.model.center.clone()
        trainer.step(batch)
        # what the step's statistics were: the teacher's mean score over both views' patches
        pending, applied, _ = trainer.model._pending_center
        assert bool(applied)
        expected = 0.9 * center_before + 0.1 * pending
        assert torch.equal(trainer.model.center, center_before)  # not yet applied
        trainer.model.apply_pending_center()
        assert torch.allclose(trainer.model.center, expected, atol=1e-7)


@pytest.mark.slow  # inductor writes and compiles C++ kernels: ~1 min on 2 cores with a cold cache
def test_compiled_forward_gives_the_eager_losses():
    """`--set train.compile=true`: the student's and teacher's forward through torch.compile, 2 steps."""
    cfg = tiny_cfg()
    batches = [loader_like_batch(cfg, seed) for seed in range(2)]
    runs = {}
    for compiled in (False, True):
        trainer = Trainer(cfg, compiled=compiled)
        for batch in batches:
            trainer.step(batch)
        runs[compiled] = (trainer, trainer.window.flush_all())
    (eager, eager_records), (comp, comp_records) = runs[False], runs[True]
    assert len(eager_records) == len(comp_records) == 2
    for a, b in zip(eager_records, comp_records):
        for key in ("loss", "loss_within", "loss_cross", "loss_slot"):
            assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-4), key
    for (name, p), q in zip(eager.model.student.named_parameters(), comp.model.student.parameters()):
        assert torch.allclose(p, q, rtol=1e-3, atol=1e-4), name


def test_the_mfu_benchmark_runs_in_its_cpu_mode():
    """benchmarks/bench_train_mfu.py --cpu: the GPU script's own code path on a small model (eager here;
    the compiled path is the test above)."""
    import subprocess
    import sys

    script = REPO / "benchmarks" / "bench_train_mfu.py"
    proc = subprocess.run([sys.executable, str(script), "--cpu", "--modes", "eager", "--steps", "1", "--warmup", "1"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = next(line for line in proc.stdout.splitlines() if line.startswith("eager"))
    assert "images/s" in line and "TFLOP/step" in line and "peak memory" in line
    flops = float(line.split("ms/step")[1].split("TFLOP/step")[0])
    assert flops > 0


def test_sinkhorn_targets_in_a_real_step(monkeypatch):
    """The Sinkhorn preset's step: the within-view targets are Sinkhorn-Knopp over each view's masked patches
    alone (zeros elsewhere), the cross-view ones over the view's aligned cells, with the preset's iterations
    and the step's teacher temperature; the center plays no part (the same losses for any center), while the
    default (centering) preset's losses do depend on it."""
    import slotmim.methods.slotmim
    from slotmim.methods.loss_slotmim import sinkhorn_knopp

    calls = []

    def recorded(scores, temp, n_iters=3, weights=None):  # the real function, its inputs and output kept
        out = sinkhorn_knopp(scores, temp, n_iters, weights)
        calls.append((scores.clone(), temp, n_iters, None if weights is None else weights.clone(), out.clone()))
        return out

    monkeypatch.setattr(slotmim.methods.slotmim, "sinkhorn_knopp", recorded)

    def losses(preset, center):
        cfg = tiny_cfg(preset)
        trainer = Trainer(cfg)
        with torch.no_grad():
            trainer.model.center.copy_(center)
        trainer.step(loader_like_batch(cfg, 0))
        record = trainer.window.flush()
        return cfg, record, (record["loss_within"], record["loss_cross"])

    center = torch.randn(16, generator=torch.Generator().manual_seed(3))
    cfg, record, plain = losses("slotmim-vitb16-coco-plus-sinkhorn", torch.zeros(16))
    assert cfg.slotmim.teacher_assign == "sinkhorn" and cfg.slotmim.sinkhorn_iters == 3
    assert len(calls) == 4  # 2 views x (within, cross)
    within, cross = [c for c in calls if c[3] is not None], [c for c in calls if c[3] is None]
    assert len(within) == len(cross) == 2
    for scores, temp, n_iters, weights, out in calls:
        assert n_iters == 3 and temp == pytest.approx(record["teacher_temp"])
    for scores, temp, _, weights, out in within:
        masked = weights.bool()
        assert 0 < masked.sum() < len(masked)
        assert torch.equal(out[~masked], torch.zeros_like(out[~masked]))
        assert torch.allclose(out[masked], sinkhorn_knopp(scores[masked], temp, 3), atol=1e-6)
        assert torch.allclose(out[masked].sum(1), torch.ones(int(masked.sum())), atol=1e-5)
    for scores, temp, _, _, out in cross:
        assert torch.allclose(out.sum(1), torch.ones(len(out)), atol=1e-5)
        # balanced: each prototype's mass is closer to an equal share than under a plain softmax
        share = len(out) / out.shape[1]
        plain_mass = torch.softmax(scores / temp, dim=1).sum(0)
        assert (out.sum(0) - share).abs().max() < (plain_mass - share).abs().max()
    calls.clear()
    assert losses("slotmim-vitb16-coco-plus-sinkhorn", center)[2] == plain
    assert len(calls) == 4
    calls.clear()
    centered = losses("cpu-smoke", torch.zeros(16))[2]
    assert losses("cpu-smoke", center)[2] != centered and calls == []


def test_overflowing_slot_lists_skip_the_step_and_the_log_step_redoes_it_with_no_key_left_out():
    """Slot lists too short for the present keys (1 per image, K-bar is several): each such step is skipped
    on the device (no host sync), and the log step grows the lists and redoes those steps on their own
    batches: the result is the run whose lists were long enough from the start."""
    cfg = tiny_cfg()
    cfg.model.drop_path_rate = 0.0
    batches = [loader_like_batch(cfg, seed) for seed in range(3)]
    short, long = Trainer(cfg, slot_capacity=1), Trainer(cfg, slot_capacity=16)  # 16: every prototype
    short.step(batches[0])
    with count_host_syncs() as calls:
        for batch in batches[1:]:
            short.step(batch)
    assert calls == []
    for batch in batches:
        long.step(batch)
    assert short.state.step == long.state.step == 15
    short_records, long_records = short.window.flush_all(), long.window.flush_all()
    assert short.model.slot_overflow_steps == 3 and long.model.slot_overflow_steps == 0
    assert short.state.skipped_steps == long.state.skipped_steps == 0
    assert 1 < short.model.slot_capacity <= 16
    for a, b in zip(short_records, long_records):
        assert a["step"] == b["step"] and a["slot_redone"] and "slot_redone" not in b and "batch" not in a
        assert a["slot_keys_global"] == a["slot_keys_local"] == b["slot_keys_global"] > 3 * 2 * cfg.train.batch_size
        assert abs(a["loss"] - b["loss"]) < 1e-5 and abs(a["loss_slot"] - b["loss_slot"]) < 1e-5
    # the redone steps ran in their order, on the state the skipped ones left: the same weights and teacher
    for (name, p), q in zip(short.model.state_dict().items(), long.model.state_dict().values()):
        assert torch.allclose(p, q, atol=2e-6), name


def _first_linear(model):
    student = model.student
    return (student.encoder if model.name == "mae" else student.backbone).blocks[0].mlp.fc1  # a linear


def _autocast_cfg(method: str, precision: str):
    cfg = tiny_cfg() if method == "slotmim" else tiny_method_cfg(method)
    cfg.train.autocast_cpu, cfg.train.precision = True, precision
    return cfg


def _batch(cfg, seed):
    return loader_like_batch(cfg, seed) if cfg.method == "slotmim" else multicrop_batch(cfg, seed)


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
@pytest.mark.parametrize("method", ["slotmim", "mae", "dino", "ibot"])
def test_every_method_trains_under_real_cpu_autocast(method, precision):
    """train.autocast_cpu: the real train_step under torch.autocast("cpu") (the backbone runs in the half
    dtype; fp16 with its GradScaler): finite fp32 losses close to fp32's on the same weights and batch."""
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}[precision]
    losses = {}
    for name in ("fp32", precision):
        cfg = _autocast_cfg(method, name)
        trainer = Trainer(cfg)
        assert trainer.scaler.is_enabled() == (name == "fp16")
        if name == "fp16":  # the default 2**16 overflows these tiny models' first steps (the scaler then backs off)
            trainer.scaler = torch.amp.GradScaler("cpu", init_scale=16.0)
        seen = []
        _first_linear(trainer.model).register_forward_hook(lambda module, args, out: seen.append(out.dtype))
        for seed in range(2):
            trainer.step(_batch(cfg, seed))
        records = trainer.window.flush_all()
        assert set(seen) == {dtype if name != "fp32" else torch.float32}
        assert trainer.state.skipped_steps == 0 and all(math.isfinite(r["loss"]) for r in records)
        losses[name] = [r["loss"] for r in records]
    assert losses[precision] == pytest.approx(losses["fp32"], rel=3e-2)


def _centers(model) -> list[torch.Tensor]:
    return [m.center.clone() for m in model.modules() if hasattr(m, "center_momentum") and hasattr(m, "center")]


@pytest.mark.parametrize("method", ["slotmim", "dino", "ibot"])
def test_an_fp16_overflow_under_autocast_moves_neither_the_teacher_nor_the_centers(method):
    """GradScaler semantics under real fp16 autocast: a scale so large that the gradients overflow skips
    the step (student, EMA teacher and every center as they were, the scale backs off); the next step,
    at the backed-off scale, moves them."""
    cfg = _autocast_cfg(method, "fp16")
    trainer = Trainer(cfg)
    trainer.scaler = torch.amp.GradScaler("cpu", init_scale=2.0**127)
    model = trainer.model
    with torch.no_grad():
        for center in (m.center for m in model.modules() if hasattr(m, "center_momentum") and hasattr(m, "center")):
            center.fill_(0.01)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    trainer.step(_batch(cfg, 0))
    trainer.window.flush_all()
    model.apply_pending()
    assert trainer.state.skipped_steps == 1
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())  # nothing moved, centers included
    assert trainer.scaler.get_scale() < 2.0**127
    trainer.scaler = torch.amp.GradScaler("cpu", init_scale=16.0)  # a scale that fits
    trainer.step(_batch(cfg, 1))
    trainer.window.flush_all()
    model.apply_pending()
    assert trainer.state.skipped_steps == 1
    after = model.state_dict()
    teacher = [k for k in before if k.startswith("teacher.")]
    assert any(not torch.equal(before[k], after[k]) for k in teacher)
    assert all(not torch.equal(c, torch.full_like(c, 0.01)) for c in _centers(model))
