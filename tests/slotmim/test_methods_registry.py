"""The methods registry (`slotmim.methods.base.METHODS`, the core's `Registry`) and its config side
(`slotmim.method_config.METHOD_CHECKS`): the same names, no string loads, and the config layer importable
without any method code (the import-circle fix of issue 20)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from slotmim.config import Config, load_preset
from slotmim.errors import SlotMIMError
from slotmim.method_config import METHOD_CHECKS
from slotmim.methods import build_method, method_class, method_names
from slotmim.methods.base import METHODS, Method
from slotmim_core.registry import Registry


def test_every_registered_method_has_its_settings_check_and_nothing_else():
    assert isinstance(METHODS, Registry) and isinstance(METHOD_CHECKS, Registry)
    assert sorted(METHODS.names()) == sorted(METHOD_CHECKS.names()) == method_names() == \
        ["dino", "ibot", "mae", "slotmim"]
    for name, cls in METHODS.items():
        assert issubclass(cls, Method) and cls.name == name and method_class(name) is cls
        assert METHODS.describe(name)  # one line for `slotmim-train presets` and the docs


def test_the_config_layer_loads_no_method_code():
    """`slotmim.config` (and a preset through it) without importing `slotmim.methods`: the settings checks
    live beside the sections, so the config cannot close a circle with the methods."""
    code = ("import sys; from slotmim.config import load_preset; load_preset('ibot-cpu-smoke'); "
            "print(sorted(m for m in sys.modules if m.startswith('slotmim.methods')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_method_checks_run_from_the_config_and_unknown_methods_are_one_line():
    with pytest.raises(SlotMIMError) as info:
        Config.from_dict({"method": "mae", "multicrop": {"global_crops": 2}}, "cfg")
    assert str(info.value) == ("cfg: mae trains on one crop per image: set multicrop.global_crops = 1 and "
                               "multicrop.local_crops = 0")
    with pytest.raises(SlotMIMError) as info:
        Config.from_dict({"method": "simclr"}, "cfg")
    assert str(info.value) == "cfg: unknown method 'simclr'; expected one of dino, ibot, mae, slotmim"


def test_the_loop_state_of_a_method_goes_through_its_own_hooks():
    """SlotMIM's slot-list state is the method's (`train_state` / `load_train_state`); a method without
    such state adds no checkpoint entries."""
    cfg = load_preset("cpu-smoke")
    cfg.model.depth = 1
    slotmim = build_method(cfg)
    state = slotmim.train_state()
    assert state == {"slot_capacity": slotmim.slot_capacity, "slot_keys_max": 0.0, "slot_overflow_steps": 0}
    slotmim.load_train_state({"slot_capacity": 7, "slot_keys_max": 3.5, "slot_overflow_steps": 2})
    assert slotmim.train_state() == {"slot_capacity": 7, "slot_keys_max": 3.5, "slot_overflow_steps": 2}
    slotmim.load_train_state({})  # a checkpoint written before these entries existed: the defaults
    assert slotmim.train_state() == {"slot_capacity": 7, "slot_keys_max": 0.0, "slot_overflow_steps": 0}
    slotmim.log_step(9.0, at_log_step=False)
    assert slotmim.slot_keys_max == 9.0 and slotmim.slot_capacity == 7
    slotmim.log_step(0.0, at_log_step=True)  # adapted for the most keys since the last log step, then reset
    assert slotmim.slot_keys_max == 0.0 and slotmim.slot_capacity != 7
    dino_cfg = load_preset("dino-cpu-smoke")
    dino_cfg.model.depth, dino_cfg.head.out_dim = 1, 64
    dino = build_method(dino_cfg)
    assert dino.train_state() == {} and dino.redo_metric is None and dino.log_fields() == {}


# ------------------------------------------------------------------------------------- memory checks
def test_meminfo_entries_are_read_in_bytes_and_missing_or_odd_ones_are_none(tmp_path):
    from slotmim.methods import _meminfo_bytes

    info = tmp_path / "meminfo"
    info.write_text("MemTotal:       16384 kB\nMemAvailable:    8192 kB\nOdd:\n")
    assert _meminfo_bytes("MemAvailable", str(info)) == 8192 * 1024
    assert _meminfo_bytes("SwapTotal", str(info)) is None  # no such line
    assert _meminfo_bytes("Odd", str(info)) is None  # a line without its number
    assert _meminfo_bytes("MemAvailable", str(tmp_path / "none")) is None


def test_available_memory_of_a_device_without_a_probe_and_under_a_loose_address_space_limit():
    import resource

    from slotmim.methods import _meminfo_bytes, available_memory, check_fits

    assert available_memory("meta") == (None, "")
    check_fits(load_preset("cpu-smoke"), "test", 1e9, "meta")  # nothing known about the device: not refused
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (2**60, hard))  # far above what the machine has: the machine's figure
    try:
        have, what = available_memory("cpu")
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    assert what == "available on this machine" and have is not None
    assert abs(have - _meminfo_bytes("MemAvailable")) < 2**30


def test_the_base_method_defaults_and_what_a_method_must_implement():
    """A method that implements none of the required hooks says so at each; the optional ones have defaults."""

    class Bare(Method):
        pass

    bare = Bare(load_preset("cpu-smoke"))
    bare.teacher = None
    assert bare.redo_metric is None and bare.frozen_parameters() == [] and bare.export_heads() is None
    assert bare.redo_steps(1.5, 2, 40) == "2 step(s) before step 40 redone"
    assert (bare.log_fields(), bare.hidden_metrics(), bare.train_state()) == ({}, (), {})
    for call in (lambda: bare.inputs({}, "cpu"), lambda: bare.compute_losses(None, 0, None), bare.export_backbone):
        with pytest.raises(NotImplementedError):
            call()
