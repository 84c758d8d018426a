"""slotmim_core.tomlcfg: the strict TOML loader (tables that name file, table and key; base chains) and its spec
language."""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Any, Literal

import pytest

from slotmim_core import tomlcfg
from slotmim_core.errors import UserError
from slotmim_core.tomlcfg import ConfigError, check_dataclass, check_table, check_value, dataclass_spec, load_chain


def test_strict_tables_name_file_table_and_key(tmp_path):
    spec = {"count": (int, "all"), "splits": [str], "shard_size_mb": float, "name": str, "flag": bool}
    where = "recipe r.toml [[components]] #1"
    assert tomlcfg.check_table({"count": 3, "splits": ["train"], "shard_size_mb": 2}, spec, where) == \
        {"count": 3, "splits": ["train"], "shard_size_mb": 2.0}
    cases = {
        "cuont": (10, r"unknown key 'cuont' \(did you mean 'count'\?\)"),
        "count": (True, "count must be an integer or 'all', got True"),
        "splits": ("train", "splits must be a list of strings, got 'train'"),
        "shard_size_mb": (float("nan"), "must be a finite number"),
        "name": (5, "name must be a string, got 5"),
        "flag": (1, "flag must be true or false"),
    }
    for key, (value, message) in cases.items():
        with pytest.raises(tomlcfg.ConfigError, match=message) as info:
            tomlcfg.check_table({key: value}, spec, where)
        assert str(info.value).startswith(where) and "\n" not in str(info.value)
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(tomlcfg.ConfigError, match=r"bad.toml: not valid TOML"):
        tomlcfg.load_toml(bad)
    bad.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(tomlcfg.ConfigError, match="not UTF-8"):
        tomlcfg.load_toml(bad)


def test_base_chains(tmp_path):
    (tmp_path / "a.toml").write_text('x = 1\n')
    (tmp_path / "b.toml").write_text('base = "a"\nx = 2\n')
    (tmp_path / "c.toml").write_text('base = "d"\n')
    (tmp_path / "d.toml").write_text('base = "c"\n')

    def find(name):
        path = tmp_path / f"{name}.toml"
        if not path.is_file():
            raise tomlcfg.ConfigError(f"unknown preset {name!r}")
        return path

    chain = tomlcfg.load_chain("b", find)
    assert [p.name for p, _ in chain] == ["a.toml", "b.toml"] and [t for _, t in chain] == [{"x": 1}, {"x": 2}]
    with pytest.raises(tomlcfg.ConfigError, match="circular 'base' chain c -> d -> c"):
        tomlcfg.load_chain("c", find)


W = "test.toml [t] k"


def _even(value):
    if not isinstance(value, int) or value % 2:
        raise ValueError(f"{value!r} is not even")
    return value


_even.expected = "an even integer"


def _positive(value):  # a callable spec without an `expected` description
    if value <= 0:
        raise ValueError("not positive")
    return value


@pytest.mark.parametrize("value, spec, message", [
    (5, ({"a": int}, str), f"{W} must be a table or a string, got 5"),
    ("x", (int, _even), f"{W} must be an integer or an even integer, got 'x'"),
    ("x", (bool, _positive), f"{W} must be true or false or a valid value, got 'x'"),
    ("3", float, f"{W} must be a number, got '3'"),
    (True, float, f"{W} must be a number, got True"),
    (3, type(None), f"{W} must be empty, got 3"),
    ("some", "all", f"{W} must be 'all', got 'some'"),
    ([1], {"a": int}, f"{W} must be a table, got [1]"),
    (3, _even, f"{W}: 3 is not even"),
])
def test_check_value_rejects_with_one_line(value, spec, message):
    with pytest.raises(ConfigError) as info:
        check_value(value, spec, W)
    assert str(info.value) == message


def test_check_value_accepts_and_converts():
    assert check_value(None, type(None), W) is None
    assert check_value("all", (int, "all"), W) == "all"
    assert check_value(4, (int, "all"), W) == 4
    assert check_value(2, float, W) == 2.0 and isinstance(check_value(2, float, W), float)
    assert check_value({"a": 1}, {"a": int}, W) == {"a": 1}
    assert check_value(8, _even, W) == 8


