"""The `metaworld` source: real MuJoCo renders (offscreen, on CPU), upright frames, masks, demo builds.

Frames are small (64-96 px) to keep CI short; the 224 px default changes nothing but the pixel count.
`tiny_demo_catalog` (tests/helpers/metaworld_demos.py) is shared with the manipulation tests (built once per session).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from slotmim_core.robots import episode_seed
from slotmim_core.robots.metaworld import MetaWorldEnv, RenderSettings, expert_policy, run_expert
from slotmim_core.robots.metaworld import env as mw_env
from slotmim_core.robots.metaworld.env import MetaWorldError
from slotmim_core.robots.rendering import needs_flip
from tests.helpers import one_line_error as _message
from tests.helpers.metaworld_demos import (
    ACTION_REPEAT,
    DEMOS,
    HORIZON,
    SIZE,
    STEPS,
    TASK,
    TINY_RECIPE,
    build_tiny,
    tiny_demo_catalog,
)


@pytest.fixture(scope="module")
def catalog_dir(tmp_path_factory) -> Path:
    return tiny_demo_catalog(tmp_path_factory)


# ------------------------------------------------------------------------------------------ rendering

def project(env: MetaWorldEnv, point: np.ndarray) -> tuple[float, float]:
    """(row, col) of a world point in the final (upright) image, from the camera's pose and field of view."""
    import mujoco

    cam = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, env.camera)
    rotation = env.data.cam_xmat[cam].reshape(3, 3)
    local = rotation.T @ (point - env.data.cam_xpos[cam])  # camera frame: x right, y up, -z forward
    height, width = env.render_settings.height, env.render_settings.width
    focal = 0.5 * height / np.tan(np.deg2rad(env.model.cam_fovy[cam]) / 2)
    col = width / 2 + focal * local[0] / -local[2]
    row = height / 2 - focal * local[1] / -local[2]
    if env.flip:
        row, col = height - row, width - col
    return row, col


def test_rendered_episode_is_upright_and_changes():
    task = "hammer-v3"
    expert = expert_policy(task)
    with MetaWorldEnv(task, "corner3", RenderSettings(96, 96)) as env:
        assert env.flip, "Meta-World 3.x corner cameras render upside down; the fix must be on"
        obs = env.reset(episode_seed(0, "test", task, 0))
        frames = []
        for step in range(61):
            if step % 30 == 0:
                frames.append(env.render())
                mask = env.role_mask()
                hammer = env.data.body("hammerbody").xpos.copy()
                # World "up" points up in the image, and the hammer is where the camera model says it is.
                row, col = project(env, hammer)
                row_above, _ = project(env, hammer + np.array([0, 0, 0.2]))
                assert row_above < row - 5
                rows, cols = np.nonzero(mask == 1)
                assert rows.size > 10
                assert abs(rows.mean() - row) < 8 and abs(cols.mean() - col) < 8
            obs, _ = env.step(expert(obs))
    for frame in frames:
        assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8
        assert frame.std() > 10  # a real scene, not a blank buffer
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1  # the arm moved


def test_flip_follows_camera_geometry():
    with MetaWorldEnv(TASK) as env:
        assert needs_flip(env.model, env.data, "corner")
        assert needs_flip(env.model, env.data, "corner3")
        assert not needs_flip(env.model, env.data, "topview")


def test_masks_match_rendered_objects():
    """Hiding a role's geoms changes exactly the pixels its segmentation mask claims."""
    import mujoco

    with MetaWorldEnv("bin-picking-v3", "corner", RenderSettings(160, 160)) as env:
        env.reset(episode_seed(0, "test", "bin-picking-v3", 0))
        mask = env.role_mask()
        renderer = env.renderer
        for role, label in (("object", 1), ("target", 2)):
            geoms = env.role_geoms()[role]
            option = mujoco.MjvOption()
            option.geomgroup[:] = 1
            option.geomgroup[5] = 0
            saved = env.model.geom_group[geoms].copy()

            def draw(opt):
                renderer.update_scene(env.data, camera=env.camera, scene_option=opt)
                return env.upright(renderer.render()).astype(int)

            shown = draw(option)
            env.model.geom_group[geoms] = 5
            hidden = draw(option)
            env.model.geom_group[geoms] = saved
            changed = np.abs(shown - hidden).sum(axis=2) > 0
            claimed = mask == label
            assert claimed.sum() > 8, role  # the cube is small: ~14 px at 160 px
            iou = (changed & claimed).sum() / (changed | claimed).sum()
            assert iou > 0.9, (role, iou)


def test_replay_is_deterministic():
    with MetaWorldEnv(TASK) as env:
        first = run_expert(env, 123, 40)
        run_expert(env, 456, 40)  # another episode in between must not leak into the next
        again = run_expert(env, 123, 40)
    assert np.array_equal(first.actions, again.actions)
    assert np.array_equal(first.success, again.success)


# ------------------------------------------------------------------------------------------ demo builds

