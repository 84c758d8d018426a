"""Strict TOML for every configuration file (recipes, training presets, evaluation presets).

A typo must not change what runs: an unknown key or a value of the wrong type is a one-line
:class:`ConfigError` naming the file, the table and the key, with a "did you mean" suggestion. Types are
strict where TOML is loose for Python: ``true`` is not an integer, ``"train"`` is not a list, ``nan`` and
``inf`` are not numbers a config can mean.

    spec = {"name": str, "count": (int, "all"), "splits": [str], "options": dict}
    check_table(table, spec, where="recipe x.toml [[components]] #2")

A spec value is a type (``str``, ``int``, ``float`` accepts integers, ``bool``, ``dict``), a literal (``"all"``),
``[T]`` (a list of T), a nested spec dict (a sub-table checked the same way), a tuple of alternatives, or a
callable returning the checked value (raising ``ValueError`` with what was expected).

A dataclass filled key by key from TOML tables, file after file (training presets, their ``base`` chain, then
``--set``) goes through :func:`fill` / :func:`set_field`, typed by the value each field holds; its fields carry
their ranges and (min, max) pairs (:func:`ranged`, :func:`check_ranges`, :func:`check_pairs`).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import tomllib
import types
import typing
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from slotmim_core.errors import UserError, path_kind


class ConfigError(UserError):
    pass


def suggestion(name: str, known: Iterable[str]) -> str:
    """`` (did you mean 'count'?)`` or ``""``."""
    close = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def unknown_key(where: str, key: str, known: Iterable[str], kind: str = "key") -> ConfigError:
    known = sorted(known)
    return ConfigError(f"{where}: unknown {kind} {key!r}{suggestion(key, known)}; expected one of: {', '.join(known)}")


def load_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Parse a TOML file; unreadable files, bad UTF-8 and syntax errors are one-line :class:`ConfigError`."""
    kind = path_kind(path)
    if kind == "does not exist":
        raise ConfigError(f"{path}: no such file")
    if kind is not None:  # a FIFO would block the read, /dev/zero would never end it
        raise ConfigError(f"{path} {kind}; give a TOML file")
    try:
        text = Path(path).read_bytes().decode("utf-8")
        return loads(text, str(path))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); TOML files are UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror or exc})") from None


def loads(text: str, where: str) -> dict[str, Any]:
    """``tomllib.loads``, with nesting past Python's recursion limit (a 5,000-deep array) a one-line ConfigError."""
    try:
        return tomllib.loads(text)
    except RecursionError:
        raise ConfigError(f"{where}: nested too deeply to be a configuration (arrays or tables thousands of levels "
                          "deep)") from None


def _type_name(spec: Any) -> str:
    if isinstance(spec, type):
        return {str: "a string", int: "an integer", float: "a number", bool: "true or false",
                dict: "a table", list: "a list", type(None): "empty"}.get(spec, spec.__name__)
    if isinstance(spec, list):
        return f"a list of {_type_name(spec[0]).removeprefix('a ').removeprefix('an ')}s"
    if isinstance(spec, tuple):
        return " or ".join(_type_name(s) for s in spec)
    if isinstance(spec, dict):
        return "a table"
    if callable(spec):
        return getattr(spec, "expected", "a valid value")
    return repr(spec)


