"""End to end: the loss falls on the demo catalog, resume is exact, resume with another worker count or world
size restarts the epoch's data order from the saved weights, torchrun with 2 gloo processes gathers every
rank's slot keys, the export loads in plain timm, and bad input gives one-line errors.
(The catalog fixtures come from test_slotmim_fixtures through conftest.)"""

import json
import math
import subprocess

import pytest
import timm
import torch

from slotmim.cli import main
from slotmim.errors import SlotMIMError
from slotmim.export import create_timm_backbone, export_teacher
from slotmim.teacher import load_teacher
from tests.helpers.slotmim_catalogs import BIN, SUBPROCESS_ENV, TINY

torch.set_num_threads(1)


def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def tiny_run(tiny_catalog, tmp_path_factory):
    """8 steps of the tiny model over the tiny catalog (crosses an epoch boundary at step 5)."""
    out = tmp_path_factory.mktemp("runs") / "full"
    args = ["--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--max-steps", "8", "--out", str(out)]
    assert main(args) == 0
    return out


def test_loss_falls_on_the_demo_catalog(demo_catalog, tmp_path):
    out = tmp_path / "smoke"
    # cpu-smoke with 2 blocks instead of 12 to fit the test budget; 3 epochs of 11 steps
    args = ["--catalog", str(demo_catalog), "--preset", "cpu-smoke", "--set", "model.depth=2", "--max-steps", "33",
            "--out", str(out)]
    assert main(args) == 0
    records = _metrics(out)
    assert len(records) == 33 and all(math.isfinite(r["loss"]) for r in records)
    # With the reference weighting (0.1 per slot term) the total moves little in 33 steps: the patch
    # targets are still near uniform and tau_t steps from 0.04 to 0.07 at epoch 1. The slot InfoNCE is
    # what learns within this budget (measured: 4.1 over the first 4 steps -> 3.5 over the last 8).
    slot = [r["loss_slot"] for r in records]
    first, last = sum(slot[:4]) / 4, sum(slot[-8:]) / 8
    assert last < 0.92 * first, (first, last)
    record = _metrics(out)[-1]
    for key in ("loss_within", "loss_cross", "loss_slot", "lr", "weight_decay", "momentum", "teacher_temp", "kbar",
                "grad_norm", "images_per_s", "memory_gb", "skipped_steps", "corrupt_samples"):
        assert key in record
    assert 1 <= record["kbar"] <= 64
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))


def test_two_n_steps_equal_n_plus_resume_plus_n(tiny_catalog, tiny_run, tmp_path):
    out = tmp_path / "split"
    common = ["--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--max-steps", "8", "--out", str(out)]
    assert main(common + ["--stop-at", "4"]) == 0
    assert torch.load(out / "checkpoints" / "last.pt", weights_only=True)["step"] == 4
    assert main(common + ["--resume"]) == 0
    full = torch.load(tiny_run / "checkpoints" / "last.pt", weights_only=True)
    split = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert full["step"] == split["step"] == 8
    for key, value in full["model"].items():
        assert torch.equal(value, split["model"][key]), key
    for a, b in zip(_metrics(tiny_run), _metrics(out)):
        assert a["step"] == b["step"] and a["loss"] == b["loss"] and a["corrupt_samples"] == b["corrupt_samples"]


def test_export_loads_in_timm_with_identical_features(tiny_run, tmp_path):
    ckpt = tiny_run / "checkpoints" / "last.pt"
    target = tmp_path / "teacher.safetensors"
    assert main(["export", str(ckpt), str(target)]) == 0
    from safetensors import safe_open

    with safe_open(str(target), framework="pt") as f:
        meta = f.metadata()
    model = timm.create_model(meta["timm_model"], pretrained=False, num_classes=0, **json.loads(meta["timm_kwargs"]))
    from safetensors.torch import load_file

    model.load_state_dict(load_file(str(target)))
    model.eval()
    teacher = load_teacher(ckpt)
    images = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(model.forward_features(images), teacher.backbone.forward_features(images))
        expected = teacher.backbone.forward_features(images)
        assert torch.equal(create_timm_backbone(target).forward_features(images), expected)
        exported = load_teacher(target)
        assert torch.equal(exported.prototype_scores(images), teacher.prototype_scores(images))
    scores = teacher.prototype_scores(images)
    assert scores.shape == (2, teacher.num_prototypes, 8, 8)
    assert teacher.patch_size == 8 and teacher.embed_dim == 192 and not teacher.training
    assert torch.allclose(teacher.prototypes.norm(dim=1), torch.ones(teacher.num_prototypes))
    assert float(scores.abs().max()) <= 1.0 + 1e-5


def test_export_of_a_bad_file_is_an_error(tmp_path):
    export_target = tmp_path / "x.safetensors"
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SlotMIMError, match="could not be read"):
        export_teacher(tmp_path / "bad.pt", export_target)


def _ckpt(run):
    return torch.load(run / "checkpoints" / "last.pt", weights_only=True)