def test_check_table_required_key():
    spec = {"name": str, "count": int}
    table = {"name": "x", "count": 1}
    assert check_table(table, spec, "recipe r.toml", required=("name",)) == table
    with pytest.raises(ConfigError) as info:
        check_table({"count": 1}, spec, "recipe r.toml", required=("name",))
    assert str(info.value) == "recipe r.toml: missing key 'name'"


@dataclass
class _Hinted:
    maybe: int | None = None
    old_union: typing.Optional[str] = None
    pair: tuple[float, float] = (0.0, 1.0)
    many: tuple[int, ...] = ()
    optional_pair: tuple[int, int] | None = None
    mode: Literal["fast", "slow"] = "fast"
    anything: Any = None
    table: dict = field(default_factory=dict)
    names: list[str] = field(default_factory=list)
    untyped_list: list = field(default_factory=list)


def test_dataclass_spec_from_annotations():
    spec = dataclass_spec(_Hinted)
    assert spec["maybe"] == (int, type(None)) and spec["old_union"] == (str, type(None))
    assert spec["pair"] == [float] and spec["many"] == [int] and spec["optional_pair"] == ([int], type(None))
    assert spec["mode"] == ("fast", "slow") and spec["anything"] is tomlcfg._any
    assert spec["table"] is dict and spec["names"] == [str] and spec["untyped_list"] is list


def test_check_dataclass_turns_lists_into_tuples_for_tuple_fields():
    checked = check_dataclass({"pair": [1, 2.5], "optional_pair": [3, 4], "names": ["a"], "mode": "slow",
                               "anything": {"x": [1]}, "many": [7]}, _Hinted, "preset p:")
    assert checked == {"pair": (1.0, 2.5), "optional_pair": (3, 4), "names": ["a"], "mode": "slow",
                       "anything": {"x": [1]}, "many": (7,)}
    assert isinstance(checked["names"], list) and isinstance(checked["pair"], tuple)
    with pytest.raises(ConfigError) as info:
        check_dataclass({"mode": "medium"}, _Hinted, "preset p:")
    assert str(info.value) == "preset p: mode must be 'fast' or 'slow', got 'medium'"
    with pytest.raises(ConfigError) as info:
        check_dataclass({"anything": 1, "pair": [1, "x"]}, _Hinted, "preset p:")
    assert str(info.value) == "preset p: pair[1] must be a number, got 'x'"


def test_load_chain_base_must_be_a_name(tmp_path):
    (tmp_path / "a.toml").write_text("base = 3\nx = 1\n")
    with pytest.raises(ConfigError) as info:
        load_chain("a", lambda name: tmp_path / f"{name}.toml")
    assert str(info.value) == f"{tmp_path / 'a.toml'}: base must be the name of another preset (a string), got 3"


# ------------------------------------------------------------------- the typed setter (slotmim.config's sections)

class _Error(UserError):
    pass


@dataclass
class _Section:
    size: int = 8
    rate: float = 0.5
    flag: bool = True
    name: str = "a"
    span: tuple[float, float] = tomlcfg.ranged((0.1, 0.9), tomlcfg.Range(0, 1), pair=True)
    optional: int | None = None


@pytest.mark.parametrize("name, value, stored", [
    ("size", 7.0, 7),  # an integral float (a config written when the field was a float) -> int
    ("rate", 2, 2.0),  # an integer for a float field -> float
    ("span", [0.2, 0.3], (0.2, 0.3)),  # a TOML list for a tuple field -> tuple
    ("optional", [1, 2], (1, 2)),  # a None field given a list -> tuple
    ("optional", "x", "x"),  # a None field takes any value: its range or the owner's checks judge it
    ("flag", False, False),
    ("name", "b", "b"),
])
def test_set_field_coerces_as_the_config_files_need(name, value, stored):
    section = _Section()
    tomlcfg.set_field(section, name, value, "preset p: [s]")
    assert getattr(section, name) == stored and type(getattr(section, name)) is type(stored)


