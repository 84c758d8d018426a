"""Each Franka Kitchen task's demonstrator (``slotmim_core.robots.kitchen.DEMONSTRATORS``) on one seeded episode.

The rates over 25 episodes per task are measured by ``benchmarks/bench_kitchen_experts.py`` (docs/kitchen.md); here
one episode per scripted task, the demo catalog's first attempt, must succeed under Hu's test (mj_envs' ``solved``
on more than 5 of the 50 steps), and the recorded flags must agree with the recorded object states.
``ldoor_open``'s planner (~20 s of CPU an episode) is checked on one evaluation seed it solves with a margin.
"""

import numpy as np
import pytest

from slotmim_core.robots.kitchen import (
    DEMONSTRATORS,
    HU_TOLERANCE,
    TASKS,
    KitchenEnv,
    KitchenExpert,
    Planner,
    demonstrate,
    episode_seed,
    make_demonstrator,
)

SCRIPTED = sorted(task for task, name in DEMONSTRATORS.items() if name == "script")


def test_every_task_has_a_demonstrator_of_a_known_kind():
    assert set(DEMONSTRATORS) == set(TASKS)
    assert set(DEMONSTRATORS.values()) <= {"script", "planner"}
    # Hu's regions are reached by scripts on these four (knob1_on and micro_open were planned before)
    assert set(SCRIPTED) == {"knob1_on", "light_on", "micro_open", "sdoor_open"}
    for task, name in DEMONSTRATORS.items():
        with KitchenEnv(task) as env:
            env.reset(1)
            kind = KitchenExpert if name == "script" else Planner
            assert isinstance(make_demonstrator(env, 1), kind), task


@pytest.mark.parametrize("task", SCRIPTED)
def test_scripted_demonstrator_solves_the_first_demo_attempt_under_hu_rule(task):
    spec = TASKS[task]
    seed = episode_seed(0, "demo", task, 0)  # the attempt `builders build kitchen-demos` tries first
    with KitchenEnv(task) as env:
        episode = demonstrate(env, seed)
        index = env.hu_success.task_index
        tolerance = HU_TOLERANCE * env.hu_success.ranges[index]
    assert episode.demonstrator == "script" and episode.actions.shape == (spec.horizon, 9)
    solved = int(episode.success.sum())
    assert solved > spec.success_steps, f"{task}: solved on {solved} steps, Hu's rule needs {spec.success_steps + 1}"
    # A flag after step t is about the state before step t + 1 (the recorded objects): wherever it is set, the
    # task joint is within Hu's tolerance of Hu's goal.
    inside = np.abs(episode.objects[1:, index] - spec.hu_goal) < tolerance
    assert inside[episode.success[:-1]].all()
    assert not episode.success[:10].any()  # the arm starts far from every part: an early flag is a bug


@pytest.mark.slow
def test_planned_demonstrator_solves_a_left_door_episode_under_hu_rule():
    seed = episode_seed(0, "eval", "ldoor_open", 1)  # solved on 11 steps when measured (6 are needed)
    with KitchenEnv("ldoor_open") as env:
        episode = demonstrate(env, seed)
    assert episode.demonstrator == "planner"
    solved = int(episode.success.sum())
    assert solved > TASKS["ldoor_open"].success_steps, f"ldoor_open: solved on {solved} steps"
    assert episode.objects[-1, 6] < -1.0  # the left door (index 6 of mj_envs' 15 object joints) in Hu's region