def assert_one_step_from(before: dict, after: dict, momentum: float) -> None:
    """`after` is one step on from the weights of `before`: its teacher is the EMA of `before`'s teacher
    and its own student (as `slotmim.layers.ema_update` makes it), and each student weight moved by at most
    a few learning rates (one AdamW step from a fresh start would be nowhere near)."""
    assert after["step"] == before["step"] + 1
    teacher = [k for k in after["model"] if k.startswith("teacher.")]
    assert teacher
    for key in teacher:
        student = after["model"]["student." + key.removeprefix("teacher.")]
        expected = momentum * before["model"][key] + (1 - momentum) * student
        assert torch.allclose(after["model"][key], expected, rtol=1e-5, atol=1e-6), key
    lr = after["optimizer"]["param_groups"][0]["lr"]
    moved = max(float((after["model"][k] - before["model"][k]).abs().max())
                for k in after["model"] if k.startswith("student."))
    assert 0 < moved <= 3 * lr + 1e-6, (moved, lr)


def test_resume_with_another_worker_count_restarts_the_epoch_from_the_saved_step(tiny_catalog, tiny_run, tmp_path,
                                                                                 capsys):
    out = tmp_path / "workers"
    common = ["--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--max-steps", "8", "--out", str(out)]
    assert main(common + ["--stop-at", "2"]) == 0  # cpu-smoke: 1 loader worker
    saved = _ckpt(out)
    assert (saved["step"], saved["world_size"], saved["num_workers"]) == (2, 1, 1)
    capsys.readouterr()
    assert main(common + ["--resume", "--stop-at", "3", "--set", "train.num_workers=0"]) == 0
    assert ("warning: resuming with 1 ranks x 0 workers instead of 1 x 1: the data order of this epoch restarts"
            in capsys.readouterr().err)
    one_on = _ckpt(out)
    assert one_on["num_workers"] == 0
    # the step after the saved one, on the same schedule, from the saved weights
    records = _metrics(out)
    assert [r["step"] for r in records] == [1, 2, 3]
    reference = {r["step"]: r for r in _metrics(tiny_run)}
    assert records[2]["lr"] == reference[3]["lr"] and records[2]["momentum"] == reference[3]["momentum"]
    assert_one_step_from(saved, one_on, records[2]["momentum"])
    # the same layout again: an exact resume, no warning
    assert main(common + ["--resume", "--stop-at", "4", "--set", "train.num_workers=0"]) == 0
    assert "warning" not in capsys.readouterr().err
    # The data order restarted at step 2: after steps 3 and 4 the stream has consumed exactly what the first
    # run's had after steps 1 and 2 (the same samples from the start of the epoch, corrupt ones included),
    # not the 4 batches of an uninterrupted epoch.
    cursors = saved["ranks"][0]["cursors"]
    assert _ckpt(out)["ranks"][0]["cursors"] == cursors and list(cursors) == [0] and 16 <= cursors[0] < 24


def test_torchrun_two_gloo_processes_gather_every_rank_s_slot_keys(tiny_catalog, tmp_path, capsys):
    out, dump = tmp_path / "ddp", tmp_path / "keys"
    cmd = [str(BIN / "torchrun"), "--standalone", "--nproc_per_node", "2", "-m", "slotmim",
           "--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--max-steps", "3", "--out", str(out)]
    env = {**SUBPROCESS_ENV, "SLOTMIM_DUMP_SLOT_KEYS": str(dump)}  # each rank saves its own and the gathered keys
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = _metrics(out)
    assert [r["step"] for r in records] == [1, 2, 3]
    for step, record in enumerate(records, start=1):
        ranks = [torch.load(dump / f"rank{r}-call{step}.pt", weights_only=True) for r in range(2)]
        gathered_count = 0
        for view in range(2):
            own = [keys[valid] for keys, valid in (rank["local"][view] for rank in ranks)]
            assert len(own[0]) and len(own[1]) and not torch.equal(own[0][:1], own[1][:1])  # different images
            for rank in ranks:  # every rank holds the union of both ranks' keys, rank 0's first
                keys, valid = rank["gathered"][view]
                assert torch.equal(keys[valid], torch.cat(own))
            gathered_count += len(own[0]) + len(own[1])
        # the logged counts: all gathered keys, and the ranks' mean of their own
        assert record["slot_keys_global"] == gathered_count == 2 * record["slot_keys_local"]
    assert "batch 8 on 2 x cpu" in proc.stdout
    ckpt = _ckpt(out)
    assert ckpt["world_size"] == 2 and len(ckpt["ranks"]) == 2
    # the same run resumed on one process: a warning, then one step on from the saved weights
    capsys.readouterr()
    assert main(["--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--max-steps", "4", "--out", str(out),
                 "--resume"]) == 0
    assert "warning: resuming with 1 ranks x 1 workers instead of 2 x 1" in capsys.readouterr().err
    after = _ckpt(out)
    assert after["world_size"] == 1 and [r["step"] for r in _metrics(out)] == [1, 2, 3, 4]
    assert_one_step_from(ckpt, after, _metrics(out)[-1]["momentum"])


