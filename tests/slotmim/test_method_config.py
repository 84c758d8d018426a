"""slotmim.method_config: the MAE / DINO / iBOT sections' checks, one message each; a method added from its own
module alone gets its section (presets, --set, ranges, pairs, checks); the written sections keep their order."""

from __future__ import annotations

import copy
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from slotmim.config import Config
from slotmim.errors import SlotMIMError
from slotmim.method_config import METHOD_SECTIONS, MAEConfig, arch_patch_size
from tests.helpers.method_configs import method_cfg as _method_cfg


@pytest.mark.parametrize("method, sections, message", [
    ("dino", {"multicrop": {"global_crops": 1}},
     "cfg: multicrop.global_crops must be >= 2 for dino (the teacher's views)"),
    ("ibot", {"multicrop": {"blur_p": [1.0, 0.1]}},
     "cfg: multicrop.blur_p needs 3 values (global crop 1, global crop 2, local crops), got [1.0, 0.1]"),
    ("dino", {"multicrop": {"photometric": False}}, "cfg: dino needs multicrop.photometric = true (its augmentations)"),
    ("mae", {"mae": {"decoder_dim": 30, "decoder_heads": 4}},
     "cfg: mae.decoder_dim 30 is not a multiple of mae.decoder_heads 4"),
    ("mae", {"mae": {"mask_ratio": 1.0}}, "cfg: mae.mask_ratio must be a finite number in (0, 1), got 1.0"),
    ("dino", {"multicrop": {"local_crops": -1}},
     "cfg: multicrop.local_crops must be a finite number in [0, 64], got -1"),
    ("ibot", {"ibot": {"pred_ratio": [0.6], "pred_ratio_var": [0.5]}},
     "cfg: each ibot.pred_ratio r needs 0 <= var <= r and r + var < 1"),
])
def test_method_config_errors(method, sections, message):
    with pytest.raises(SlotMIMError) as info:
        _method_cfg(method, **sections)
    assert str(info.value) == message


# ------------------------------------------------------------------------------- adding a method: its own files only

TOY_METHOD = '''"""A throwaway method, added without editing slotmim/config.py: its config side and its class, in
one module of its own (a real one splits them: slotmim/method_config/toy.py, torch-free, and
slotmim/methods/toy.py)."""
from dataclasses import dataclass

import torch

from slotmim.errors import SlotMIMError
from slotmim.method_config import METHOD_CHECKS, UNIT, register_section
from slotmim.methods.base import METHODS, Method
from slotmim_core.tomlcfg import Range, ranged


@dataclass(slots=True)
class ToyConfig:
    """The toy method's settings."""

    x: int = ranged(3, Range(1, 100))
    span: tuple[float, float] = ranged((0.2, 0.6), UNIT, pair=True)
    mode: str = "a"


register_section("toy", ToyConfig)


@METHOD_CHECKS.register("toy")
def check_toy(cfg, where):
    if cfg.toy.mode not in ("a", "b"):
        raise SlotMIMError(f"{where}: toy.mode must be 'a' or 'b', got {cfg.toy.mode!r}")


@METHODS.register("toy", description="a throwaway method")
class Toy(Method):
    name = "toy"

    def __init__(self, cfg):
        super().__init__(cfg)
        self.student, self.teacher = torch.nn.Linear(cfg.toy.x, 1), None
'''

# slotmim-train's own entry point with the toy module loaded; the training call itself stubbed (it records the
# config, the parameter count of the method the registry builds from it, and the method's class)
DRIVER = '''import contextlib, io, json, sys
import toy_method  # noqa: F401  (registers the toy's section, check and class)
import slotmim.train
from slotmim import cli
from slotmim.config import Config
from slotmim.methods import method_class, parameter_count

seen = []


def fake_train(cfg, catalog, out, **kwargs):
    seen.append({"config": cfg.to_dict(), "parameters": parameter_count(cfg),
                 "class": method_class(cfg.method).__name__})
    return {"step": 1, "loss": 0.0}


slotmim.train.train = fake_train
catalog, preset, out, cases = sys.argv[1:]
runs = []
for sets in json.loads(cases):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(["--catalog", catalog, "--preset", preset, "--out", out]
                        + [arg for s in sets for arg in ("--set", s)])
    runs.append({"code": code, "err": err.getvalue(), "seen": seen.pop() if code == 0 else None})
stored = {k: v for k, v in Config().to_dict().items() if k != "toy"}  # a config stored before [toy] existed
print(json.dumps({"runs": runs, "stored": Config.from_dict(stored, "checkpoint config").to_dict()}))
'''


