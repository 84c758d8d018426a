"""The scripted experts' success rates per task, on the evaluation episodes, under every success rule.

Physics only (no rendering), on the policy's clock (action repeat), with the seeds of the evaluation stream:
the same episodes a policy is evaluated on. Tasks run in parallel processes (spawned, one task each).
"""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np

from evals.manipulation.rollout import SuccessRule, evaluation_seeds, reported_rules, success_rates
from slotmim_core.robots import TaskSpec, get_suite, run_policy_episode


def expert_flags(spec: TaskSpec, seeds: list[int], variants: dict | None = None) -> np.ndarray:
    """Episodes x policy steps success flags of the scripted expert of ``spec``; ``variants``, when given, gets
    the other success rules' flags (name -> episodes x policy steps)."""
    suite = get_suite(spec.suite)
    flags, per_episode = [], []
    with suite.make_env(spec.name) as env:
        for seed in seeds:
            expert = suite.make_expert(env)
            per_episode.append({})
            flags.append(run_policy_episode(env, lambda obs, _f: expert(obs), seed, spec,
                                            variants=per_episode[-1])[1])
    if variants is not None:
        variants.update({k: np.stack([v[k] for v in per_episode]) for k in per_episode[0]})
    return np.stack(flags)


def _one_task(args) -> tuple[str, dict, float]:
    spec_dict, episodes, seed = args
    spec = TaskSpec(**spec_dict)
    start = time.perf_counter()
    variants: dict = {}
    flags = expert_flags(spec, evaluation_seeds(spec.name, episodes, seed), variants)
    rates = success_rates(flags, reported_rules(spec, SuccessRule.parse("hu", spec)), variants)
    return spec.name, {"hu": rates[spec.success_rule], **rates}, time.perf_counter() - start


def expert_success(specs: list[TaskSpec], episodes: int = 50, seed: int = 0, workers: int = 1) -> dict[str, dict]:
    """task -> {"hu": rate under the task's hu2023pre rule, "any", "final", "more_than_N": rates, "seconds"}."""
    jobs = [(spec.to_dict(), episodes, seed) for spec in specs]
    if workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            results = pool.map(_one_task, jobs)
    else:
        results = [_one_task(job) for job in jobs]
    return {name: {**rates, "seconds": round(seconds, 2)} for name, rates, seconds in results}