def _cli(*args, env=None):
    return subprocess.run([str(BIN / "slotmim-train"), *args], capture_output=True, text=True,
                          env=env or SUBPROCESS_ENV, timeout=120)


def test_bad_input_gives_one_line_errors(tiny_catalog, tiny_run, tmp_path, capsys):
    cases = [
        (["--catalog", str(tmp_path / "missing")], "not found"),
        (["--catalog", str(tiny_catalog), "--preset", "nope"], "unknown preset 'nope'"),
        (["--catalog", str(tiny_catalog), *TINY, "--set", "model.nope=1"], "unknown key 'nope'"),
        (["--catalog", str(tiny_catalog), *TINY, "--out", str(tmp_path / "fresh"), "--resume"], "no checkpoint"),
        (["--catalog", str(tiny_catalog), *TINY, "--out", str(tiny_run)], "already holds a run"),
        (["--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--out", str(tiny_run), "--resume",
          "--set", "loss.slot_temp=0.3"], "used other settings (slotmim.slot_temp)"),
        (["--catalog", str(tiny_catalog), *TINY, "--batch-size", "64"], "fewer than one global batch"),
        (["export", str(tmp_path / "none.pt"), str(tmp_path / "o.safetensors")], "does not exist"),
    ]
    for args, message in cases:
        assert main(args) == 2, args
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, lines)
    # and through the installed console script: exit status 2, one line, no traceback
    proc = _cli("--catalog", str(tmp_path / "missing"))
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_help_lists_presets():
    proc = _cli("--help")
    assert proc.returncode == 0 and "cpu-smoke" in proc.stdout and "export" in proc.stdout


def test_a_non_finite_step_is_skipped_and_counted(tiny_catalog):
    from slotmim.config import load_preset
    from slotmim.loader import StreamPlan, make_loader, open_catalog
    from slotmim.methods import build_method
    from slotmim.schedules import Schedules
    from slotmim.train import StepWindow, TrainState, build_optimizer, train_step

    cfg = load_preset("cpu-smoke")
    cfg.model.depth, cfg.train.batch_size, cfg.train.shuffle_buffer = 1, 4, 8
    catalog = open_catalog(tiny_catalog)
    batch = next(iter(make_loader(catalog, cfg, 0, 1, StreamPlan(), num_workers=0)))
    model = build_method(cfg)
    optimizer, scaler = build_optimizer(model, cfg, torch.device("cpu"))
    schedules = Schedules.from_config(cfg, 10, 100)
    state = TrainState()
    losses = model.losses
    def nan_loss(*a, **k):  # a NaN that still has its graph, as a diverged step has
        out = losses(*a, **k)
        return {**out, "loss": out["loss"] * float("nan")}

    model.losses = nan_loss
    before = {k: v.clone() for k, v in model.state_dict().items()}
    window = StepWindow(model, state, cfg, torch.device("cpu"), None)
    window.add(train_step(model, model.student, optimizer, scaler, schedules, state, batch, torch.device("cpu"), cfg))
    record = window.flush()
    model.apply_pending_center()
    assert state.skipped_steps == record["skipped_steps"] == 1 and state.step == 1
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())  # nothing moved
    model.losses = losses
    window.add(train_step(model, model.student, optimizer, scaler, schedules, state, batch, torch.device("cpu"), cfg))
    window.flush()
    model.apply_pending_center()
    assert state.skipped_steps == 1 and not torch.equal(before["teacher.projector.0.weight"],
                                                        model.state_dict()["teacher.projector.0.weight"])
    assert not torch.equal(before["center"], model.center)


def test_an_fp16_overflow_skips_the_step_the_ema_and_the_center(tiny_catalog):
    """The grad scaler's skipped step (inf gradients) must leave student, teacher and center alone."""
    from slotmim.config import load_preset
    from slotmim.loader import StreamPlan, make_loader, open_catalog
    from slotmim.methods import build_method
    from slotmim.schedules import Schedules
    from slotmim.train import StepWindow, TrainState, build_optimizer, train_step

    cfg = load_preset("cpu-smoke")
    cfg.model.depth, cfg.train.batch_size, cfg.train.shuffle_buffer = 1, 4, 8
    catalog = open_catalog(tiny_catalog)
    batch = next(iter(make_loader(catalog, cfg, 0, 1, StreamPlan(), num_workers=0)))
    model = build_method(cfg)
    optimizer, _ = build_optimizer(model, cfg, torch.device("cpu"))
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**127)  # the scaled loss's gradients overflow
    schedules = Schedules.from_config(cfg, 10, 100)
    state = TrainState()
    with torch.no_grad():
        model.center.fill_(0.01)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    window = StepWindow(model, state, cfg, torch.device("cpu"), None)
    window.add(train_step(model, model.student, optimizer, scaler, schedules, state, batch, torch.device("cpu"), cfg))
    record = window.flush()
    model.apply_pending_center()
    assert state.skipped_steps == record["skipped_steps"] == 1 and state.step == 1
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())  # nothing moved, center included
    assert scaler.get_scale() < 2.0**127  # the scaler backed off
