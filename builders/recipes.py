"""Recipes are data: TOML files shipped in `builders/recipes/`, plus any `*.toml` in the folders of
$SLOTMIM_RECIPES (colon-separated) and any path ending in `.toml` given on the command line.

    name = "inet-241k"
    description = "..."
    type = "Object"                     # paper Table 1 "Type"
    provenance = "where the numbers come from"
    data_subdir = ""                    # optional: read sources under <data-root>/<data_subdir>
    [defaults]                          # optional build-option defaults (flags override them)
    shard_size_mb = 1000
    [[components]]
    source = "imagenet"
    splits = ["train"]                  # optional, default: the source's default splits
    count = 241690                      # or "all"
    options = {}                        # optional, passed to the source reader
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from slotmim_core.catalogs import check_name
from slotmim_core.errors import UserError, require_file
from slotmim_core.tomlcfg import SKIP, ConfigError, check_dataclass, check_table, checked, dataclass_spec, load_toml

log = logging.getLogger(__name__)


class RecipeError(UserError):
    pass


UNION_VIEW = "catalogs"  # `builders query`'s view over every catalog: no build may have it as its own view


def view_name(name: str) -> str:
    """SQL view name of a catalog: `inet-241k` -> `inet_241k`, `inet-1.28m` -> `inet_1_28m`."""
    out = "".join(ch if ch.isalnum() else "_" for ch in name.lower())
    return f"_{out}" if out[:1].isdigit() else out


def _positive_count(value: Any) -> int | None:
    if value == "all":
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"count must be a positive integer or \"all\", got {value!r}")
    return value


_positive_count.expected = 'a positive integer or "all"'  # type: ignore[attr-defined]


def _shard_size(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"shard_size_mb must be a positive number of megabytes, got {value!r}")
    return float(value)


def _one_of(*choices: str):
    def check(value: Any) -> str:
        if value not in choices:
            raise ValueError(f"expected one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    check.expected = " or ".join(map(repr, choices))  # type: ignore[attr-defined]
    return check


def _safe_name(value: Any) -> str:
    return check_name(value, "recipe name")


def _relative_subdir(value: Any) -> str:
    if not isinstance(value, str):
        raise ValueError(f"data_subdir must be a string, got {value!r}")
    parts = Path(value).parts
    if Path(value).is_absolute() or ".." in parts:
        raise ValueError(f"data_subdir must be a folder inside the data root, got {value!r}")
    return value


@dataclass(frozen=True)
class Component:
    """One ``[[components]]`` table: a source, its splits and how many images to sample from it."""

    source: str
    splits: tuple[str, ...] | None = None  # None: the source's default splits
    count: int | None = checked(None, _positive_count)  # None = all
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class DedupTable:
    """The keys a recipe's ``[dedup]`` table may set, each checked as written here; a key left out takes the
    build's default (`builders.content.DedupConfig`), so none is given here."""

    same_file: bool | None = checked(None, bool)
    exact: str | None = checked(None, _one_of("off", "bytes", "pixels"))
    exact_within_source: bool | None = checked(None, bool)
    near_duplicates: str | None = checked(None, _one_of("off", "report", "remove"))
    near_max_distance: int | None = checked(None, int)


@dataclass(frozen=True)
class DefaultsTable:
    """The build options a recipe may default (command-line flags override them; the build's own defaults
    apply where a recipe gives none)."""

    shard_size_mb: float | None = checked(None, _shard_size)


@dataclass(frozen=True)
class Recipe:
    name: str = checked(spec=_safe_name)
    description: str = ""
    type: str = ""
    provenance: str = ""
    components: tuple[Component, ...] = checked((), [dict])  # each checked as a Component
    data_subdir: str = checked("", _relative_subdir)
    dedup: dict[str, Any] = checked(spec=dataclass_spec(DedupTable), default_factory=dict)  # the keys given
    defaults: dict[str, Any] = checked(spec=dataclass_spec(DefaultsTable), default_factory=dict)  # e.g. shard_size_mb
    path: str = checked("", SKIP)  # where it was read from

    @property
    def size(self) -> int | None:
        """Nominal number of images, when every component has a count."""
        counts = [c.count for c in self.components]
        return None if any(c is None for c in counts) else sum(counts)

    @property
    def view_name(self) -> str:
        return view_name(self.name)


def parse(path: Path) -> Recipe:
    """Read and check one recipe file strictly: unknown keys and wrong types are one line, naming the key
    (the strict loader's :class:`ConfigError`, passed through; the recipe's own rules are :class:`RecipeError`)."""
    data = check_table(load_toml(path), dataclass_spec(Recipe), f"recipe {path}:", required=("name", "components"))
    if not data["components"]:
        raise RecipeError(f"recipe {path}: components is empty; a recipe needs at least one [[components]]")
    comps = []
    for i, table in enumerate(data["components"], 1):
        c = check_dataclass(table, Component, f"recipe {path}: [[components]] #{i}")
        if "source" not in c:
            raise RecipeError(f"recipe {path}: [[components]] #{i}: missing key 'source'")
        comps.append(Component(**{**c, "options": dict(c.get("options", {}))}))
    return Recipe(name=data["name"], description=data.get("description", ""), type=data.get("type", ""),
                  provenance=data.get("provenance", ""), components=tuple(comps),
                  data_subdir=data.get("data_subdir", ""), dedup=dict(data.get("dedup", {})),
                  defaults=dict(data.get("defaults", {})), path=str(path))


def recipe_files() -> list[Path]:
    """Recipe files in priority order: the folders of $SLOTMIM_RECIPES in the order given, then the shipped ones.
    The first file that defines a name wins, so a user's recipe overrides a shipped one of the same name."""
    files: list[Path] = []
    for folder in filter(None, os.environ.get("SLOTMIM_RECIPES", "").split(os.pathsep)):
        files += sorted(Path(folder).glob("*.toml"))
    shipped = resources.files("builders").joinpath("recipes")
    files += sorted(Path(str(p)) for p in shipped.iterdir() if str(p).endswith(".toml"))
    return files


def scan_recipes() -> tuple[dict[str, Recipe], dict[Path, UserError]]:
    """Every readable recipe by name (first in priority order wins) and the files that failed to parse, each with
    its one-line error (:class:`RecipeError` or the strict loader's :class:`ConfigError`). A broken file breaks
    only a build that asks for it, not the others."""
    found: dict[str, Recipe] = {}
    broken: dict[Path, UserError] = {}
    for path in recipe_files():
        try:
            recipe = parse(path)
        except (RecipeError, ConfigError) as exc:
            broken[path] = exc
            continue
        found.setdefault(recipe.name, recipe)
    return found, broken


def all_recipes() -> dict[str, Recipe]:
    found, broken = scan_recipes()
    for path, exc in broken.items():
        log.warning("skipping a recipe that cannot be used: %s", exc)
    return found


def get_recipe(name_or_path: str) -> Recipe:
    if name_or_path.endswith(".toml"):
        require_file(name_or_path, "recipe file", "pass a recipe .toml file", RecipeError)
        return parse(Path(name_or_path))
    found, broken = scan_recipes()
    if name_or_path in found:
        return found[name_or_path]
    for path, exc in broken.items():  # the file that was probably meant: same stem
        if path.stem == name_or_path:
            raise exc
    note = f"; {len(broken)} recipe file(s) could not be read (first: {next(iter(broken))})" if broken else ""
    raise RecipeError(f"unknown recipe {name_or_path!r}; known: {', '.join(sorted(found))} "
                      f"(or pass a path to a .toml recipe){note}")
