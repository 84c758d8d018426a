"""Presets of ``slotmim-eval manipulation``: TOML files ``evals/presets/manipulation-<name>.toml``.

A preset sets fields of :class:`evals.manipulation.train.ManipulationConfig`; ``base = "<name>"`` inherits from
another preset; CLI flags override the result. ``--preset`` also takes a path to a ``.toml`` file.
"""

from __future__ import annotations

import tomllib
from dataclasses import fields
from pathlib import Path

from evals.errors import EvalInputError
from evals.manipulation.train import ManipulationConfig

PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"
PREFIX = "manipulation-"


def list_presets() -> dict[str, str]:
    out = {}
    for path in sorted(PRESET_DIR.glob(f"{PREFIX}*.toml")):
        out[path.stem[len(PREFIX):]] = tomllib.loads(path.read_text()).get("description", "")
    return out


def _path(name: str) -> Path:
    if name.endswith(".toml"):
        path = Path(name)
        if not path.is_file():
            raise EvalInputError(f"preset file {path} does not exist")
        return path
    path = PRESET_DIR / f"{PREFIX}{name}.toml"
    if not path.is_file():
        raise EvalInputError(f"unknown manipulation preset {name!r}; known: {', '.join(list_presets())} "
                             "(or pass a .toml file)")
    return path


def _chain(name: str, seen: tuple[str, ...] = ()) -> list[dict]:
    if name in seen:
        raise EvalInputError(f"manipulation preset {name!r}: circular base chain {' -> '.join(seen + (name,))}")
    path = _path(name)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise EvalInputError(f"preset {path} is not valid TOML ({exc})") from None
    base = data.pop("base", None)
    return (_chain(base, seen + (name,)) if base else []) + [data]


def load_preset(name: str) -> ManipulationConfig:
    known = {f.name for f in fields(ManipulationConfig)}
    values: dict = {}
    for data in _chain(name):
        unknown = sorted(set(data) - known)
        if unknown:
            raise EvalInputError(f"manipulation preset {name!r}: unknown key {unknown[0]!r}; known keys: "
                                 f"{', '.join(sorted(known - {'preset'}))}")
        values.update(data)
    values["preset"] = Path(name).stem if name.endswith(".toml") else name
    config = ManipulationConfig(**values)
    try:
        config.validate()
    except ValueError as exc:
        raise EvalInputError(f"manipulation preset {name!r}: {exc}") from None
    return config
