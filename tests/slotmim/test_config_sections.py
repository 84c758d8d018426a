"""SlotMIM's own `[slotmim]` section (its loss settings, once in the shared `[loss]`): old presets, `--set
loss.<key>` and checkpoints' stored configs of the old layout load to the same config (`MOVED_KEYS`, the one
place that maps them), and a config is written in the new layout."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from slotmim.config import MOVED_KEYS, PRESET_DIR, Config, LossConfig, list_presets, load_preset, parse_override
from slotmim.errors import SlotMIMError
from slotmim.method_config import SlotMIMConfig

SHARED = {"student_temp", "teacher_temp", "warmup_teacher_temp", "warmup_teacher_temp_epochs", "center_momentum"}


def old_layout(d: dict) -> dict:
    """A config dict as this project wrote it before [slotmim] existed: SlotMIM's keys inside [loss]."""
    d = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
    d["loss"].update(d.pop("slotmim"))
    return d


def test_the_sections_split_slotmim_settings_from_the_shared_ones():
    assert {f.name for f in dataclasses.fields(LossConfig)} == SHARED  # DINO and iBOT read these too
    assert set(MOVED_KEYS) == {f"loss.{f.name}" for f in dataclasses.fields(SlotMIMConfig)}
    d = Config().to_dict()
    assert set(d["slotmim"]) == {f.name for f in dataclasses.fields(SlotMIMConfig)} and set(d["loss"]) == SHARED


@pytest.mark.parametrize("name", ["cpu-smoke", "slotmim-vitb16-coco-plus-sinkhorn", "ablation-row2-mask-cross",
                                  "ibot-vitb16-coco-plus", "dino-cpu-smoke"])
def test_a_stored_config_of_the_old_layout_loads_to_the_same_config(name):
    cfg = load_preset(name)
    again = Config.from_dict(old_layout(cfg.to_dict()), "checkpoint config")
    assert again == cfg and again.to_dict() == cfg.to_dict()


def test_old_presets_and_old_set_keys_keep_working(tmp_path: Path):
    for name in list_presets():  # every shipped preset, rewritten in the old layout, loads the same
        text = (PRESET_DIR / f"{name}.toml").read_text()
        if "[slotmim]" not in text:
            continue
        old = tmp_path / f"{name}.toml"
        old.write_text(text.replace("[slotmim]", "[loss]"))  # a second [loss] table is a TOML error...
        try:
            cfg = load_preset(str(old))
        except Exception:  # ...so such a preset's SlotMIM keys move into its one [loss] table instead
            lines = text.split("\n")
            start = lines.index("[slotmim]")
            end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("[")), len(lines))
            moved, rest = lines[start + 1:end], lines[:start] + lines[end:]
            at = rest.index("[loss]") + 1
            old.write_text("\n".join(rest[:at] + moved + rest[at:]))
            cfg = load_preset(str(old))
        new = load_preset(name)
        assert dataclasses.replace(cfg, preset=name) == new, name
    cfg = Config()
    cfg.update(parse_override("loss.use_slot=false"), "--set")
    cfg.update(parse_override("loss.slot_capacity=8"), "--set")
    assert cfg.slotmim.use_slot is False and cfg.slotmim.slot_capacity == 8
    cfg.update(parse_override("slotmim.teacher_assign=sinkhorn"), "--set")
    assert cfg.slotmim.teacher_assign == "sinkhorn" and "teacher_assign" not in cfg.to_dict()["loss"]


def test_a_runs_digest_does_not_depend_on_the_layout_its_checkpoint_holds():
    """`config_digest` (evaluation records' run_config) of a new-layout config equals that of the same config
    in the old layout, so runs from before and after [slotmim] group together."""
    from slotmim.checkpoint import config_digest

    cfg = load_preset("cpu-smoke").to_dict()
    assert config_digest(cfg) == config_digest(old_layout(cfg))
    changed = load_preset("cpu-smoke")
    changed.slotmim.slot_temp = 0.3
    assert config_digest(changed.to_dict()) != config_digest(cfg)


def test_errors_of_a_moved_key_name_the_new_key():
    with pytest.raises(SlotMIMError) as info:
        Config().update(parse_override("loss.slot_temp=-1"), "--set")
    assert str(info.value) == "--set: slotmim.slot_temp must be a finite number above 0, got -1.0"
    with pytest.raises(SlotMIMError) as info:
        Config().update(parse_override("loss.teacher_assign=argmax"), "--set")
    assert str(info.value) == "--set: slotmim.teacher_assign must be 'center' or 'sinkhorn', got 'argmax'"


def test_a_shipped_preset_holds_no_moved_key_in_loss():
    import tomllib

    for path in sorted(PRESET_DIR.glob("*.toml")):
        loss = tomllib.loads(path.read_text()).get("loss", {})
        assert not {f"loss.{k}" for k in loss} & set(MOVED_KEYS), path.name
