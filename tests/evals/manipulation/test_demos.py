"""Reading and choosing robot demonstrations (evals.manipulation.demos), branch by branch: damaged or foreign
catalogs derived from the session's tiny Meta-World demo catalog (tests/test_metaworld.py, built once per
session), restricted recipes, suite selection and the catalog-per-suite lookup. Nothing is rendered here."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import slotmim_core.robots as robots
from evals.manipulation.demos import (
    ensure_demo_catalog,
    load_suite_demos,
    read_demos,
    restricted_recipe,
    selected_suites,
    tasks_by_suite,
)
from slotmim_core.errors import UserError
from tests.helpers import REPO
from tests.helpers.metaworld_demos import DEMOS, STEPS, TASK, tiny_demo_catalog


@pytest.fixture(scope="module")
def catalog_dir(tmp_path_factory) -> Path:
    return tiny_demo_catalog(tmp_path_factory)


def _message(fn, *args, **kwargs) -> str:
    with pytest.raises(UserError) as info:  # EvalInputError, or the core's catalog errors passed through
        fn(*args, **kwargs)
    assert "\n" not in str(info.value)
    return str(info.value)


def _variant(catalog_dir: Path, dest: Path, edit=None, build_json: bool = True) -> Path:
    """A copy of the catalog (shards linked) whose table went through ``edit``."""
    dest.mkdir(parents=True)
    (dest / "shards").symlink_to(catalog_dir / "shards")
    if build_json:
        shutil.copy(catalog_dir / "build.json", dest / "build.json")
    table = pq.read_table(catalog_dir / "catalog.parquet")
    pq.write_table(edit(table) if edit else table, dest / "catalog.parquet")
    return dest


def _with_meta(table: pa.Table, change) -> pa.Table:
    metas = [change(i, json.loads(m)) for i, m in enumerate(table.column("meta").to_pylist())]
    column = pa.array([None if m is None else json.dumps(m) for m in metas], table.schema.field("meta").type)
    return table.set_column(table.schema.get_field_index("meta"), "meta", column)


def test_demos_read_back(catalog_dir):
    demos = read_demos(catalog_dir)
    assert list(demos) == [TASK] and len(demos[TASK]) == DEMOS * STEPS and demos[TASK].num_episodes == DEMOS


def test_damaged_demo_catalogs(catalog_dir, tmp_path):
    parquet = lambda d: d / "catalog.parquet"  # noqa: E731
    no_build = _variant(catalog_dir, tmp_path / "a", build_json=False)
    assert _message(read_demos, no_build) == (
        f"catalog {no_build}: {no_build / 'build.json'} is missing, so it is not a finished build (an interrupted or "
        f"hand-made one); rerun `builders build RECIPE --out {no_build.parent}` to finish it")
    no_meta = _variant(catalog_dir, tmp_path / "b", lambda t: t.drop_columns(["meta"]))
    assert _message(read_demos, no_meta) == \
        f"catalog {parquet(no_meta)} lacks columns meta; rebuild it with `builders build`"
    nothing = _variant(catalog_dir, tmp_path / "c", lambda t: _with_meta(t, lambda i, m: None))
    assert _message(read_demos, nothing) == (
        f"catalog {parquet(nothing)} holds no robot demonstrations (metaworld, kitchen); build one with "
        "`builders build metaworld-demos` (or kitchen-demos) and pass its folder")
    assert _message(read_demos, catalog_dir, ["reach-v3"]) == \
        f"catalog {parquet(catalog_dir)} has no demos of reach-v3; it holds {TASK}"
    assert _message(read_demos, catalog_dir, None, DEMOS + 3) == (
        f"catalog {parquet(catalog_dir)} has {DEMOS} demos of {TASK}, {DEMOS + 3} were asked for; pass "
        f"--demos-per-task {DEMOS} or rebuild with more")
    mixed = _variant(catalog_dir, tmp_path / "d", lambda t: _with_meta(
        t, lambda i, m: {**m, "camera": "corner2"} if i == 7 else m))
    assert _message(read_demos, mixed) == (f"catalog {parquet(mixed)}: {TASK} frames were rendered with different "
                                           "cameras or render settings; rebuild the catalog")


def test_rows_that_are_not_demos_are_passed_over(catalog_dir, tmp_path):
    def strip(i, meta):
        if i == 0:
            return None  # a row of another source (no meta)
        if i == 1:
            return {**meta, "suite": "not-a-suite"}
        if i == 2:
            return {k: v for k, v in meta.items() if k != "action"}
        return meta

    mixed = _variant(catalog_dir, tmp_path / "m", lambda t: _with_meta(t, strip))
    demos = read_demos(mixed)[TASK]
    full = read_demos(catalog_dir)[TASK]
    first_rows = pq.read_table(catalog_dir / "catalog.parquet", columns=["id"]).column("id").to_pylist()[:3]
    assert len(demos) == len(full) - 3 and set(demos.ids) == set(full.ids) - set(first_rows)


# ------------------------------------------------------------------------------------- restricted recipes
def test_restricted_recipes(tmp_path):
    recipe = restricted_recipe("metaworld-demos", "mw-two", ["hammer-v3", "lever-pull-v3"], 3)  # a Recipe object
    options = recipe.components[0].options
    assert recipe.name == "mw-two" and [t["name"] for t in options["tasks"]] == ["hammer-v3", "lever-pull-v3"]
    assert options["demos_per_task"] == 3 and recipe.description.endswith("restricted to 2 task(s) x 3 demos")
    assert recipe.components[0].count is None and recipe.defaults and recipe.path.endswith("metaworld-demos.toml")
    everything = restricted_recipe("metaworld-demos", "mw-all", [], 100)
    assert len(everything.components[0].options["tasks"]) == 8
    assert everything.components[0].options["demos_per_task"] == 25  # never more than the recipe's
    assert _message(restricted_recipe, "metaworld-demos", "x", ["reach-v3"], 1).startswith(
        "recipe metaworld-demos has no task 'reach-v3'; its tasks: hammer-v3, door-open-v3")
    assert _message(restricted_recipe, "demo", "x", [], 1) == ("recipe demo has no single component with "
                                                               "options.tasks (a robot demo source); pass --catalog "
                                                               "of a built one")
    source = REPO / "builders" / "recipes" / "metaworld-demos.toml"
    plain = tmp_path / "plain.toml"
    plain.write_text(source.read_text().split("[defaults]")[0])
    restricted = restricted_recipe(str(plain), "mw-plain", ["hammer-v3"], 2)
    assert restricted.defaults == {} and restricted.type == "Robot"


# ------------------------------------------------------------------------------------- suites
def test_selected_suites(monkeypatch, caplog):
    assert selected_suites("metaworld") == ["metaworld"]
    assert _message(selected_suites, "robosuite") == "--suite 'robosuite': expected metaworld, kitchen or all"
    monkeypatch.setattr(robots, "available_suites", lambda: ["metaworld"])
    monkeypatch.setattr(robots, "why_unavailable", lambda name: f"no module for {name}")
    with caplog.at_level(logging.WARNING, logger="evals.manipulation.demos"):
        assert selected_suites("all") == ["metaworld"]
    assert [r.getMessage() for r in caplog.records] == \
        ["suite kitchen is not available here (no module for kitchen); evaluating metaworld"]
    assert _message(selected_suites, "kitchen") == "suite 'kitchen' is not available here (no module for kitchen)"
    monkeypatch.setattr(robots, "available_suites", lambda: [])
    assert _message(selected_suites, "all") == \
        "no robot suite is available here: metaworld: no module for metaworld; kitchen: no module for kitchen"


def test_tasks_by_suite():
    assert tasks_by_suite(["hammer-v3", "my-task"], ["metaworld"]) == {"metaworld": ["hammer-v3", "my-task"]}
    assert _message(tasks_by_suite, ["my-task"], ["metaworld", "kitchen"]) == \
        "no robot suite defines task 'my-task' (suites: metaworld, kitchen); pass --suite to name its suite"


# ------------------------------------------------------------------------------------- demo catalogs per suite
def test_load_suite_demos_from_catalogs(catalog_dir, tmp_path):
    assert _message(load_suite_demos, ["kitchen"], {}, 1, catalogs=[catalog_dir]) == \
        f"the catalog(s) {catalog_dir} hold no demos of the suite(s) kitchen"
    assert _message(load_suite_demos, ["kitchen"], {}, 1, catalogs=[catalog_dir, catalog_dir]) == \
        f"the catalog(s) {catalog_dir}, {catalog_dir} hold no demos of the suite(s) kitchen"
    both = load_suite_demos(["metaworld", "kitchen"], {}, 1, catalogs=[catalog_dir, catalog_dir])
    assert list(both) == [TASK] and both[TASK].num_episodes == 1


def test_load_suite_demos_by_catalog_name(catalog_dir, monkeypatch):
    monkeypatch.setenv("SLOTMIM_CATALOGS", str(catalog_dir.parent))
    assert _message(load_suite_demos, ["metaworld"], {}, 1, catalog_names={"kitchen": "k"}) == \
        "the preset names no demo catalog for suite 'metaworld' (demos_catalogs)"
    read_only = load_suite_demos(["metaworld"], {"metaworld": [TASK]}, 1,
                                 catalog_names={"metaworld": catalog_dir.name}, build=False)
    assert list(read_only) == [TASK] and read_only[TASK].num_episodes == 1
    # build=True with the catalog already there: reused as it is, nothing is built
    assert ensure_demo_catalog(catalog_dir, "metaworld-demos", [TASK], 1) == catalog_dir
    built = load_suite_demos(["metaworld"], {}, DEMOS, catalog_names={"metaworld": catalog_dir.name})
    assert built[TASK].num_episodes == DEMOS


def _relabelled(catalog_dir: Path, dest: Path, suite: str, tasks: list[str]) -> Path:
    """A finished copy of the catalog whose demos are, once per task, relabelled as that task of ``suite``."""
    def copy(task: str):
        return lambda t: _with_meta(t, lambda i, m: None if m is None else {**m, "suite": suite, "task": task})

    table = pq.read_table(catalog_dir / "catalog.parquet")
    return _variant(catalog_dir, dest, lambda t: pa.concat_tables([copy(task)(table) for task in tasks]))


def test_load_suite_demos_splits_tasks_over_catalogs(catalog_dir, tmp_path):
    """A suite's tasks may sit in several catalogs (e.g. a five-task Kitchen set built as two): each task is read
    from the first catalog holding it, in the order asked for; missing means in none of them."""
    first = _relabelled(catalog_dir, tmp_path / "a", "metaworld", ["hammer-v3", TASK])
    second = _relabelled(catalog_dir, tmp_path / "b", "metaworld", ["door-open-v3"])
    wanted = ["door-open-v3", TASK, "hammer-v3"]
    demos = load_suite_demos(["metaworld"], {"metaworld": wanted}, DEMOS, catalogs=[first, second], strict=True)
    assert list(demos) == wanted and {t: d.catalog.parent for t, d in demos.items()} == \
        {"door-open-v3": second, TASK: first, "hammer-v3": first}
    assert _message(load_suite_demos, ["metaworld"], {"metaworld": ["reach-v3", TASK]}, DEMOS,
                    catalogs=[first, second], strict=True) == \
        f"catalogs {first}, {second} have no demos of reach-v3; they hold hammer-v3, {TASK}, door-open-v3"


def test_suite_all_finds_thirteen_tasks_by_catalog_name(catalog_dir, tmp_path, monkeypatch):
    """`slotmim-eval manipulation --suite all` with the paper preset and no --catalog: both suites' catalogs are
    found by the preset's names under the catalogs root (a finished build is reused, a missing one built from the
    preset's recipe), and the recipes hold every task of both suites' tables: 8 + 5 = 13."""
    from builders.recipes import get_recipe
    from evals.manipulation.presets import load_preset

    config = load_preset("paper")
    suites = selected_suites(config.suite)
    assert suites == ["metaworld", "kitchen"] and config.tasks == {}
    for suite in suites:  # what a first use builds: the recipe's every task
        (component,) = get_recipe(config.demos_recipes[suite]).components
        assert [t["name"] for t in component.options["tasks"]] == list(robots.get_suite(suite).TASKS)
    root = tmp_path / "catalogs"
    for suite in suites:
        _relabelled(catalog_dir, root / config.demos_catalogs[suite], suite, list(robots.get_suite(suite).TASKS))
    monkeypatch.setenv("SLOTMIM_CATALOGS", str(root))
    demos = load_suite_demos(suites, config.tasks, DEMOS, catalog_names=config.demos_catalogs,
                             recipes=config.demos_recipes)
    kitchen = list(robots.get_suite("kitchen").TASKS)
    assert len(demos) == 13 and list(demos) == [*robots.get_suite("metaworld").TASKS, *kitchen]
    assert {d.suite for t, d in demos.items() if t in kitchen} == {"kitchen"}
