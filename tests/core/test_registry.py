"""The core's one registry mechanism and the ranges declared next to dataclass fields."""

from __future__ import annotations

import dataclasses

import pytest

from slotmim_core.errors import UserError
from slotmim_core.registry import Registry
from slotmim_core.tomlcfg import ConfigError, Range, check_ranges, field_range, ranged


class KindError(UserError):
    pass


def test_registry_keeps_order_descriptions_and_names_unknown_entries():
    reg: Registry[type] = Registry("widget", error=KindError)

    @reg.register("alpha", "the first")
    class Alpha:
        pass

    reg.add("beta", int, "the second")
    assert reg.names() == ["alpha", "beta"] and list(reg) == ["alpha", "beta"] and len(reg) == 2
    assert reg.get("alpha") is Alpha and reg.describe("beta") == "the second"
    assert "alpha" in reg and "gamma" not in reg
    with pytest.raises(KindError, match=r"unknown widget 'alpah' \(did you mean 'alpha'\?\); known: alpha, beta"):
        reg.get("alpah")
    with pytest.raises(KindError):
        reg.describe("gamma")
    with pytest.raises(ValueError, match="registered twice"):
        reg.add("alpha", str)
    reg.add("alpha", str, "again", replace=True)
    assert reg.get("alpha") is str and reg.names() == ["alpha", "beta"]


def test_lazy_entries_are_built_once_on_first_use():
    calls = []
    reg: Registry[str] = Registry("suite")
    reg.add("heavy", lambda: calls.append(1) or "built", "imports a simulator", lazy=True)
    assert calls == [] and "heavy" in reg
    assert reg.get("heavy") == "built" and reg.get("heavy") == "built"
    assert calls == [1] and dict(reg.items()) == {"heavy": "built"}


@dataclasses.dataclass
class Model:
    depth: int = ranged(12, Range(1, 64))
    drop: float = ranged(0.1, Range(0, 1, high_open=True))
    betas: tuple[float, float] = ranged((0.9, 0.999), Range(0, 1, high_open=True))
    name: str = "vit"
    width: int | None = ranged(None, Range(1, None))


@dataclasses.dataclass
class Config:
    model: Model = dataclasses.field(default_factory=Model)
    lr: float = ranged(1e-3, Range(0, None, low_open=True))


@pytest.mark.parametrize(("change", "message"), [
    ({"depth": 0}, r"model\.depth must be a finite number in \[1, 64\], got 0"),
    ({"drop": 1.0}, r"model\.drop must be a finite number in \[0, 1\), got 1\.0"),
    ({"betas": (0.9, float("nan"))}, r"model\.betas must be a finite number in \[0, 1\)"),
    ({"depth": True}, r"model\.depth .* got True"),
    ({"width": 0}, r"model\.width must be a finite number at least 1, got 0"),
])
def test_ranges_next_to_fields_are_checked_with_dotted_names(change, message):
    check_ranges(Config(), "preset p")  # the defaults pass; None means "not set"
    with pytest.raises(ConfigError, match=rf"^preset p: {message}"):
        check_ranges(Config(model=dataclasses.replace(Model(), **change)), "preset p")
    with pytest.raises(ConfigError, match=r"lr must be a finite number above 0, got 0"):
        check_ranges(Config(lr=0), "x")
    assert field_range(Model, "depth") == Range(1, 64) and field_range(Model, "name") is None


@pytest.mark.parametrize("name", ["", 3, None])
def test_registry_names_are_non_empty_strings(name):
    reg: Registry[int] = Registry("widget")
    with pytest.raises(TypeError, match=f"widget names are non-empty strings, got {name!r}"):
        reg.add(name, 1)
    assert len(reg) == 0
