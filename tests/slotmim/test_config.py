"""Strict configuration, checked branch by branch: slotmim.config's section/field/range checks and
slotmim-train's option checks (in-process, no training). The core's spec language: tests/core/test_tomlcfg.py."""

from __future__ import annotations

import runpy
import sys

import pytest

from slotmim import cli
from slotmim.config import Config, load_preset
from slotmim.errors import SlotMIMError
from slotmim_core.errors import UserError


# ------------------------------------------------------------------------------------------- slotmim.config
@pytest.mark.parametrize("data, message", [
    ({"modle": {"depth": 2}}, "cfg: unknown section 'modle' (did you mean 'model'?)"),
    ({"model": 3}, "cfg: [model] must be a table of settings, got 3"),
    ({"loss": {"teacher_assign": "argmax"}},  # an old-layout key: the message names its new place
     "cfg: slotmim.teacher_assign must be 'center' or 'sinkhorn', got 'argmax'"),
    ({"loss": {"within_mean": "pixel"}}, "cfg: slotmim.within_mean must be 'batch' or 'image', got 'pixel'"),
    ({"loss": {"warmup_teacher_temp_epochs": -1}}, "cfg: loss.warmup_teacher_temp_epochs must be >= 0"),
    ({"train": {"precision": "fp8"}}, "cfg: train.precision must be bf16, fp16 or fp32, got 'fp8'"),
    ({"loss": {"use_within": False, "use_cross": False, "use_slot": False}},
     "cfg: every loss is switched off; enable one of slotmim.use_within/use_cross/use_slot"),
    ({"mask": {"ratio_min": 0.6, "ratio_max": 0.5}}, "cfg: need 0 <= mask.ratio_min <= mask.ratio_max < 1"),
    ({"views": {"flip_p": 1.5}}, "cfg: views.flip_p must be a finite number in [0, 1], got 1.5"),
    ({"model": {"drop_path_rate": 1.0}}, "cfg: model.drop_path_rate must be a finite number in [0, 1), got 1.0"),
    ({"model": {"depth": 0}}, "cfg: model.depth must be a finite number in [1, 64], got 0"),
    ({"loss": {"slot_temp": 0}}, "cfg: slotmim.slot_temp must be a finite number above 0, got 0.0"),
    ({"loss": {"use_slot": 1}}, "cfg: [loss]: use_slot must be true or false, got 1"),
])
def test_config_rejects_with_one_line(data, message):
    with pytest.raises(UserError) as info:  # SlotMIMError or the shared layer's ConfigError
        Config.from_dict(data, "cfg")
    text = str(info.value)
    assert "\n" not in text
    if message.endswith("?)"):
        assert text.startswith(message)
    else:
        assert text == message


def test_config_arch_without_patch_in_its_name():
    import timm

    arch = next(name for name in timm.list_models("vit_*") if "patch" not in name)
    with pytest.raises(SlotMIMError) as info:
        Config.from_dict({"model": {"arch": arch}}, "cfg")
    assert str(info.value) == (f"cfg: cannot tell the patch size of model.arch {arch!r} "
                               "(a timm VisionTransformer name holds patchN); set model.patch_size")
    assert Config.from_dict({"model": {"arch": arch, "patch_size": 16}}, "cfg").model.patch_size == 16


def test_config_base_key_ignored_and_integral_floats_become_ints():
    cfg = Config.from_dict({"base": "cpu-smoke", "train": {"seed": 7.0, "epochs": 3}, "description": "d"}, "cfg")
    assert cfg.train.seed == 7 and isinstance(cfg.train.seed, int)
    assert cfg.train.epochs == 3.0 and isinstance(cfg.train.epochs, float) and cfg.description == "d"
    assert Config.from_dict(cfg.to_dict(), "again").to_dict() == cfg.to_dict()


# ------------------------------------------------------------------------------------------- slotmim-train
@pytest.mark.parametrize("name, rows, preset", [
    ("coco-plus", 10, "slotmim-vitb16-coco-plus"), ("coco-plus-2", 10**7, "slotmim-vitb16-coco-plus"),
    ("imagenet", 241_000, "slotmim-vitb16-241k"), ("x", 500_000, "slotmim-vitb16-241k"),
    ("x", 500_001, "slotmim-vitb16-1.28m"), ("x", 2_500_000, "slotmim-vitb16-1.28m"),
    ("x", 2_500_001, "slotmim-vitb16-4m"),
])
def test_default_preset_per_data_scale(name, rows, preset):
    assert cli.default_preset(name, rows) == preset
    load_preset(preset)  # a preset that exists


@pytest.mark.parametrize("args, message", [
    ([], "missing option '--catalog' (a catalog.parquet, its folder, or a recipe name)"),
    (["--catalog", "x", "--epochs", "1", "--max-steps", "2"],
     "--epochs and --max-steps are exclusive; pass one of them"),
    (["--catalog", "x", "--stop-at", "0"], "--stop-at must be a step of 1 or more, got 0"),
    (["--catalog", "x", "--allow-other-catalog"], "--allow-other-catalog only applies with --resume"),
])
def test_train_option_errors(args, message, capsys):
    assert cli.main(args) == 2
    assert capsys.readouterr().err == f"slotmim-train: error: {message}\n"


def test_train_without_preset_names_the_default(tiny_catalog, tmp_path, monkeypatch, capsys):
    import slotmim.train

    seen = {}

    def fake_train(cfg, catalog, out, **kwargs):
        seen.update(cfg=cfg, catalog=catalog, out=out, **kwargs)
        return {"step": 5, "loss": 1.25}

    monkeypatch.setattr(slotmim.train, "train", fake_train)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["--catalog", str(tiny_catalog), "--max-steps", "5", "--set", "train.seed=3"]) == 0
    captured = capsys.readouterr()
    assert captured.err.endswith(f"slotmim-train: no --preset given; using slotmim-vitb16-241k for 40 images in "
                                 f"{tiny_catalog.parent.name}\n")
    out = tmp_path.joinpath("runs", f"slotmim-vitb16-241k-{tiny_catalog.parent.name}").relative_to(tmp_path)
    assert captured.out == f"slotmim-train: step 5 loss 1.2500 -> {out / 'checkpoints' / 'last.pt'}\n"
    assert seen["cfg"].train.max_steps == 5 and seen["cfg"].train.seed == 3 and seen["out"] == out
    assert seen["resume"] is False and seen["stop_at"] is None


def test_worker_errors_keep_the_original_message(tiny_catalog, monkeypatch, capsys):
    import slotmim.train

    def worker_failure(*args, **kwargs):  # how a DataLoader re-raises an error from a worker
        raise SlotMIMError("Caught SlotMIMError in DataLoader worker process 0.\nOriginal Traceback (most recent "
                           "call last):\n  File \"x.py\", line 1, in f\nslotmim.errors.SlotMIMError: shard 0.tar: "
                           "truncated")

    monkeypatch.setattr(slotmim.train, "train", worker_failure)
    assert cli.main(["--catalog", str(tiny_catalog), "--preset", "cpu-smoke"]) == 2
    assert capsys.readouterr().err == "slotmim-train: error: shard 0.tar: truncated\n"


@pytest.mark.filterwarnings("ignore:'slotmim.cli' found in sys.modules")
def test_module_entry_point(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["slotmim.cli", "presets"])
    with pytest.raises(SystemExit) as info:
        runpy.run_module("slotmim.cli", run_name="__main__")
    assert info.value.code == 0
    assert "cpu-smoke" in capsys.readouterr().out
