"""Franka Kitchen: real MuJoCo renders of Hu's cameras, the arm's seeded start, the scripted expert.

Frames are small (64-96 px) to keep CI short; the 224 px default changes nothing but the pixel count.
"""

from __future__ import annotations

import numpy as np
import pytest

from slotmim_core.robots import RobotError
from slotmim_core.robots.kitchen import (
    REST_QPOS,
    TASKS,
    KitchenEnv,
    KitchenError,
    Planner,
    RenderSettings,
    demonstrate,
    run_expert,
)
from slotmim_core.robots.kitchen.env import _euler_xyz_to_quat, kettle_coordinates, rest_qpos

SIZE = 96


def _project(env: KitchenEnv, camera: str, point: np.ndarray) -> tuple[float, float]:
    """Pixel (row, col) of a world point in a camera's image (pinhole model of MuJoCo's cameras)."""
    import mujoco
    mujoco.mj_forward(env.model, env.data)
    cam = env.model.camera(camera).id
    pos, mat = env.data.cam_xpos[cam], env.data.cam_xmat[cam].reshape(3, 3)
    local = mat.T @ (point - pos)  # camera frame: x right, y up, looking along -z
    f = 0.5 * SIZE / np.tan(np.deg2rad(env.model.cam_fovy[cam]) / 2)
    return SIZE / 2 - f * local[1] / -local[2], SIZE / 2 + f * local[0] / -local[2]


@pytest.mark.parametrize("camera", ["left_cap2", "right_cap2"])
def test_hu_cameras_render_upright_views_of_the_kitchen(camera):
    with KitchenEnv("micro_open", camera, RenderSettings(SIZE, SIZE)) as env:
        env.reset(0)
        frame = env.render()
        assert frame.shape == (SIZE, SIZE, 3) and frame.dtype == np.uint8
        assert frame.std() > 20, "a blank frame"
        # The camera is aimed at its target body: that body projects to the middle of the image.
        target = env.data.body({"left_cap2": "knob 1", "right_cap2": "microwave"}[camera]).xpos
        row, col = _project(env, camera, target)
        assert abs(row - SIZE / 2) < 2 and abs(col - SIZE / 2) < 2
        # Upright: the cabinets (high up) are above the microwave handle (low) in the image.
        high_row, _ = _project(env, camera, env.data.site("slide_site").xpos)
        low_row, _ = _project(env, camera, env.data.site("microhandle_site").xpos)
        assert high_row < low_row
        # The segmentation of the manipulated part lands where the renderer draws it.
        mask = env.role_mask()
        assert mask.shape == (SIZE, SIZE) and 0 < mask.sum() < SIZE * SIZE / 4


def test_hu_cameras_differ_from_the_package_ones():
    with KitchenEnv("light_on", "right_cap2", RenderSettings(SIZE, SIZE)) as env:
        env.reset(0)
        ours, theirs = env.render("right_cap2").astype(int), env.render("right_cap").astype(int)
        assert np.abs(ours - theirs).mean() > 20


# Hu's regions, by hand: goal +- 0.15 x range, ranges from franka_kitchen.xml (knob 1.57, switch 0.7, slide 0.44,
# hinge 1.57, microwave 2.094). (inside, outside) values of the task joint, the others at rest.
HU_REGIONS = {"knob1_on": ([-1.34, -1.57], [-1.33, -0.97]), "light_on": ([-0.6, -0.7], [-0.59, -0.39]),
              "sdoor_open": ([0.375, 0.44], [0.373, 0.34]), "ldoor_open": ([-1.02, -1.48], [-1.01, -1.49]),
              "micro_open": ([-0.94, -1.56], [-0.93, -1.57])}


@pytest.mark.parametrize("task", list(TASKS))
def test_hu_success_against_hand_computed_states(task):
    with KitchenEnv(task) as env:
        qpos = rest_qpos(env.model, env.spec)
        assert not env.hu_success(qpos)  # the start is not solved
        inside, outside = HU_REGIONS[task]
        for value in inside:
            qpos[env.hu_index] = value
            assert env.hu_success(qpos), (task, value)
        # the all-joints clause: the task joint solved, another object out of its tolerance, is not solved
        qpos[env.hu_index] = inside[0]
        other = "microwave" if task != "micro_open" else "slide_cabinet"
        moved = qpos.copy()
        moved[env.model.joint(other).qposadr[0]] = {"microwave": -0.32, "slide_cabinet": 0.067}[other]
        assert not env.hu_success(moved)
        moved[env.model.joint(other).qposadr[0]] = {"microwave": -0.31, "slide_cabinet": 0.065}[other]
        assert env.hu_success(moved)
        kettle = env.model.joint("kettle").qposadr[0]
        for offset, ok in ((0.44, True), (0.46, False)):  # mj_envs' kettle x range is 3 m: tolerance 0.45 m
            moved = qpos.copy()
            moved[kettle] += offset
            assert env.hu_success(moved) == ok
        for angle, ok in ((0.93, True), (0.95, False)):  # its hinges' range 6.28 rad: tolerance 0.942 rad
            moved = qpos.copy()
            moved[kettle + 3:kettle + 7] = _euler_xyz_to_quat([0.0, 0.0, angle])
            assert env.hu_success(moved) == ok
        for value in outside:
            qpos[env.hu_index] = value
            assert not env.hu_success(qpos), (task, value)


