"""builders.recipes: recipe checks and the broken-file error of a named recipe."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import run_cli


def _recipe(tmp_path: Path, text: str, name: str = "r.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_recipe_rejects_non_string_subdir_and_empty_components(tmp_path):
    from builders.recipes import RecipeError, parse
    from slotmim_core.tomlcfg import ConfigError

    with pytest.raises(ConfigError, match="data_subdir must be a string, got 3"):  # the strict loader's, as it is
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


def _named_recipe(folder: Path, name: str, body: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.toml"
    path.write_text(f'name = "{name}"\n{body}')
    return path


@pytest.mark.parametrize("body, message", [
    ('[[components]]\nsource = "imagenet"\ncuont = 10\n', "unknown key 'cuont' (did you mean 'count'?)"),
    ('[dedupe]\nexact = "bytes"\n[[components]]\nsource = "imagenet"\n',
     "unknown key 'dedupe' (did you mean 'dedup'?)"),
    ('[defaults]\nshard_size_mb = "big"\n[[components]]\nsource = "imagenet"\n', "shard_size_mb must be a positive"),
    ('[[components]]\nsource = "imagenet"\ncount = true\n', 'count: count must be a positive integer or "all"'),
    ('[[components]]\nsource = "imagenet"\nsplits = "train"\n', "splits must be a list of strings"),
    ('data_subdir = "../x"\n[[components]]\nsource = "imagenet"\n', "data_subdir must be a folder inside"),
])
def test_recipe_mistakes_are_one_line_errors(tmp_path, body, message):
    path = _named_recipe(tmp_path, "mine", body)
    proc = run_cli("build", str(path), "--data-root", str(tmp_path), "--out", str(tmp_path / "out"), check=False)
    assert proc.returncode == 2, proc.stderr
    err = " ".join(proc.stderr.split())
    assert message in err and str(path) in err
    assert "Traceback" not in proc.stderr and not (tmp_path / "out").exists()


def test_recipe_name_must_be_safe(tmp_path):
    path = tmp_path / "x.toml"
    path.write_text('name = "../victim"\n[[components]]\nsource = "imagenet"\n')
    proc = run_cli("build", str(path), "--data-root", str(tmp_path), "--out", str(tmp_path / "out"), check=False)
    assert proc.returncode == 2 and "recipe name '../victim' is not allowed" in " ".join(proc.stderr.split())
    assert not (tmp_path / "out").exists() and not (tmp_path / "victim").exists()


def test_user_recipes_win_and_a_broken_one_breaks_only_itself(tmp_path, sample_root):
    # 'zz' sorts after the shipped folder's path on purpose: the override must not depend on sort order
    user = tmp_path / "zz-recipes"
    _named_recipe(user, "demo", 'data_subdir = "sample"\n[[components]]\nsource = "imagenet"\nsplits = ["train"]\n'
                          'count = 5\n')
    (user / "broken.toml").write_text("name = \n")
    env = {"SLOTMIM_RECIPES": str(user)}
    out = tmp_path / "out"
    run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--workers", "1",
            "--no-check-leakage", env={**env, "SLOTMIM_DATA": None})
    rows = run_cli("query", "SELECT count(*) AS n FROM demo", "--out", str(out), "--format", "csv").stdout
    assert rows.split() == ["n", "5"]  # the user's demo (5 images), not the shipped one
    proc = run_cli("build", "broken", "--data-root", str(sample_root), "--out", str(out), env=env, check=False)
    assert proc.returncode == 2 and "broken.toml: not valid TOML" in " ".join(proc.stderr.split())
    listing = run_cli("list", env=env)
    assert "inet-241k" in listing.stdout  # the other recipes are still listed