@pytest.mark.parametrize("name, value, message", [
    ("flag", 1, "preset p: [s]: flag must be true or false, got 1"),
    ("size", 7.5, "preset p: [s]: size must be int, got 7.5"),
    ("size", "7", "preset p: [s]: size must be int, got '7'"),
    ("rate", "fast", "preset p: [s]: rate must be float, got 'fast'"),
    ("name", 3, "preset p: [s]: name must be str, got 3"),
])
def test_set_field_wrong_types_are_one_line_of_the_callers_error(name, value, message):
    section = _Section()
    with pytest.raises(_Error) as info:
        tomlcfg.set_field(section, name, value, "preset p: [s]", error=_Error)
    assert str(info.value) == message and getattr(section, name) == getattr(_Section(), name)  # left as it was
    with pytest.raises(ConfigError, match=r"^preset p: \[s\]: unknown key 'sise' \(did you mean 'size'\?\)"):
        tomlcfg.set_field(section, "sise", 1, "preset p: [s]", error=_Error)  # unknown keys: the loader's own error


def test_fill_sets_a_table_in_order_and_routes_moved_keys():
    @dataclass
    class Moved:
        size: int = 1

    section, elsewhere = _Section(), Moved()
    assert tomlcfg.fill(section, {"rate": 1, "size": 3.0}, "t", moved={"size": elsewhere}) is section
    assert section.rate == 1.0 and section.size == 8 and elsewhere.size == 3
    with pytest.raises(ConfigError, match="t: flag must be true or false, got 'yes'"):
        tomlcfg.fill(section, {"name": "z", "flag": "yes", "rate": 9}, "t")
    assert section.name == "z" and section.rate == 1.0  # keys before the bad one are set, none after


def test_pairs_are_ordered_and_declared_next_to_the_field():
    section = _Section(span=(0.9, 0.1))
    tomlcfg.check_ranges(section, "cfg", "s.")  # each entry in range
    with pytest.raises(_Error) as info:
        tomlcfg.check_pairs(section, "cfg", "s.", error=_Error)
    assert str(info.value) == "cfg: s.span is a (min, max) pair, got (0.9, 0.1)"

    @dataclass
    class Outer:
        inner: _Section = field(default_factory=_Section)

    tomlcfg.check_pairs(Outer(), "cfg")
    with pytest.raises(ConfigError, match=r"^cfg: inner.span is a \(min, max\) pair, got \(0.5, 0.4\)$"):
        tomlcfg.check_pairs(Outer(_Section(span=(0.5, 0.4))), "cfg")
    with pytest.raises(TypeError, match="pair=True"):
        tomlcfg.ranged(0.5, tomlcfg.Range(0, 1), pair=True)
def test_load_toml_of_a_missing_file_a_folder_and_a_fifo(tmp_path):
    import os

    from tests.helpers import one_line_error

    load = tomlcfg.load_toml
    assert one_line_error(ConfigError, load, tmp_path / "nope.toml") == f"{tmp_path / 'nope.toml'}: no such file"
    assert one_line_error(ConfigError, load, tmp_path) == f"{tmp_path} is a folder, not a file; give a TOML file"
    os.mkfifo(tmp_path / "pipe.toml")  # never opened: the read would block
    assert one_line_error(ConfigError, tomlcfg.load_toml, tmp_path / "pipe.toml") == (
        f"{tmp_path / 'pipe.toml'} is a FIFO (named pipe), not a file; give a TOML file")


def test_ranged_wants_an_immutable_default_and_field_range_a_known_field():
    from slotmim_core.tomlcfg import Range, field_range, ranged

    with pytest.raises(TypeError, match="give a tuple"):
        ranged([1, 2], Range(0, None))

    @dataclass
    class Rates:
        lr: float = ranged(1e-3, Range(0, None, True))
        name: str = "x"

    assert field_range(Rates, "lr").contains(0.5) and field_range(Rates, "name") is None
    with pytest.raises(KeyError, match="momentum"):
        field_range(Rates(), "momentum")


def test_load_toml_of_a_file_whose_read_fails_is_one_line():
    """/proc/self/mem: a regular file (size 0) whose read fails with EIO at offset 0."""
    from tests.helpers import one_line_error

    assert one_line_error(ConfigError, tomlcfg.load_toml, "/proc/self/mem") == (
        "/proc/self/mem: cannot be read (Input/output error)")