def test_demos_build_and_read_back(catalog_dir):
    import webdataset as wds

    info = json.loads((catalog_dir / "build.json").read_text())
    assert info["images"] == DEMOS * STEPS and not info["rejects"]
    table = pq.read_table(catalog_dir / "catalog.parquet").to_pylist()
    metas = [json.loads(r["meta"]) for r in table]
    assert {m["task"] for m in metas} == {TASK}
    assert {m["camera"] for m in metas} == {"corner"}
    episodes = {}
    for row, meta in zip(table, metas):
        assert row["id"] == f"metaworld/{TASK}/{meta['episode']:03d}/{meta['step']:03d}"
        assert row["width"] == row["height"] == SIZE
        assert len(meta["action"]) == 4 and all(-1 <= a <= 1 for a in meta["action"])
        episodes.setdefault(meta["episode"], {})[meta["step"]] = meta
    assert sorted(episodes) == list(range(DEMOS))
    for steps in episodes.values():
        assert sorted(steps) == list(range(STEPS))
        assert {m["action_repeat"] for m in steps.values()} == {ACTION_REPEAT}
        flags = [steps[t]["success"] for t in range(STEPS)]
        assert any(flags), "only successful demos are kept"
        assert steps[0]["first_success_step"] == flags.index(True)
    # The shards are plain webdataset tars whose JSON sidecars carry the same metadata.
    shards = sorted(str(p) for p in (catalog_dir / "shards").glob("*.tar"))
    samples = list(wds.WebDataset(shards, shardshuffle=False).decode("pil"))
    assert len(samples) == len(table)
    sample = samples[0]
    assert sample["jpg"].size == (SIZE, SIZE)
    assert sample["json"]["meta"]["task"] == TASK
    # Frames read back through the offsets of the catalog decode too.
    row = table[0]
    with open(catalog_dir / "shards" / row["shard"], "rb") as f:
        f.seek(row["offset"])
        assert Image.open(io.BytesIO(f.read(row["size"]))).size == (SIZE, SIZE)


def test_stored_frames_are_the_replayed_states(catalog_dir):
    """A fresh replay through the rollout codec reproduces the stored JPEG bytes exactly."""
    from evals.manipulation.demos import read_demos

    demos = read_demos(catalog_dir)[TASK]
    wanted = {int(i): None for i in np.flatnonzero((demos.episodes == 1) & (demos.steps % 20 == 0))}
    expert = expert_policy(TASK)
    assert demos.render.output_size == (SIZE, SIZE) and (demos.render.width, demos.render.height) == (96, 72)
    with MetaWorldEnv(TASK, demos.camera, demos.render) as env:
        obs = env.reset(demos.episode_seeds[1])
        for step in range(STEPS):
            for i in wanted:
                if demos.steps[i] == step:
                    assert demos.codec.encode(env.render()) == demos.frame_bytes(i)
            action = expert(obs)
            for _ in range(ACTION_REPEAT):
                obs, _ = env.step(action)


def test_demos_are_deterministic_by_seed(catalog_dir, tmp_path):
    again = build_tiny(tmp_path, seed=0, name="again")
    first = json.loads((catalog_dir / "build.json").read_text())
    assert [s["sha256"] for s in again["shards"]] == [s["sha256"] for s in first["shards"]]
    # Another --seed draws other episodes (checked physics-only: no render needed).
    from builders.sources import get_source

    def seeds(seed):
        src = get_source("metaworld", {"tasks": [{"name": TASK, "camera": "corner", "horizon": HORIZON}],
                                       "demos_per_task": 1, "seed": seed})
        return {r.meta["episode_seed"] for r in src.records(tmp_path, ["train"])}

    assert seeds(0) != seeds(1)


def test_unknown_task_is_one_line_error(tmp_path):
    from builders.build import BuildError, BuildOptions, build

    (tmp_path / "bad.toml").write_text(TINY_RECIPE.replace(TASK, "no-such-task-v3"))

    with pytest.raises(BuildError, match="unknown task 'no-such-task-v3'"):
        build(BuildOptions(recipe=str(tmp_path / "bad.toml"), data_root=tmp_path / "none", out=tmp_path))


def test_unknown_task_and_expert():
    text = _message(MetaWorldError, MetaWorldEnv, "reach-v9")
    assert text.startswith("unknown Meta-World task 'reach-v9'; expected a v3 task name such as hammer-v3 or "
                           "door-open-v3 (") and text.endswith(" exist)")
    assert _message(MetaWorldError, expert_policy, "reach-v9") == (
        "Meta-World has no scripted expert for task 'reach-v9'; tasks end in -v3, e.g. hammer-v3 "
        "(see metaworld.policies.ENV_POLICY_MAP)")


def test_physics_only_env_and_role_bodies(monkeypatch):
    with MetaWorldEnv("reach-v3") as env:  # camera=None: physics only
        assert env.flip is False
        assert _message(MetaWorldError, env.render) == \
            "MetaWorldEnv(reach-v3) was made without a camera; pass camera= to render"
        assert "reach-v3" not in mw_env.ROLE_BODIES
        text = _message(MetaWorldError, env.role_geoms)
        assert text.startswith("no object/target bodies are defined for task reach-v3; known: ")
        assert text.endswith(" (slotmim_core/robots/metaworld/env.py)")
        monkeypatch.setitem(mw_env.ROLE_BODIES, "reach-v3", {"object": "no_such_body"})
        assert _message(MetaWorldError, env.role_geoms) == \
            "task reach-v3 has no body 'no_such_body' (role object)"