def test_kettle_angles_read_back_from_the_free_joint():
    angles = np.array([0.3, -0.4, 1.1])
    free = np.concatenate([[0.1, 0.2, 0.3], 2.0 * _euler_xyz_to_quat(angles)])  # unnormalised on purpose
    np.testing.assert_allclose(kettle_coordinates(free), [0.1, 0.2, 0.3, *angles], atol=1e-12)


def test_start_is_the_rest_keyframe_within_the_noise_bound_seeded():
    with KitchenEnv("ldoor_open") as env:
        ranges = env.model.jnt_range[:9, 1] - env.model.jnt_range[:9, 0]
        starts = []
        for seed in range(6):
            env.reset(seed)
            q = env.data.qpos.copy()
            starts.append(q)
            offset = q[:9] - np.asarray(REST_QPOS[:9])
            assert np.all(np.abs(offset) <= 0.025 * ranges) and np.abs(offset).max() > 1e-4
            np.testing.assert_allclose(q[9:23], REST_QPOS[9:23])  # appliances as in the keyframe, task joint 0
            np.testing.assert_allclose(q[23:26], [-0.268999994, 0.349999994, 1.61928391])
            np.testing.assert_allclose(env.object_state()[9:], [-0.269, 0.35, 1.61928391, 0, -2.26e-5, 0],
                                       atol=1e-6)
            assert not np.any(env.data.qvel)
        env.reset(3)
        np.testing.assert_array_equal(env.data.qpos, starts[3])
        assert np.abs(starts[0][:9] - starts[1][:9]).max() > 1e-3


def test_both_success_flags_are_kept_per_step():
    with KitchenEnv("sdoor_open") as env:
        env.reset(0)
        env.data.qpos[env.hu_index] = 0.35  # inside gymnasium's region (0.37 +- 0.3), outside Hu's (> 0.374)
        env.step(np.zeros(9))
        assert env.flags == {"hu": False, "gymnasium": True} and env.variant_flags() == {"gymnasium": True}


def test_arm_start_is_seeded_and_only_the_arm_moves():
    with KitchenEnv("sdoor_open") as env:
        a = env.reset(1).copy()
        qa = env.data.qpos.copy()
        b = env.reset(2)
        qb = env.data.qpos.copy()
        assert np.abs(qa[:9] - qb[:9]).max() > 1e-3
        np.testing.assert_allclose(qa[9:], qb[9:])  # the kitchen is fixed
        env.reset(1)
        np.testing.assert_allclose(env.data.qpos, qa)
        assert a.shape == b.shape == (59,)


# The demonstrators' rates are in docs/kitchen.md (benchmarks/bench_kitchen_experts.py); here one episode per
# scripted task, under Hu's test (mj_envs' regions).
@pytest.mark.parametrize("task", ["light_on", "sdoor_open"])
def test_scripted_expert_solves_the_task_under_hu_rule(task):
    with KitchenEnv(task) as env:
        _, success = run_expert(env, seed=1000)
        assert success.sum() > TASKS[task].success_steps, f"{task}: solved on {success.sum()} steps"


def test_planner_is_deterministic_and_its_actions_replay_exactly():
    """The planner (guided by the script on knob1_on) gives the same actions for the same episode seed, and those
    actions, as the catalog stores them, replay the very same states (what the demo builder relies on)."""
    steps = 30  # the script's approach (20-26 steps) and a few planned steps
    runs = []
    with KitchenEnv("knob1_on") as env:
        for _ in range(2):
            actions = []
            env.reset(1000)
            planner = Planner(env, 1000)
            for _ in range(steps):
                actions.append(planner(env))
                env.step(actions[-1])
            runs.append((np.array(actions), env.data.qpos.copy()))
        assert not planner.reaching, "the test should reach the planned part"
        np.testing.assert_array_equal(runs[0][0], runs[1][0])
        recorded = [[round(float(v), 6) for v in a] for a in runs[0][0]]
        env.reset(1000)
        for a in recorded:
            env.step(np.asarray(a))
        np.testing.assert_array_equal(env.data.qpos, runs[0][1])


