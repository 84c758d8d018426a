"""Presets of ``slotmim-eval manipulation``: TOML files ``evals/presets/manipulation-<name>.toml``.

A preset sets fields of :class:`evals.manipulation.train.ManipulationConfig`; ``base = "<name>"`` inherits from
another preset; CLI flags override the result. ``--preset`` also takes a path to a ``.toml`` file.
"""

from __future__ import annotations

from pathlib import Path

from evals.errors import EvalInputError
from evals.manipulation.train import ManipulationConfig
from slotmim_core.tomlcfg import check_dataclass, load_chain, load_toml

PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"
PREFIX = "manipulation-"


def list_presets() -> dict[str, str]:
    out = {}
    for path in sorted(PRESET_DIR.glob(f"{PREFIX}*.toml")):
        out[path.stem[len(PREFIX):]] = str(load_toml(path).get("description", ""))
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


def load_preset(name: str) -> ManipulationConfig:
    """The preset's values (strictly typed, ``base`` chain applied) as a validated config."""
    values: dict = {}
    for path, table in load_chain(name, _path):  # ConfigError (a UserError): one line, exit 2
        values.update(check_dataclass(table, ManipulationConfig, f"manipulation preset {path}:"))
    values["preset"] = Path(name).stem if name.endswith(".toml") else name
    config = ManipulationConfig(**values)
    try:
        config.validate()
    except EvalInputError as exc:  # the preset named in front
        raise EvalInputError(f"manipulation preset {name!r}: {exc}") from None
    return config