def check_value(value: Any, spec: Any, where: str) -> Any:
    """``value`` checked against ``spec`` (see the module docstring); returns it (floats from integers)."""
    if isinstance(spec, tuple):
        errors = []
        for alternative in spec:
            try:
                return check_value(value, alternative, where)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(f"{where} must be {_type_name(spec)}, got {value!r}")
    if isinstance(spec, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table, got {value!r}")
        return check_table(value, spec, where)
    if isinstance(spec, list):
        if not isinstance(value, list):
            raise ConfigError(f"{where} must be {_type_name(spec)}, got {value!r}")
        return [check_value(v, spec[0], f"{where}[{i}]") for i, v in enumerate(value)]
    if spec is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if spec is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if spec is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be a finite number, got {value!r}")
        return float(value)
    if spec is type(None):
        if value is not None:
            raise ConfigError(f"{where} must be empty, got {value!r}")
        return None
    if isinstance(spec, type):
        if not isinstance(value, spec):
            raise ConfigError(f"{where} must be {_type_name(spec)}, got {value!r}")
        return value
    if callable(spec):
        try:
            return spec(value)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
    if value != spec:
        raise ConfigError(f"{where} must be {spec!r}, got {value!r}")
    return value


def check_table(table: dict[str, Any], spec: dict[str, Any], where: str,
                required: Iterable[str] = ()) -> dict[str, Any]:
    """Check every key of ``table`` against ``spec``; returns a new dict of the checked values."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key not in spec:
            raise unknown_key(where, key, spec)
        out[key] = check_value(value, spec[key], f"{where} {key}")
    for key in required:
        if key not in table:
            raise ConfigError(f"{where}: missing key {key!r}")
    return out


# ------------------------------------------------------------------------------------- dataclasses

def _hint_spec(hint: Any) -> Any:
    """A spec from a type annotation: ``int | None`` -> ``(int, None)``, ``tuple[float, float]`` -> ``[float]``."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return tuple(_hint_spec(arg) for arg in typing.get_args(hint))
    if origin in (tuple, list):
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return [_hint_spec(args[0]) if args else object]
    if origin is typing.Literal:
        return tuple(typing.get_args(hint))
    if origin is dict or hint is dict:
        return dict
    if hint is Any or hint is object:
        return _any
    return hint


def _any(value: Any) -> Any:
    return value


_any.expected = "any value"  # type: ignore[attr-defined]


def checked(default: Any = dataclasses.MISSING, spec: Any = None, **kwargs: Any) -> Any:
    """A dataclass field whose TOML check sits next to it, where the annotation alone cannot say it (a validator,
    a table of its own): ``count: int | None = checked(None, positive_count)``. ``spec`` is any spec value (see the
    module docstring); ``spec=SKIP`` keeps the field out of the file (set by the program, never by a user)."""
    return dataclasses.field(default=default, metadata={"spec": spec}, **kwargs)


SKIP = object()  # `checked(..., spec=SKIP)`: a field no TOML file may set


def dataclass_spec(cls: type) -> dict[str, Any]:
    """The spec of a dataclass's fields: a field's own `checked` spec, else its annotation's."""
    hints = typing.get_type_hints(cls)
    spec = {}
    for f in dataclasses.fields(cls):
        own = f.metadata.get("spec")
        if f.init and own is not SKIP:
            spec[f.name] = own if own is not None else _hint_spec(hints[f.name])
    return spec


def check_dataclass(table: dict[str, Any], cls: type, where: str) -> dict[str, Any]:
    """``table`` checked against ``cls``'s fields; list values of tuple fields come back as tuples."""
    checked = check_table(table, dataclass_spec(cls), where)
    hints = typing.get_type_hints(cls)
    for key, value in checked.items():
        if isinstance(value, list) and tuple in (typing.get_origin(hints[key]),) + tuple(
                typing.get_origin(a) for a in typing.get_args(hints[key])):
            checked[key] = tuple(value)
    return checked


def set_field(obj: Any, name: str, value: Any, where: str, error: type[UserError] = ConfigError) -> None:
    """Set field ``name`` of dataclass ``obj`` from a TOML value, typed by the value the field holds now (its
    default, or what an earlier file set): a list becomes a tuple (for a tuple field, or a None one given a list),
    an integer becomes a float for a float field, an integral float (``7.0``) an int for an int field (configs
    written when the field was a float), booleans are strict. An unknown name is :func:`unknown_key`'s
    ConfigError; a wrong type is ``error``: ``{where}: {name} must be int, got 'x'``. A field holding None takes
    any value (its :func:`ranged` range or the owner's checks judge it afterwards)."""
    fields = {f.name for f in dataclasses.fields(obj)}
    if name not in fields:
        raise unknown_key(where, name, fields)
    current = getattr(obj, name)
    if isinstance(current, tuple) or (current is None and isinstance(value, list)):
        value = tuple(value)
    elif isinstance(current, bool):
        if not isinstance(value, bool):
            raise error(f"{where}: {name} must be true or false, got {value!r}")
    elif isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    elif isinstance(current, int) and isinstance(value, float) and value.is_integer():
        value = int(value)
    elif current is not None and value is not None and not isinstance(value, type(current)):
        raise error(f"{where}: {name} must be {type(current).__name__}, got {value!r}")
    setattr(obj, name, value)


def fill(obj: Any, table: dict[str, Any], where: str, error: type[UserError] = ConfigError,
         moved: dict[str, Any] | None = None) -> Any:
    """Every key of TOML ``table`` set on dataclass ``obj`` in the table's order (:func:`set_field`), or on
    ``moved[key]``, another dataclass that now holds a key which once sat in ``obj`` (its old spelling keeps
    loading). Returns ``obj``."""
    for name, value in table.items():
        set_field((moved or {}).get(name, obj), name, value, where, error)
    return obj


# ------------------------------------------------------------------------------------- base chains

def load_chain(name: str, find: Callable[[str], Path], key: str = "base") -> list[tuple[Path, dict[str, Any]]]:
    """``[(path, table), ...]`` from the root ancestor to ``name``, following ``key = "<parent name>"``; the key
    is removed from each table. ``find`` maps a name to its file (raising :class:`ConfigError` when unknown)."""
    chain: list[tuple[Path, dict[str, Any]]] = []
    seen: list[str] = []
    current: str | None = name
    while current is not None:
        if current in seen:
            raise ConfigError(f"{find(seen[0])}: circular {key!r} chain {' -> '.join(seen + [current])}")
        seen.append(current)
        path = find(current)
        table = load_toml(path)
        parent = table.pop(key, None)
        if parent is not None and not isinstance(parent, str):
            raise ConfigError(f"{path}: {key} must be the name of another preset (a string), got {parent!r}")
        chain.append((path, table))
        current = parent
    return chain[::-1]


# ------------------------------------------------------------------------------------- value ranges

@dataclasses.dataclass(frozen=True)
class Range:
    """Allowed values of a numeric field: ``low``/``high`` (None: unbounded on that side), each end open or
    closed. Non-finite numbers (nan, inf) and booleans never pass; a tuple value's entries each must."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def contains(self, value: Any) -> bool:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return not (self.high is not None and (value >= self.high if self.high_open else value > self.high))

    def describe(self) -> str:
        if self.high is None:
            return f"{'above' if self.low_open else 'at least'} {self.low}"
        return f"in {'(' if self.low_open else '['}{self.low}, {self.high}{')' if self.high_open else ']'}"

    def check(self, value: Any, name: str, where: str, error: type[UserError] = ConfigError) -> None:
        """Raise ``error`` (one line) unless ``value`` (or each entry of a tuple/list value) is inside;
        ``None`` means "not set" and passes."""
        if value is None:
            return
        for item in value if isinstance(value, (tuple, list)) else (value,):
            if not self.contains(item):
                raise error(f"{where}: {name} must be a finite number {self.describe()}, got {value!r}")


def ranged(default: Any, rule: Range, *, pair: bool = False, **kwargs: Any) -> Any:
    """A dataclass field whose range sits next to it: ``lr: float = ranged(1e-3, Range(0, None, True))``.
    ``pair=True``: the value is a ``(min, max)`` pair, ordered (:func:`check_pairs`)."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("ranged(): give a tuple (immutable) default")
    if pair and not (isinstance(default, tuple) and len(default) == 2):
        raise TypeError("ranged(pair=True): the default is a (min, max) tuple")
    metadata = {"range": rule, "pair": True} if pair else {"range": rule}
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def field_range(cls_or_obj: Any, name: str) -> Range | None:
    """The :class:`Range` declared on a dataclass field with :func:`ranged`, or None."""
    for f in dataclasses.fields(cls_or_obj):
        if f.name == name:
            return f.metadata.get("range")
    raise KeyError(name)


def check_ranges(obj: Any, where: str, prefix: str = "", error: type[UserError] = ConfigError) -> None:
    """Every :func:`ranged` field of dataclass ``obj`` inside its range; nested dataclass fields are walked
    with ``prefix.`` names (``model.depth``)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_ranges(value, where, f"{name}.", error)
        elif "range" in f.metadata:
            f.metadata["range"].check(value, name, where, error)


def check_pairs(obj: Any, where: str, prefix: str = "", error: type[UserError] = ConfigError) -> None:
    """Every ``ranged(..., pair=True)`` field of dataclass ``obj`` ordered (min <= max); nested dataclass fields
    are walked like :func:`check_ranges`. Run it after :func:`check_ranges` (the entries are numbers then)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_pairs(value, where, f"{name}.", error)
        elif f.metadata.get("pair"):
            low, high = value
            if low > high:
                raise error(f"{where}: {name} is a (min, max) pair, got ({low}, {high})")
