"""The training loop's edge branches, in-process and tiny (ViT at 32 px, one block, 3 steps in well under a
second): a checkpoint inside the run, slot lists sized on the first batch, `train.compile`, batch sizes that do not
split over the ranks, gradient clipping without gradients, CUDA autocast choices, the optimizer-step skip
rule, and the metrics log on a terminal without tensorboard."""

from __future__ import annotations

import json
import sys
import warnings

import pytest
import torch

import slotmim.train as train_module
from slotmim.checkpoint import read_checkpoint
from slotmim.config import load_preset
from slotmim.errors import SlotMIMError
from slotmim.methods.slotmim import SlotMIM
from slotmim.metrics import MetricsLog
from slotmim.train import _optimizer_step, autocast_for, clip_gradients, train

torch.set_num_threads(1)


def _tiny_cfg():
    cfg = load_preset("cpu-smoke")
    m = cfg.model
    m.img_size, m.patch_size, m.depth, m.num_prototypes, m.out_dim = 32, 8, 1, 16, 32
    m.projector_hidden_dim = m.predictor_hidden_dim = 32
    cfg.mask.min_patches = 2
    t = cfg.train
    t.batch_size, t.max_steps, t.checkpoint_every, t.log_every, t.num_workers, t.shuffle_buffer = 4, 3, 2, 1, 0, 8
    cfg.validate("test")
    return cfg


def test_checkpoint_inside_the_run_and_slot_lists_sized_on_the_first_batch(tiny_catalog, tmp_path, monkeypatch,
                                                                           capsys):
    cfg = _tiny_cfg()
    cfg.slotmim.slot_capacity = 1  # the preset's capacity below the slots present at init (K-bar starts above it)
    saved = []
    real_save = train_module._save
    monkeypatch.setattr(train_module, "_save", lambda out, model, opt, scaler, state, *rest: (
        saved.append(state.step), real_save(out, model, opt, scaler, state, *rest)))
    summary = train(cfg, str(tiny_catalog), tmp_path / "run")
    assert summary["step"] == 3 and saved == [2, 3]  # checkpoint_every=2 inside the run, then the end
    assert read_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["step"] == 3
    assert "redone" not in capsys.readouterr().out  # sized before the first step: nothing overflowed
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3] and records[0]["kbar"] > 1
    assert all(r["slot_capacity"] >= r["slots_per_image"] > 1 and r["skipped_steps"] == 0 for r in records)
    # no key left out: every present teacher slot of both views served as a key
    assert all(r["slot_keys_global"] == r["slot_keys_local"] > 0 for r in records)


def test_compile_is_applied_when_asked(tiny_catalog, tmp_path, monkeypatch):
    calls = []  # what would be compiled (compiling itself takes minutes on a CPU): run eagerly instead
    monkeypatch.setattr(torch, "compile", lambda fn, **kwargs: (calls.append(fn.__name__), fn)[1])
    cfg = _tiny_cfg()
    cfg.train.compile, cfg.train.max_steps = True, 1
    assert train(cfg, str(tiny_catalog), tmp_path / "run")["step"] == 1
    assert calls == ["encode", "heads"]  # the student's encoder, the teacher's heads


def test_batch_must_split_over_the_ranks(tiny_catalog, tmp_path, monkeypatch):
    monkeypatch.setattr(train_module.distributed, "world_size", lambda: 3)
    with pytest.raises(SlotMIMError) as info:
        train(_tiny_cfg(), str(tiny_catalog), tmp_path / "run")
    assert str(info.value) == "batch size 4 is not divisible by the 3 processes; pick a multiple"
    assert not (tmp_path / "run").exists()


def test_clip_gradients_without_gradients():
    params = [torch.nn.Parameter(torch.ones(3))]
    norm = clip_gradients(params, 1.0, per_param=True)
    assert norm.shape == () and float(norm) == 0.0 and params[0].grad is None