def test_a_method_registered_from_its_own_module_gets_its_section_in_presets_and_set(tiny_catalog, tmp_path):
    """The claim of issue 20 ("adding a method touches the registry and its own files only"): a `toy` method,
    registered from a module of its own with its config dataclass, settings check and (min, max) pair, gets a
    `[toy]` preset table, `--set toy.x=...`, its ranges, pair and check run, and the registry builds it; nothing
    in slotmim/ is edited. In a process of its own, so the registries of this one stay as they are."""
    (tmp_path / "toy_method.py").write_text(TOY_METHOD)
    preset = tmp_path / "toy.toml"
    preset.write_text('description = "the toy method"\nbase = "cpu-smoke"\nmethod = "toy"\n\n'
                      '[toy]\nx = 4\nspan = [0.1, 0.5]\n')
    cases = [[], ["toy.x=9"], ["toy.x=0"], ["toy.span=[0.6, 0.2]"], ["toy.mode=c"], ["toy.y=1"], ["toy.x=1.5"],
             ["toy.x=7.0", "toy.mode=b"]]
    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(repo), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", DRIVER, str(tiny_catalog), str(preset), str(tmp_path / "run"),
                           json.dumps(cases)], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr
    *printed, last = proc.stdout.splitlines()  # slotmim-train's own lines, then the driver's
    result = json.loads(last)
    assert printed[0].startswith("slotmim-train: step 1 loss 0.0000 -> ")
    runs = dict(zip((" ".join(c) for c in cases), result["runs"]))

    plain = runs[""]
    assert plain["code"] == 0 and plain["err"] == ""
    config = plain["seen"]["config"]
    assert config["method"] == "toy" and config["toy"] == {"x": 4, "span": [0.1, 0.5], "mode": "a"}
    assert list(config)[-5:] == ["mae", "toy", "method", "preset", "description"]  # after the shipped sections
    assert plain["seen"]["class"] == "Toy" and plain["seen"]["parameters"] == 4 + 1  # Linear(4, 1)
    assert runs["toy.x=9"]["seen"]["config"]["toy"]["x"] == 9 and runs["toy.x=9"]["seen"]["parameters"] == 10
    assert runs["toy.x=7.0 toy.mode=b"]["seen"]["config"]["toy"] == {"x": 7, "span": [0.1, 0.5], "mode": "b"}
    errors = {
        "toy.x=0": "--set toy.x=0: toy.x must be a finite number in [1, 100], got 0",
        "toy.span=[0.6, 0.2]": "--set toy.span=[0.6, 0.2]: toy.span is a (min, max) pair, got (0.6, 0.2)",
        "toy.mode=c": "--set toy.mode=c: toy.mode must be 'a' or 'b', got 'c'",
        "toy.y=1": "--set toy.y=1: [toy]: unknown key 'y'; expected one of: mode, span, x",
        "toy.x=1.5": "--set toy.x=1.5: [toy]: x must be int, got 1.5",
    }
    for case, message in errors.items():
        assert (runs[case]["code"], runs[case]["err"]) == (2, f"slotmim-train: error: {message}\n"), case
    assert result["stored"]["toy"] == {"x": 3, "span": [0.2, 0.6], "mode": "a"}  # the section's defaults


def test_the_sections_of_a_written_config_keep_their_order():
    """`Config.to_dict` (what every checkpoint stores) holds the sections in the order it always has: the shared
    ones, then the methods' in registration order (`slotmim/method_config/__init__.py`'s imports)."""
    assert list(Config().to_dict()) == ["model", "loss", "mask", "views", "optim", "train", "slotmim", "multicrop",
                                        "head", "ibot", "mae", "method", "preset", "description"]
    assert METHOD_SECTIONS.names() == ["slotmim", "multicrop", "head", "ibot", "mae"]
    assert METHOD_SECTIONS.get("slotmim").moved_from == "loss" and METHOD_SECTIONS.get("slotmim").check is not None
    cfg = Config()
    assert cfg.mae is cfg.sections["mae"] and cfg.slotmim is cfg.sections["slotmim"]
    cfg.mae = MAEConfig(decoder_depth=2)  # a section replaced whole, as a field would be
    assert cfg.sections["mae"].decoder_depth == 2 and cfg.to_dict()["mae"]["decoder_depth"] == 2
    with pytest.raises(AttributeError):
        cfg.maee  # noqa: B018
    with pytest.raises(AttributeError):
        cfg.maee = MAEConfig()
    again = pickle.loads(pickle.dumps(cfg))
    assert again == cfg and copy.deepcopy(cfg).to_dict() == cfg.to_dict() and copy.deepcopy(cfg).mae is not cfg.mae


def test_patch_size_from_the_arch_name():
    """The one patch-size rule (the loader's mask grid and the config's ViT-grid checks both use it)."""
    assert arch_patch_size("vit_small_patch14_dinov2") == 14
    with pytest.raises(SlotMIMError) as info:
        arch_patch_size("deit_tiny")
    assert str(info.value) == "cannot tell the patch size of 'deit_tiny'; set model.patch_size in the preset"
