"""evals.manipulation.experts: the scripted expert's per-step success flags, and its rates over tasks run in a
spawned pool, which must be the rates of the same flags computed in this process."""

from __future__ import annotations

from evals.manipulation.experts import expert_flags, expert_success
from evals.manipulation.rollout import SuccessRule, evaluation_seeds, reported_rules, success_rates
from slotmim_core.robots import TaskSpec, get_suite
from tests.helpers.metaworld_demos import TASK


def test_expert_success_in_a_pool_equals_the_flags_of_one_process():
    spec = get_suite("metaworld").TASKS[TASK]
    spec = TaskSpec(**{**spec.to_dict(), "horizon": 100, "action_repeat": 2})  # 50 policy steps
    flags = expert_flags(spec, evaluation_seeds(TASK, 1))  # no dict for other rules' flags (Meta-World has none)
    assert flags.shape == (1, spec.policy_steps) and flags.dtype == bool and flags.any()  # the expert succeeds
    rates = success_rates(flags, reported_rules(spec, SuccessRule.parse("hu", spec)), {})
    pooled = expert_success([spec, spec], episodes=1, workers=2)  # two jobs: a spawned pool of two processes
    assert set(pooled) == {TASK} and pooled[TASK]["seconds"] >= 0
    assert {k: v for k, v in pooled[TASK].items() if k != "seconds"} == {"hu": rates[spec.success_rule], **rates}
    assert pooled[TASK]["hu"] == 100.0
