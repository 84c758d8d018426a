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

import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any


class RecipeError(Exception):
    pass


@dataclass(frozen=True)
class Component:
    source: str
    splits: tuple[str, ...] | None
    count: int | None  # None = all
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Recipe:
    name: str
    description: str
    type: str
    provenance: str
    components: tuple[Component, ...]
    data_subdir: str = ""
    dedup: dict[str, Any] = field(default_factory=dict)
    defaults: dict[str, Any] = field(default_factory=dict)  # build option defaults, e.g. shard_size_mb
    path: str = ""

    @property
    def size(self) -> int | None:
        """Nominal number of images, when every component has a count."""
        counts = [c.count for c in self.components]
        return None if any(c is None for c in counts) else sum(counts)

    @property
    def view_name(self) -> str:
        return view_name(self.name)


def view_name(name: str) -> str:
    """SQL view name of a catalog: `inet-241k` -> `inet_241k`, `inet-1.28m` -> `inet_1_28m`."""
    out = "".join(ch if ch.isalnum() else "_" for ch in name.lower())
    return f"_{out}" if out[:1].isdigit() else out


def parse(path: Path) -> Recipe:
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise RecipeError(f"recipe {path}: cannot be read as TOML ({exc})") from None
    try:
        comps = []
        for c in data["components"]:
            count = c.get("count", "all")
            if count != "all" and (not isinstance(count, int) or count <= 0):
                raise RecipeError(f"recipe {path}: component {c.get('source')!r} has count {count!r}; "
                                  "expected a positive integer or \"all\"")
            comps.append(Component(
                source=c["source"], splits=tuple(c["splits"]) if "splits" in c else None,
                count=None if count == "all" else count, options=dict(c.get("options", {}))))
        return Recipe(name=data["name"], description=data.get("description", ""),
                      type=data.get("type", ""), provenance=data.get("provenance", ""),
                      components=tuple(comps), data_subdir=data.get("data_subdir", ""),
                      dedup=dict(data.get("dedup", {})), defaults=dict(data.get("defaults", {})),
                      path=str(path))
    except KeyError as exc:
        raise RecipeError(f"recipe {path}: missing key {exc.args[0]!r}; see builders/recipes.py for the format") from None


def _recipe_files() -> list[Path]:
    files = [Path(str(p)) for p in resources.files("builders").joinpath("recipes").iterdir()
             if str(p).endswith(".toml")]
    for folder in filter(None, os.environ.get("SLOTMIM_RECIPES", "").split(os.pathsep)):
        files += sorted(Path(folder).glob("*.toml"))
    return files


def all_recipes() -> dict[str, Recipe]:
    out: dict[str, Recipe] = {}
    for path in sorted(_recipe_files()):
        recipe = parse(path)
        out[recipe.name] = recipe  # user folders come later and may override a shipped recipe
    return out


def get_recipe(name_or_path: str) -> Recipe:
    if name_or_path.endswith(".toml"):
        if not Path(name_or_path).is_file():
            raise RecipeError(f"recipe file {name_or_path} does not exist")
        return parse(Path(name_or_path))
    recipes = all_recipes()
    if name_or_path not in recipes:
        raise RecipeError(f"unknown recipe {name_or_path!r}; known: {', '.join(sorted(recipes))} "
                          "(or pass a path to a .toml recipe)")
    return recipes[name_or_path]