def test_autocast_choices():
    cfg = load_preset("cpu-smoke")
    cfg.train.precision = "fp32"
    assert not isinstance(autocast_for(cfg, torch.device("cuda")), torch.autocast)
    with warnings.catch_warnings():  # no GPU here: torch warns and disables the context, the dtype is what counts
        warnings.simplefilter("ignore")
        for precision, dtype in (("bf16", torch.bfloat16), ("fp16", torch.float16)):
            cfg.train.precision = precision
            context = autocast_for(cfg, torch.device("cuda"))
            assert isinstance(context, torch.autocast) and context.fast_dtype == dtype
    cfg.train.precision = "bf16"
    assert not isinstance(autocast_for(cfg, torch.device("cpu")), torch.autocast)  # CPU trains in fp32


class _Optimizer:
    def __init__(self, fused: bool):
        self.defaults = {"fused": True} if fused else {}
        self.steps = []

    def step(self):
        self.steps.append(getattr(self, "found_inf", None))


def test_optimizer_step_skip_rule():
    fused = _Optimizer(fused=True)
    _optimizer_step(fused, torch.tensor([1.0]), fused.step)  # the kernel gets the flag and decides itself
    assert len(fused.steps) == 1 and fused.steps[0].shape == () and float(fused.steps[0]) == 1.0
    assert not hasattr(fused, "found_inf")
    plain = _Optimizer(fused=False)
    _optimizer_step(plain, torch.tensor(1.0), plain.step)  # skipped on the host
    assert plain.steps == []
    _optimizer_step(plain, torch.tensor(0.0), plain.step)
    _optimizer_step(plain, None, plain.step)
    assert plain.steps == [None, None]


def test_metrics_log_on_a_terminal_without_tensorboard(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails: no tensorboard
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    log = MetricsLog(tmp_path, True, total_steps=4, start_step=0, log_every=2)
    assert log._tb is None and log._progress is not None
    log.step({"step": 1, "loss": 2.5, "images_per_s": 10.0, "lr": 1e-3})
    log.message("warning: something to read")
    assert log._progress.tasks[0].completed == 1 and log._progress.tasks[0].fields["info"] == "loss 2.500  10.0 img/s"
    log.close()
    assert log._progress.finished is False and not (tmp_path / "tensorboard").exists()
    assert json.loads((tmp_path / "metrics.jsonl").read_text()) == {"step": 1, "loss": 2.5, "images_per_s": 10.0,
                                                                    "lr": 1e-3}
    assert "warning: something to read" in capsys.readouterr().out


def test_a_run_whose_slot_lists_overflow_redoes_those_steps(tiny_catalog, tmp_path, monkeypatch, capsys):
    """Without the first-batch sizing, lists of 1 per image overflow at once: the loop's log step redoes the
    step on its batch with longer lists, logs it as redone, and no key is left out of any logged step."""
    cfg = _tiny_cfg()
    cfg.slotmim.slot_capacity = 1
    monkeypatch.setattr(SlotMIM, "first_batch", lambda *args: None)
    train(cfg, str(tiny_catalog), tmp_path / "run")
    assert "1 step(s) before step 1 had more present slots than the slot lists held; redone with" in \
        capsys.readouterr().out
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3] and records[0]["slot_redone"] and "epoch" in records[0]
    assert all(r["slot_keys_global"] == r["slot_keys_local"] > 0 and r["skipped_steps"] == 0 for r in records)
    assert read_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["slot_overflow_steps"] == 1


def test_a_run_without_the_slot_loss_logs_no_slot_list_metrics(tiny_catalog, tmp_path):
    """With slotmim.use_slot off, the slot lists' metrics are not logged (their loss is switched off)."""
    cfg = _tiny_cfg()
    cfg.slotmim.use_slot, cfg.train.max_steps = False, 1
    assert train(cfg, str(tiny_catalog), tmp_path / "run")["step"] == 1
    (record,) = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert not {"slot_keys_local", "slot_keys_global", "slot_overflow"} & set(record)
    assert record["step"] == 1 and record["skipped_steps"] == 0 and "loss" in record
