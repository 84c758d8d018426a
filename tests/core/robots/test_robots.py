"""The suite interface of slotmim_core.robots: registry, task specs, the policy clock (action repeat)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from slotmim_core.robots import (
    RobotError,
    TaskSpec,
    available_suites,
    find_task,
    get_suite,
    policy_step,
    run_policy_episode,
)


def test_metaworld_suite_is_registered_with_hu_protocol():
    assert "metaworld" in available_suites()
    suite = get_suite("metaworld")
    assert suite.NAME == "metaworld" and suite.ACTION_DIM == 4
    assert len(suite.TASKS) == 8
    hammer = find_task("hammer-v3")
    assert (hammer.camera, hammer.horizon, hammer.action_repeat, hammer.success_steps) == ("corner3", 125, 2, 10)
    assert hammer.policy_steps == 63 and find_task("bin-picking-v3").policy_steps == 88
    with pytest.raises(RobotError, match="unknown robot suite 'nope'"):
        get_suite("nope")
    with pytest.raises(RobotError, match="no robot suite defines task"):
        find_task("no-such-task")


class CountingEnv:
    """A stand-in environment that records the actions it executes; success from step 3 on."""

    def __init__(self):
        self.executed, self.t = [], 0

    def reset(self, seed):
        self.executed, self.t = [], 0
        return np.array([0.0])

    def step(self, action):
        self.executed.append(float(action[0]))
        self.t += 1
        return np.array([float(self.t)]), self.t >= 3

    def render(self):
        return np.full((2, 2, 3), self.t, dtype=np.uint8)


def test_policy_clock_repeats_actions_and_stops_at_the_horizon():
    env = CountingEnv()
    spec = TaskSpec("test", "t", "cam", horizon=5, action_repeat=2)
    seen = []
    actions, success, frames = run_policy_episode(
        env, lambda obs, frame: seen.append(float(obs[0])) or np.array([len(seen)], dtype=np.float32), 0, spec,
        render=True)
    assert spec.policy_steps == 3 and len(actions) == 3
    assert env.executed == [1, 1, 2, 2, 3]  # the last decision gets the one step left
    assert seen == [0, 2, 4]  # the policy sees the state after each repeat
    assert success.tolist() == [False, True, True]  # the flag after the last env step of each decision
    assert [int(f[0, 0, 0]) for f in frames] == [0, 2, 4]  # frame t: before action t
    obs, ok, taken = policy_step(env, np.array([9.0]), 4, env_steps_left=1)
    assert taken == 1


def test_meta_world_env_with_repeat_matches_manual_stepping():
    suite = get_suite("metaworld")
    spec = find_task("button-press-topdown-v3")
    with suite.make_env(spec.name) as env:
        expert = suite.make_expert(env)
        actions, success, _ = run_policy_episode(env, lambda obs, _f: expert(obs), 7, spec)
        obs = env.reset(7)
        for t in range(spec.policy_steps):
            assert np.allclose(expert(obs), actions[t])
            for _ in range(min(2, spec.horizon - 2 * t)):
                obs, ok = env.step(actions[t])
            assert ok == success[t]
    assert success.sum() > spec.success_steps  # the expert solves it under Hu's rule


def test_command_modules_form_no_import_circle():
    """evals.manipulation.cli imports without evals.cli, and evals.cli_common imports no command module."""
    code = ("import sys, evals.manipulation.cli; assert 'evals.cli' not in sys.modules, 'circle'; "
            "import evals.cli_common")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_suite_that_lacks_the_interface_is_not_available(monkeypatch):
    """A registered suite module without the whole interface is left out of available_suites(), and asking for it
    names what it lacks; suite_of() finds a task's suite among the others."""
    import types

    import slotmim_core.robots as robots
    from slotmim_core.registry import Registry

    partial = types.ModuleType("half_written_suite")
    partial.NAME, partial.TASKS = "partial", {"hammer-v3": None}
    suites = Registry("robot suite", error=RobotError)
    suites.add("partial", partial, "a suite half written")
    suites.add("metaworld", robots.SUITES.get("metaworld"), "Meta-World")
    monkeypatch.setattr(robots, "SUITES", suites)
    assert robots.available_suites() == ["metaworld"]
    with pytest.raises(RobotError) as info:
        robots.get_suite("partial")
    assert str(info.value) == ("robot suite 'partial' is not available here (half_written_suite lacks ACTION_DIM, "
                               "make_env, make_expert of the suite interface)")
    assert robots.suite_of("hammer-v3") == "metaworld"  # the half-written suite is not asked
