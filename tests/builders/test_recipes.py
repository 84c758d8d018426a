"""builders.recipes: recipe checks and the broken-file error of a named recipe."""

from __future__ import annotations

from pathlib import Path

import pytest


def _recipe(tmp_path: Path, text: str, name: str = "r.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_recipe_rejects_non_string_subdir_and_empty_components(tmp_path):
    from builders.recipes import RecipeError, parse

    with pytest.raises(RecipeError, match="data_subdir must be a string, got 3"):
        parse(_recipe(tmp_path, 'name = "r"\ndata_subdir = 3\n[[components]]\nsource = "coco"\n'))
    with pytest.raises(RecipeError, match="components is empty"):
        parse(_recipe(tmp_path, 'name = "r"\ncomponents = []\n'))


def test_get_recipe_reraises_the_broken_file_of_that_name(tmp_path, monkeypatch):
    from builders import recipes

    good = recipes.parse(_recipe(tmp_path, 'name = "good"\n[[components]]\nsource = "coco"\n', "good.toml"))
    broken_exc = recipes.RecipeError("recipe bad.toml: broken")
    other_exc = recipes.RecipeError("recipe other.toml: broken")
    monkeypatch.setattr(recipes, "scan_recipes", lambda: ({"good": good},
                                                          {tmp_path / "other.toml": other_exc,
                                                           tmp_path / "bad.toml": broken_exc}))
    with pytest.raises(recipes.RecipeError) as got:
        recipes.get_recipe("bad")
    assert got.value is broken_exc
    with pytest.raises(recipes.RecipeError, match=r"unknown recipe 'nope'; known: good .*2 recipe file"):
        recipes.get_recipe("nope")