def test_planned_episodes_are_cached_by_code(tmp_path, monkeypatch):
    from slotmim_core.robots.kitchen import demonstrators as planner_module

    with KitchenEnv("ldoor_open") as env:
        first = demonstrate(env, 7, horizon=3, cache=tmp_path)  # the reach only: no planning, quick
        files = list(tmp_path.glob("ldoor_open-*-7-3.npz"))
        assert len(files) == 1 and first.demonstrator == "planner" and first.actions.shape == (3, 9)
        monkeypatch.setattr(planner_module, "make_demonstrator", lambda *a: pytest.fail("re-planned a cached one"))
        again = demonstrate(env, 7, horizon=3, cache=tmp_path)
        np.testing.assert_array_equal(again.actions, first.actions)
        np.testing.assert_array_equal(again.objects, first.objects)


def test_unknown_task_and_camera_are_one_line_errors():
    with pytest.raises(KitchenError, match="unknown Franka Kitchen task 'kettle'"):
        KitchenEnv("kettle")
    with pytest.raises(RobotError, match="the kitchen has no camera 'top'"):
        KitchenEnv("micro_open", "top")


def test_pixels_without_a_camera_and_a_task_body_the_model_lacks_are_one_line_errors():
    import dataclasses

    with KitchenEnv("light_on") as env:  # physics only
        with pytest.raises(KitchenError, match=r"KitchenEnv\(light_on\) was made without a camera; pass camera= to"):
            env.render()
        with pytest.raises(KitchenError, match=r"made without a camera; pass camera= for masks"):
            env.role_mask()
        assert env.role_geoms()["object"].size > 0
        env.spec = dataclasses.replace(env.spec, bodies=(*env.spec.bodies, "no_such_body"))
        lacks = r"the kitchen model lacks a body of .*'no_such_body'.* \(task light_on\)"
        with pytest.raises(KitchenError, match=lacks):
            env.role_geoms()


def test_left_door_script_and_a_task_without_one():
    """The left door's script (the planner's task, so no demo runs it) plans its arc, and its first action moves the
    arm within the action bounds; a task without a script is refused when the expert first plans."""
    from slotmim_core.robots.kitchen import KitchenExpert

    with KitchenEnv("ldoor_open") as env:
        env.reset(3)
        expert = KitchenExpert("ldoor_open")
        action = expert(env)
        assert action.shape == (9,) and np.all(np.abs(action) <= 1) and np.any(action[:7] != 0)
        assert len(expert.waypoints) > 13  # approach, grasp and the 13 points of the arc
        with pytest.raises(ValueError, match="no scripted expert for kitchen task 'kettle'"):
            KitchenExpert("kettle")(env)


def test_unguided_planner_reaches_then_plans_and_run_planner_is_its_loop():
    """ldoor_open's planner (not guided by a script): straight joint-space reaching until the reach pose or
    REACH_STEPS, then sampled plans (2 samples, 1 round here); run_planner is the same loop, recorded."""
    from slotmim_core.robots.kitchen.planner import REACH_STEPS, _Points, run_planner

    steps = REACH_STEPS + 2
    with KitchenEnv("ldoor_open") as env:
        actions, success, gym = run_planner(env, 5, horizon=steps, samples=2, iterations=1)
        assert actions.shape == (steps, 9) and actions.dtype == np.float32 and success.shape == gym.shape == (steps,)
        env.reset(5)
        planner = Planner(env, 5, samples=2, iterations=1)
        assert not planner.guided
        manual = []
        for _ in range(steps):
            manual.append(planner(env))
            env.step(manual[-1])
        assert not planner.reaching and planner.t == steps
        np.testing.assert_array_equal(actions, np.asarray(manual, dtype=np.float32))
        # the approach point: at the handle, then behind the door once it is open past the switch angle
        import mujoco

        points = _Points(env)
        env.reset(5)
        np.testing.assert_allclose(points(env.data), env.data.site_xpos[points.site] + points.handle)
        env.data.qpos[points.index] = -0.8
        mujoco.mj_forward(env.model, env.data)
        door = env.data.xpos[points.door] + env.data.xmat[points.door].reshape(3, 3) @ points.behind
        np.testing.assert_allclose(points(env.data), door)
