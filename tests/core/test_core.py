"""The shared layer (slotmim_data): one catalog rule, strict TOML, atomic writes, extras, and recipes read
through them (unknown keys, wrong types, broken user recipes, override order)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from slotmim_data import atomic, catalogs, tomlcfg
from slotmim_data.errors import UserError
from slotmim_data.extras import MissingExtra, require
from tests.helpers import run_cli

# ------------------------------------------------------------------------------------------ catalogs

def test_one_catalog_rule_for_every_command(demo_build, tmp_path, monkeypatch):
    folder, root = demo_build, demo_build.parent
    parquet = folder / "catalog.parquet"
    assert catalogs.resolve_catalog(folder) == folder
    assert catalogs.resolve_catalog(parquet) == folder
    assert catalogs.resolve_catalog("demo", root=root) == folder
    monkeypatch.setenv("SLOTMIM_CATALOGS", str(root))
    assert catalogs.resolve_catalog("demo") == folder
    assert catalogs.catalog_file("demo") == parquet
    with pytest.raises(catalogs.CatalogNotFound, match=r"catalog nope not found.*builders build nope"):
        catalogs.resolve_catalog("nope")
    with pytest.raises(catalogs.CatalogNotFound, match="has no catalog.parquet"):
        catalogs.resolve_catalog(tmp_path)
    # a name never escapes the root: "../demo" is a path (relative to the cwd), not a name
    monkeypatch.chdir(tmp_path)
    with pytest.raises(catalogs.CatalogNotFound, match="check the path"):
        catalogs.resolve_catalog("../nowhere/demo")
    # the same name works in all three CLIs (slotmim-eval kbar used to need a folder path)
    from evals.catalogs import read_catalog
    from slotmim.data import open_catalog

    assert read_catalog("demo").path == parquet
    assert open_catalog("demo").path == parquet


def test_build_names_are_checked():
    for good in ("demo", "inet-241k", "inet-1.28m", "a_b", "0x"):
        assert catalogs.check_name(good) == good
    for bad in ("", ".", "..", "../victim/rt", "/abs/path", "Demo", "-rf", "a b", "z' AS catalog", 5, "a/b"):
        with pytest.raises(catalogs.BadName):
            catalogs.check_name(bad)
    with pytest.raises(catalogs.BadName):
        catalogs.inside("/tmp", "../x")


# ------------------------------------------------------------------------------------------ atomic

def test_atomic_write_leaves_old_or_new_never_partial(tmp_path):
    target = tmp_path / "plan.json"
    atomic.write_json_atomic(target, {"a": 1})
    assert target.read_text() == '{\n  "a": 1\n}\n'

    class Boom(Exception):
        pass

    with pytest.raises(Boom):
        with atomic.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise Boom
    assert target.read_text() == '{\n  "a": 1\n}\n'  # old content kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.json"]  # temp removed
    with pytest.raises(ValueError):
        atomic.write_json_atomic(target, {"x": float("nan")})  # NaN is not JSON
    assert target.read_text() == '{\n  "a": 1\n}\n'


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_atomic_files_follow_the_umask_like_open(tmp_path, umask):
    """Issue 24 item 11: files landed by atomic_path get 0o666 & ~umask, also when the writer made its temporary
    0o600 (safetensors' save_file does), so collaborators can read checkpoints and exports."""
    previous = os.umask(umask)
    try:
        assert atomic.current_umask() == umask
        plain = tmp_path / "plain.txt"
        with open(plain, "w") as f:
            f.write("x")
        written = atomic.write_atomic(tmp_path / "a.json", "{}")
        with atomic.atomic_path(tmp_path / "w.safetensors") as tmp:
            save_file({"a": torch.zeros(1)}, str(tmp))
            assert os.stat(tmp).st_mode & 0o777 == 0o600  # what the writer itself makes
    finally:
        os.umask(previous)
    want = 0o666 & ~umask
    assert os.stat(plain).st_mode & 0o777 == want
    assert os.stat(written).st_mode & 0o777 == want
    assert os.stat(tmp_path / "w.safetensors").st_mode & 0o777 == want


def test_stale_temps_of_dead_processes_are_swept(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".last.pt.tmp-{dead_pid}"
    live = tmp_path / f".last.pt.tmp-{os.getpid()}"
    other = tmp_path / "keep.txt"
    for p in (stale, live, other):
        p.write_text("x")
    assert atomic.sweep_stale_temps(tmp_path) == [stale]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name])


# ------------------------------------------------------------------------------------------ toml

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


# ------------------------------------------------------------------------------------------ recipes

def _recipe(folder: Path, name: str, body: str) -> Path:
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
    path = _recipe(tmp_path, "mine", body)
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
    _recipe(user, "demo", 'data_subdir = "sample"\n[[components]]\nsource = "imagenet"\nsplits = ["train"]\n'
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


def test_missing_extra_is_one_line():
    with pytest.raises(MissingExtra, match=r"Ego4D needs the video extra .*pip install 'slotmim-data\[video\]'"):
        require("av_not_installed_here", "Ego4D", extra="video")
    assert issubclass(MissingExtra, UserError) and issubclass(MissingExtra, ImportError)
    assert require("json").dumps([]) == "[]"
