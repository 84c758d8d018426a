"""The state-based oracle: the behaviour-cloning protocol on the simulator's low-dimensional state.

``slotmim-eval manipulation --input state`` trains the same action MLP (hu2023pre's ``Actor``, the preset's
batch size, learning rate, steps and evaluation points) on each demo frame's ``policy_state()`` (proprioception
and object state: Kitchen's 9 observed robot joints + mj_envs' 15 object joints, Meta-World's 39-d observation)
instead of an encoder's tokens, standardised by the demos' mean and standard deviation, and evaluates it on the
same evaluation episodes, success rules and variants, in physics-only rollout workers (no frames are rendered).

It is the ceiling of the image protocol: it says whether the demos, horizon, action scaling and success rule
work together. A task where it fails is a protocol problem to find, not an encoder result.

The demo states are recomputed by replaying each demo episode physics-only from its seed with the catalog's
recorded actions (the catalogs store actions, not states, for every suite); the replayed success flags are
compared with the recorded ones and the number of episodes that differ is logged and stored.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from evals.manipulation.demos import DemoSet
from evals.manipulation.policy import StatePolicy
from evals.manipulation.rollout import (
    RolloutPool,
    SuccessRule,
    default_workers,
    evaluation_seeds,
    reported_rules,
    success_rates,
)
from evals.manipulation.train import (
    KIND,
    ManipulationConfig,
    RunResult,
    evaluation_points,
    protocol_fields,
    result_path,
    result_records,
)
from evals.results import write_result
from slotmim_core.robots import get_suite, policy_step

log = logging.getLogger(__name__)
ENCODER = "state"  # the encoder spec of the oracle's results (its own row in the report)
METHOD = "state-oracle"


def demo_states(demos: DemoSet) -> tuple[np.ndarray, int]:
    """(N x D float32 states of the demo rows, episodes whose replayed success flags differ from the catalog)."""
    suite = get_suite(demos.suite)
    states = []
    diverged = 0
    with suite.make_env(demos.task) as env:
        for episode in np.unique(demos.episodes):
            rows = np.flatnonzero(demos.episodes == episode)
            rows = rows[np.argsort(demos.steps[rows])]
            env.reset(demos.episode_seeds[int(episode)])
            left = demos.horizon
            differs = False
            for row in rows:
                states.append(env.policy_state())
                _, success, taken = policy_step(env, demos.actions[row], demos.spec.action_repeat, left)
                left -= taken
                differs |= bool(success) != bool(demos.success[row])
            diverged += differs
    return np.stack(states).astype(np.float32), diverged


def make_state_act(policy: StatePolicy, device: torch.device):
    def act(states: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return policy.act(torch.from_numpy(np.asarray(states, np.float32)).to(device)).cpu().numpy()

    return act


def run_state_task(demos: DemoSet, states: np.ndarray, config: ManipulationConfig, pool: RolloutPool,
                   seed: int, device: torch.device) -> tuple[RunResult, StatePolicy]:
    """Train the oracle on one task's demo states and evaluate it at the protocol's evaluation points."""
    rule = SuccessRule.parse(config.success_rule, demos.spec)
    x = torch.from_numpy(states).to(device)
    y = torch.from_numpy(demos.actions).to(device)
    torch.manual_seed(seed)
    policy = StatePolicy(x.mean(0), x.std(0), y.shape[1], config.hidden, config.mlp).to(device)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr)
    generator = torch.Generator(device=device).manual_seed(seed)
    points = set(evaluation_points(config.steps, config.eval_every))
    eval_seeds = evaluation_seeds(demos.task, config.eval_episodes, config.eval_seed)
    curve: list[dict] = []
    timer = {"train_s": 0.0, "eval_s": 0.0}
    start = time.perf_counter()
    running, count = 0.0, 0
    for step in range(1, config.steps + 1):
        index = torch.randint(len(x), (config.batch_size,), generator=generator, device=device)
        loss = F.mse_loss(policy(x[index]), y[index])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        running, count = running + float(loss.detach()), count + 1
        if step in points:
            t0 = time.perf_counter()
            policy.eval()
            flags = pool.run(make_state_act(policy, device), eval_seeds)
            policy.train()
            rates = success_rates(flags, reported_rules(demos.spec, rule), pool.variant_flags)
            curve.append({"step": step, "train_loss": running / count, "success_rate": rates[rule.name],
                          "by_rule": rates})
            timer["eval_s"] += time.perf_counter() - t0
            log.info(f"{demos.task} seed {seed} step {step} (state): loss {running / count:.4f}, success "
                     f"{rates[rule.name]:.1f}% ({rule.name})")
            running, count = 0.0, 0
    timer["train_s"] = time.perf_counter() - start - timer["eval_s"]
    best = max(curve, key=lambda e: (e["success_rate"], -e["step"]))
    result = RunResult(demos.task, seed, rule.name, best["success_rate"], best["step"], curve[-1]["success_rate"],
                       curve, {k: round(v, 2) for k, v in timer.items()}, len(demos), demos.num_episodes)
    return result, policy


def evaluate_state_oracle(demo_sets: dict[str, DemoSet], config: ManipulationConfig, out_dir: Path, *,
                          workers: int = 0, envs_per_worker: int = 0, device: str = "cpu") -> dict:
    """Every (task, seed) of ``config`` with the state oracle; one result JSON each. Returns the summary."""
    config.validate()
    torch_device = torch.device(device)
    per_seed: dict[int, dict[str, float]] = {s: {} for s in config.seeds}
    files, diverged = [], {}
    total_start = time.perf_counter()
    for task, demos in demo_sets.items():
        t0 = time.perf_counter()
        states, diverged[task] = demo_states(demos)
        states_s = time.perf_counter() - t0
        log.info(f"{task}: {len(states)} demo states of dimension {states.shape[1]} ({states_s:.1f} s); "
                 f"{diverged[task]} of {demos.num_episodes} replayed episodes differ from the catalog's flags")
        num_workers = min(workers or default_workers(), config.eval_episodes)
        slots = envs_per_worker or -(-config.eval_episodes // num_workers)
        with RolloutPool(demos.spec, demos.render, demos.codec, config.img_size, workers=num_workers,
                         envs_per_worker=max(1, slots), inputs="state") as pool:
            for seed in config.seeds:
                run, _ = run_state_task(demos, states, config, pool, seed, torch_device)
                per_seed[seed][task] = run.best_success_rate
                records = result_records(run, ENCODER, METHOD, "none", config, demos)
                for record in records:
                    record["input"] = "state"
                path = result_path(out_dir, ENCODER, task, seed)
                write_result(path, KIND, records,
                             encoder_info={"name": ENCODER, "input": "policy_state()", "dim": int(states.shape[1])},
                             config={**asdict(config), "input": "state", "catalog": str(demos.catalog),
                                     "build_digest": demos.build_digest, "task_spec": demos.spec.to_dict(),
                                     "horizon": demos.horizon, "action_repeat": demos.spec.action_repeat,
                                     "device": device},
                             details={"curve": run.curve, "seconds": run.seconds, "num_frames": run.num_frames,
                                      "demo_states": {"dim": int(states.shape[1]), "seconds": round(states_s, 2),
                                                      "episodes_diverged": diverged[task]},
                                      "protocol": protocol_fields(demos, config)})
                files.append(str(path))
                log.info(f"{task} seed {seed} (state): best {run.best_success_rate:.1f}% at step {run.best_step}, "
                         f"last {run.last_success_rate:.1f}% -> {path}")
    means = {seed: float(np.mean(list(v.values()))) for seed, v in per_seed.items() if v}
    values = list(means.values())
    return {"input": "state", "success_rule": config.success_rule, "tasks": list(demo_sets),
            "suites": sorted({d.suite for d in demo_sets.values()}), "per_seed_mean_over_tasks": means,
            "mean": float(np.mean(values)) if values else float("nan"),
            "std_over_seeds": float(np.std(values, ddof=1)) if len(values) > 1 else 0.0,
            "per_task": {task: [per_seed[s][task] for s in config.seeds] for task in demo_sets},
            "episodes_diverged": diverged, "files": files, "total_s": round(time.perf_counter() - total_start, 1)}


def summary_lines(summary: dict, out: Optional[Path] = None) -> list[str]:
    lines = [f"{task:26s} " + " ".join(f"{v:5.1f}" for v in values) for task, values in summary["per_task"].items()]
    lines.append(f"state oracle: mean success over {len(summary['tasks'])} task(s) of {', '.join(summary['suites'])} "
                 f"{summary['mean']:.1f}% [success rule: {summary['success_rule']}; best of each run] "
                 f"({summary['total_s']:.0f} s)" + (f" -> {out}" if out else ""))
    return lines
