"""`builders build` with the `kitchen` source: a tiny demo catalog (one task, two demos, 64 px), read back with
webdataset and queried with DuckDB (`builders query`); replays are checked against the stored actions."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

TASK = "light_on"
SIZE = 64
DEMOS = 2
HORIZON = 50

TINY_RECIPE = f"""
name = "kitchen-tiny"
description = "two light_on demos at {SIZE} px"
type = "Robot"
[[components]]
source = "kitchen"
count = "all"
[components.options]
demos_per_task = {DEMOS}
max_attempts = 10
width = {SIZE}
height = {SIZE}
tasks = [{{ name = "{TASK}" }}]
[defaults]
shard_size_mb = 0.2
"""


def build_tiny(out: Path, seed: int = 0, name: str = "kitchen-tiny") -> dict:
    from builders.build import BuildOptions, build

    out.mkdir(parents=True, exist_ok=True)
    recipe = out / "kitchen-tiny.toml"
    recipe.write_text(TINY_RECIPE)
    return build(BuildOptions(recipe=str(recipe), data_root=out / "no-such-data-root", out=out, workers=1,
                              seed=seed, name=name))


@pytest.fixture(scope="module")
def catalog_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitchen-demos")
    build_tiny(root)
    return root / "kitchen-tiny"


def test_demos_build_and_read_back(catalog_dir):
    import webdataset as wds

    info = json.loads((catalog_dir / "build.json").read_text())
    assert info["images"] == DEMOS * HORIZON and not info["rejects"]
    table = pq.read_table(catalog_dir / "catalog.parquet").to_pylist()
    metas = [json.loads(r["meta"]) for r in table]
    assert {m["task"] for m in metas} == {TASK} and {m["camera"] for m in metas} == {"right_cap2"}
    episodes: dict[int, dict[int, dict]] = {}
    for row, meta in zip(table, metas):
        assert row["id"] == f"kitchen/{TASK}/{meta['episode']:03d}/{meta['step']:03d}"
        assert row["width"] == row["height"] == SIZE
        assert len(meta["action"]) == 9 and all(-1 <= a <= 1 for a in meta["action"])
        assert len(meta["state"]) == 9 and len(meta["element"]) == 2 and len(meta["objects"]) == 15
        assert meta["demonstrator"] == "script" and isinstance(meta["gymnasium_success"], bool)
        episodes.setdefault(meta["episode"], {})[meta["step"]] = meta
    assert sorted(episodes) == list(range(DEMOS))
    for steps in episodes.values():
        assert sorted(steps) == list(range(HORIZON))
        flags = [steps[t]["success"] for t in range(HORIZON)]
        assert sum(flags) > 5, "only demos solved on more than 5 steps are kept"
        assert steps[0]["first_success_step"] == flags.index(True) and steps[0]["success_steps"] == sum(flags)
        assert steps[0]["gymnasium_success_steps"] == sum(steps[t]["gymnasium_success"] for t in range(HORIZON))
    shards = sorted(str(p) for p in (catalog_dir / "shards").glob("*.tar"))
    samples = list(wds.WebDataset(shards, shardshuffle=False).decode("pil"))
    assert len(samples) == len(table)
    assert samples[0]["jpg"].size == (SIZE, SIZE) and samples[0]["json"]["meta"]["task"] == TASK
    assert max(abs(a - b) for a, b in zip(samples[0]["json"]["meta"]["action"], metas[0]["action"])) == 0


def test_sql_over_actions_and_states(catalog_dir):
    from builders.query import run

    result = run("SELECT label, count(DISTINCT video_uid) AS demos, count(*) AS frames, "
                 "sum(CAST(json_extract(meta, '$.success') AS INT)) AS solved_frames, "
                 "max(len(CAST(json_extract(meta, '$.action') AS DOUBLE[]))) AS action_dims "
                 "FROM kitchen_tiny GROUP BY label", catalog_dir.parent).to_pylist()
    assert len(result) == 1
    row = result[0]
    assert row["label"] == TASK and row["demos"] == DEMOS and row["frames"] == DEMOS * HORIZON
    assert row["solved_frames"] > 5 * DEMOS and row["action_dims"] == 9


def test_demos_are_deterministic_by_seed(catalog_dir, tmp_path):
    again = build_tiny(tmp_path, seed=0, name="again")
    first = json.loads((catalog_dir / "build.json").read_text())
    assert [s["sha256"] for s in again["shards"]] == [s["sha256"] for s in first["shards"]]


def test_unknown_task_is_one_line_error(tmp_path):
    from builders.build import BuildError, BuildOptions, build

    recipe = tmp_path / "bad.toml"
    recipe.write_text(TINY_RECIPE.replace(f'name = "{TASK}"', 'name = "kettle"'))
    with pytest.raises(BuildError, match="unknown task 'kettle'"):
        build(BuildOptions(recipe=str(recipe), data_root=tmp_path / "none", out=tmp_path, workers=1, name="bad"))
    assert not (tmp_path / "bad").exists()


def test_bc_evaluation_and_robot_objectness_on_kitchen(catalog_dir, tmp_path):
    """`slotmim-eval manipulation --suite kitchen` on the tiny catalog: BC on its tokens, evaluation rollouts
    rendered by MuJoCo through Hu's camera, Hu's more-than-5-steps rule; then `robot-objectness` on its frames."""
    from typer.testing import CliRunner

    from evals.cli import app
    from evals.encoder import torch_threads
    from evals.results import read_records

    out, encoder = tmp_path / "runs", "timm:vit_tiny_patch16_224"
    with torch_threads(1):
        result = CliRunner().invoke(app, [
            "manipulation", "--preset", "cpu-smoke", "--suite", "kitchen", "--catalog", str(catalog_dir),
            "--tasks", TASK, "--demos-per-task", str(DEMOS), "--steps", "20", "--eval-every", "20",
            "--eval-episodes", "2", "--img-size", str(SIZE), "--workers", "1", "--cache-dir", str(tmp_path / "cache"),
            "--out", str(out), "--pretrain-dataset", "none", "--threads", "1"])
        assert result.exit_code == 0, result.output
        assert "more than 5 policy steps" in result.output
        files = sorted(out.rglob("seed*.json"))
        assert [f.parent.name for f in files] == [TASK]
        best = next(r for r in read_records(files[0]) if r["metric"] == "success_rate")
        assert best["suite"] == "kitchen" and best["task"] == TASK and best["success_rule"] == "more_than_5"
        assert best["action_repeat"] == 1 and 0.0 <= best["value"] <= 100.0
        details = json.loads(files[0].read_text())["details"]
        assert [e["step"] for e in details["curve"]] == [20]
        assert details["expert_success"]["more_than_5"] == 100.0  # the demos' expert on the evaluation episodes
        # gymnasium-robotics' rule is stored beside Hu's, for the expert and every evaluation
        assert details["expert_success"]["gymnasium:more_than_5"] == 100.0
        assert {"gymnasium:any", "gymnasium:more_than_5"} <= set(details["curve"][0]["by_rule"])

        masks = tmp_path / "robot.json"
        result = CliRunner().invoke(app, ["robot-objectness", "-e", encoder, "--catalog", str(catalog_dir),
                                          "--every", "25", "--demos-per-task", "1", "--img-size", str(SIZE),
                                          "--out", str(masks)])
        assert result.exit_code == 0, result.output
    records = read_records(masks)
    assert {(r["kind"], r["metric"], r["task"]) for r in records} >= {
        ("robot-objectness", "jaccard", "kitchen-demos"), ("robot-objectness", "jaccard", TASK)}
    assert all(0.0 <= r["value"] <= 100.0 for r in records if r["metric"] == "jaccard")


def test_state_oracle_on_kitchen(catalog_dir, tmp_path):
    """`--input state`: BC on the demos' low-dim states (replayed physics-only from the catalog), evaluated in
    physics-only workers; its results are their own row (encoder "state", input=state)."""
    from typer.testing import CliRunner

    from evals.cli import app
    from evals.manipulation.demos import read_demos
    from evals.manipulation.state import demo_states
    from evals.results import read_records

    demos = read_demos(catalog_dir)[TASK]
    states, diverged = demo_states(demos)
    assert states.shape == (DEMOS * HORIZON, 24) and diverged == 0  # the replays reproduce the catalog's flags
    table = pq.read_table(catalog_dir / "catalog.parquet").to_pylist()
    first = next(json.loads(r["meta"]) for r in table if json.loads(r["meta"])["step"] == 3)
    row = int(next(i for i, (e, t) in enumerate(zip(demos.episodes, demos.steps)) if e == first["episode"]
                   and t == 3))
    assert abs(states[row][:9] - first["state"]).max() < 1e-5 and abs(states[row][9:] - first["objects"]).max() < 1e-5

    out = tmp_path / "runs"
    result = CliRunner().invoke(app, [
        "manipulation", "--preset", "cpu-smoke", "--suite", "kitchen", "--catalog", str(catalog_dir), "--input",
        "state", "--tasks", TASK, "--demos-per-task", str(DEMOS), "--steps", "300", "--eval-every", "150",
        "--eval-episodes", "2", "--workers", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "state oracle: mean success over 1 task(s) of kitchen" in result.output
    files = sorted((out / "state").rglob("seed*.json"))
    assert [f.parent.name for f in files] == [TASK]
    best = next(r for r in read_records(files[0]) if r["metric"] == "success_rate")
    assert best["encoder"] == "state" and best["method"] == "state-oracle" and best["input"] == "state"
    assert 0.0 <= best["value"] <= 100.0
    curve = json.loads(files[0].read_text())["details"]["curve"]
    assert [e["step"] for e in curve] == [150, 300] and "gymnasium:more_than_5" in curve[0]["by_rule"]


def test_kitchen_task_options_are_checked():
    from builders.records import LayoutError
    from builders.sources.kitchen import _config

    with pytest.raises(LayoutError, match="lists no tasks"):
        _config({})
    with pytest.raises(LayoutError, match=r"task entry 'micro_open' needs a name"):
        _config({"tasks": ["micro_open"]})
    with pytest.raises(LayoutError, match="has horizon 281; expected 1..280"):
        _config({"tasks": [{"name": "micro_open", "horizon": 281}]})
    tasks, demos, attempts, seed, _ = _config({"tasks": [{"name": "micro_open", "horizon": 50}], "seed": 3})
    assert [(t.name, t.horizon) for t in tasks] == [("micro_open", 50)] and (demos, attempts, seed) == (25, 100, 3)


def test_kitchen_expert_failure_and_a_replay_that_diverges(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source

    with pytest.raises(LayoutError, match="the light_on demonstrator succeeded in only 0 of 1 episodes, 1 are needed"):
        list(get_source("kitchen", {"tasks": [{"name": "light_on", "horizon": 1}], "demos_per_task": 1,
                                    "max_attempts": 1}).records(tmp_path, ["train"]))
    opts = {"tasks": [{"name": "light_on", "horizon": 50}], "demos_per_task": 1, "max_attempts": 3,
            "width": 32, "height": 32, "resize": 32, "shadows": False, "reflections": False, "multisamples": 0}
    src = get_source("kitchen", opts)
    recs = list(src.records(tmp_path, ["train"]))
    picked = [recs[0], recs[2], recs[3]]
    picked[1].meta["action"] = [0.0] * len(picked[1].meta["action"])
    got = list(src.load(tmp_path, picked))
    assert [(r.frame_index, getattr(p, "reason", "image")) for r, p in got] == [
        (0, "image"), (2, "replay diverged"), (3, "replay diverged")]
    assert "!= recorded [0.0" in got[1][1].detail


def test_a_planned_episode_is_replayed_by_its_actions_and_a_changed_flag_is_rejected(tmp_path, monkeypatch):
    """The left door's planner episode (4 steps: the reach only, no sampling) is replayed from its recorded
    actions, frames 1 and 3 rendered; in a copy whose recorded success flag at frame 1 the replay does not give,
    that frame and the later ones are rejected."""
    from builders.records import Record, Reject
    from builders.sources import get_source
    from slotmim_core.robots.kitchen import TASKS as KITCHEN_TASKS
    from slotmim_core.robots.kitchen import KitchenEnv, demonstrate
    from slotmim_core.robots.rendering import RenderSettings

    monkeypatch.setenv("SLOTMIM_CACHE", str(tmp_path / "cache"))  # load()'s episode cache: not ~/.cache
    task, seed, horizon = "ldoor_open", 11, 4
    with KitchenEnv(task) as env:
        episode = demonstrate(env, seed, horizon)
    assert episode.demonstrator == "planner"
    meta = {"task": task, "camera": KITCHEN_TASKS[task].camera, "render": RenderSettings(32, 32).to_dict(),
            "demonstrator": "planner", "episode_seed": seed, "horizon": horizon}

    def record(uid: str, t: int, flip: bool = False) -> Record:
        return Record(id=f"{uid}/{t:03d}", source="kitchen", source_split="train", source_path=uid, video_uid=uid,
                      frame_index=t, meta={**meta, "action": [round(float(a), 6) for a in episode.actions[t]],
                                           "success": bool(episode.success[t]) != flip})

    kept, changed = f"kitchen/{task}/000", f"kitchen/{task}/001"
    records = [record(kept, 1), record(kept, 3), record(changed, 1, flip=True), record(changed, 3)]
    got = list(get_source("kitchen", {"tasks": [{"name": task}]}).load(tmp_path, records))  # one environment
    assert [r.id for r, _ in got] == [r.id for r in records]
    assert all(not isinstance(frame, Reject) and frame.size == (32, 32) for _, frame in got[:2])
    assert [(v.reason, v.detail) for _, v in got[2:]] == [("replay diverged", f"{changed}/001: replayed success "
                                                           f"{bool(episode.success[1])} != recorded "
                                                           f"{not episode.success[1]}")] * 2


def test_the_documented_episode_cache_option_is_accepted():
    from builders.sources import get_source

    get_source("kitchen", {"tasks": [{"name": TASK}], "episode_cache": False}).check_options()
