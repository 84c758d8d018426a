"""The behaviour-cloning loop: train on cached tokens, evaluate every ``eval_every`` steps, keep the best.

Per (encoder, task, seed): the policy (:mod:`.policy`) is trained by mean-squared error between its actions and
the expert's on random batches of demo frames (the encoder is frozen, so its tokens come from the cache of
:mod:`.features`); every ``eval_every`` steps it is evaluated on ``eval_episodes`` rollouts (:mod:`.rollout`,
the same episodes every time), and the run's score is its best evaluation (the paper, after VC-1). Success
rates are computed under every rule of ``rollout.reported_rules``; the configured rule gives the headline
number and the best evaluation step, and each result names the rule it used.

One result JSON per (encoder, task, seed), schema ``slotmim-eval/result/v1`` (docs/evals.md): kind
``manipulation``, metrics ``success_rate`` (best evaluation) and ``success_rate_last`` (last evaluation),
percent, with ``success_rule`` beside the value; the learning curve, the expert's success on the same
episodes and the timings go under ``details``.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from evals.encoder import Encoder, torch_threads
from evals.errors import EvalInputError
from evals.manipulation.demos import DemoSet
from evals.manipulation.features import demo_tokens, encode_frames
from evals.manipulation.policy import MLPS, POOL_HEADS, AttentivePolicy, default_num_heads
from evals.manipulation.rollout import (
    RolloutPool,
    SuccessRule,
    default_workers,
    evaluation_seeds,
    reported_rules,
    success_rates,
)
from evals.results import make_record, write_result
from slotmim_core.robots import SUITES

KIND = "manipulation"
log = logging.getLogger(__name__)
DEFAULT_CATALOGS = {"metaworld": "metaworld-demos", "kitchen": "kitchen-demos"}


@dataclass
class ManipulationConfig:
    """Every knob of the protocol; presets (evals/presets/manipulation-*.toml) fill it, CLI flags override."""

    preset: str = ""
    description: str = ""
    suite: str = "all"  # metaworld, kitchen or all (every available suite)
    tasks: dict[str, list[str]] = field(default_factory=dict)  # suite -> task subset; missing/empty: all of them
    tasks_per_suite: int = 0  # > 0: a suite without a task subset takes the first N tasks of its table
    demos_per_task: int = 25
    steps: int = 20_000
    batch_size: int = 128
    lr: float = 1e-3
    eval_every: int = 1_000
    eval_episodes: int = 50
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    success_rule: str = "hu"  # hu (the task's hu2023pre rule), any, final or more_than_N
    pool_head: str = "map"  # map (Voltron's MAP block) or mha (one query, nn.MultiheadAttention's layout)
    mlp: str = "hu"  # hu (LayerNorm, tanh, orthogonal init) or plain
    num_heads: int = 0  # 0: the encoder's head count (see policy.default_num_heads); MAP uses twice as many
    hidden: list[int] = field(default_factory=lambda: [512, 256, 128])
    img_size: int = 224
    eval_seed: int = 0  # seed of the evaluation-episode stream
    encoder: str = ""  # default encoder of the preset (cpu-smoke: ViT-Tiny)
    demos_catalogs: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_CATALOGS))  # suite -> folder name
    demos_recipes: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_CATALOGS))  # suite -> recipe
    amp: bool = True  # bfloat16 autocast of the encoder on CUDA (demo tokens and rollouts alike)
    threads: int = 0  # torch intra-op threads of the main process (0: torch's default; --threads overrides)
    input: str = "frames"  # frames (an encoder's tokens) or state (the state-based oracle, evals.manipulation.state)

    def validate(self) -> None:
        """EvalInputError (one line, exit 2; a ValueError too) for a value outside its rule."""
        SuccessRule.parse(self.success_rule)
        if self.suite != "all" and self.suite not in SUITES:
            raise EvalInputError(f"suite {self.suite!r}: expected {', '.join(SUITES)} or all")
        if self.pool_head not in POOL_HEADS:
            raise EvalInputError(f"pool_head {self.pool_head!r}: expected one of {', '.join(POOL_HEADS)}")
        if self.mlp not in MLPS:
            raise EvalInputError(f"mlp {self.mlp!r}: expected one of {', '.join(MLPS)}")
        for name in ("tasks", "demos_catalogs", "demos_recipes"):
            unknown = sorted(set(getattr(self, name)) - set(SUITES))
            if unknown:
                raise EvalInputError(f"{name}: unknown suite {unknown[0]!r}; expected keys among {', '.join(SUITES)}")
        if self.input not in ("frames", "state"):
            raise EvalInputError(f"input {self.input!r}: expected frames (an encoder's tokens) or state (the oracle)")
        if self.threads < 0:
            raise EvalInputError(f"threads must be 0 (torch's default) or positive, got {self.threads}")
        for name in ("demos_per_task", "steps", "batch_size", "eval_every", "eval_episodes", "img_size"):
            if getattr(self, name) <= 0:
                raise EvalInputError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.seeds:
            raise EvalInputError("seeds: at least one seed is needed")


@dataclass
class RunResult:
    task: str
    seed: int
    success_rule: str
    best_success_rate: float
    best_step: int
    last_success_rate: float
    curve: list[dict]
    seconds: dict
    num_frames: int
    num_episodes: int


def rollout_threads(device: torch.device, workers: int) -> Optional[int]:
    """Torch threads of the main process while rollout workers render: on CPU, the cores they leave free
    (at least one). Oversubscribed OpenMP threads spin against the workers and slow both down many times."""
    if device.type != "cpu":
        return None
    return max(1, (os.cpu_count() or 1) - workers)


def evaluation_points(steps: int, eval_every: int) -> list[int]:
    """Steps after which the policy is evaluated: every eval_every steps, and the last step."""
    points = list(range(eval_every, steps + 1, eval_every))
    if not points or points[-1] != steps:
        points.append(steps)
    return points


def make_policy_act(encoder: Encoder, policy: AttentivePolicy, amp: bool):
    def act(frames: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            # Rounded to float16 like the cached demo tokens the policy was trained on.
            tokens = encode_frames(encoder, frames, amp).half()
            return policy.act(tokens).float().cpu().numpy()

    return act


def train_policy(tokens: torch.Tensor, actions: torch.Tensor, config: ManipulationConfig, seed: int,
                 embed_dim: int, num_heads: int, device: torch.device,
                 on_eval: Optional[Callable[[int, AttentivePolicy, float], None]] = None) -> AttentivePolicy:
    """Behaviour cloning on (tokens, actions); calls ``on_eval(step, policy, mean_loss)`` at the eval points."""
    torch.manual_seed(seed)
    policy = AttentivePolicy(embed_dim, actions.shape[1], num_heads, config.hidden, config.pool_head,
                             config.mlp).to(device)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr)
    generator = torch.Generator(device=tokens.device).manual_seed(seed)
    points = set(evaluation_points(config.steps, config.eval_every))
    running, count = torch.zeros((), device=tokens.device), 0  # summed on the device: no sync per step
    policy.train()
    for step in range(1, config.steps + 1):
        index = torch.randint(len(tokens), (config.batch_size,), generator=generator, device=tokens.device)
        # hu2023pre minimises the NLL of a Normal(tanh output, 0.1) per action dimension: 50 x the squared
        # error summed over dimensions, plus a constant, i.e. MSE up to a scale (Adam is scale invariant).
        loss = F.mse_loss(policy(tokens[index]), actions[index])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        running += loss.detach()
        count += 1
        if step in points and on_eval is not None:
            policy.eval()
            on_eval(step, policy, float(running) / count)
            policy.train()
            running, count = torch.zeros((), device=tokens.device), 0
    policy.eval()
    return policy


def run_task(encoder: Encoder, demos: DemoSet, config: ManipulationConfig, pool: RolloutPool, seed: int,
             tokens: torch.Tensor) -> RunResult:
    """Train and evaluate one (task, seed) on tokens already on the training device."""
    device = tokens.device
    rule = SuccessRule.parse(config.success_rule, demos.spec)
    actions = torch.from_numpy(demos.actions).to(device)
    eval_seeds = evaluation_seeds(demos.task, config.eval_episodes, config.eval_seed)
    heads = config.num_heads or default_num_heads(encoder.embed_dim, encoder.num_heads)
    curve: list[dict] = []
    timer = {"train_s": 0.0, "eval_s": 0.0}
    start = time.perf_counter()

    def on_eval(step: int, policy: AttentivePolicy, loss: float) -> None:
        t0 = time.perf_counter()
        with torch_threads(rollout_threads(device, pool.num_workers)):
            flags = pool.run(make_policy_act(encoder, policy, config.amp), eval_seeds)
        rates = success_rates(flags, reported_rules(demos.spec, rule), getattr(pool, "variant_flags", None))
        entry = {"step": step, "train_loss": loss, "success_rate": rates[rule.name], "by_rule": rates}
        curve.append(entry)
        timer["eval_s"] += time.perf_counter() - t0
        log.info(f"{demos.task} seed {seed} step {step}: loss {loss:.4f}, "
                 f"success {rates[rule.name]:.1f}% ({rule.name})")

    train_policy(tokens, actions, config, seed, encoder.embed_dim, heads, device, on_eval)
    timer["train_s"] = time.perf_counter() - start - timer["eval_s"]
    best = max(curve, key=lambda e: (e["success_rate"], -e["step"]))  # earliest of equal bests
    return RunResult(demos.task, seed, rule.name, best["success_rate"], best["step"], curve[-1]["success_rate"],
                     curve, {k: round(v, 2) for k, v in timer.items()}, len(demos), demos.num_episodes)


def expert_baseline(pool: RolloutPool, demos: DemoSet, config: ManipulationConfig) -> dict[str, float]:
    """The scripted expert's success on the evaluation episodes (physics only, same loop and seeds)."""
    seeds = evaluation_seeds(demos.task, config.eval_episodes, config.eval_seed)
    flags = pool.run_expert(seeds)
    return success_rates(flags, reported_rules(demos.spec, SuccessRule.parse(config.success_rule, demos.spec)),
                         getattr(pool, "variant_flags", None))


def protocol_fields(demos: DemoSet, config: ManipulationConfig) -> dict:
    """The fields that make two manipulation numbers comparable; ``report`` never averages across them."""
    render = demos.render
    frames = (f"{render.width}x{render.height}" + (f"->{render.resize}" if render.resize else ""))
    return {"suite": demos.suite, "preset": config.preset, "pool_head": config.pool_head, "mlp": config.mlp,
            "action_repeat": demos.spec.action_repeat, "horizon": demos.horizon, "frames": frames,
            "steps": config.steps}


def result_records(run: RunResult, encoder_spec: str, method: str, pretrain_dataset: str,
                   config: ManipulationConfig, demos: Optional[DemoSet] = None) -> list[dict]:
    rule = SuccessRule.parse(run.success_rule)
    common = dict(method=method, pretrain_dataset=pretrain_dataset, task=run.task, seed=run.seed,
                  success_rule=rule.name, success_rule_text=rule.describe(),
                  success_rule_setting=config.success_rule, num_episodes=config.eval_episodes,
                  num_demos=run.num_episodes, **(protocol_fields(demos, config) if demos is not None else {}))
    return [
        make_record(KIND, encoder_spec, "success_rate", run.best_success_rate, best_step=run.best_step,
                    selection=f"best of {len(run.curve)} evaluations (every {config.eval_every} steps)", **common),
        make_record(KIND, encoder_spec, "success_rate_last", run.last_success_rate, step=run.curve[-1]["step"],
                    **common),
    ]


def result_path(out_dir: Path, encoder_slug: str, task: str, seed: int) -> Path:
    return Path(out_dir) / encoder_slug / task / f"seed{seed}.json"


def evaluate_manipulation(encoder: Encoder, demo_sets: dict[str, DemoSet], config: ManipulationConfig,
                          out_dir: Path, encoder_slug: str, *, method: str, pretrain_dataset: str,
                          cache_dir: Optional[Path] = None, workers: int = 0, envs_per_worker: int = 0,
                          progress: Optional[Callable[..., Callable[[int, int], None]]] = None) -> dict:
    """Every (task, seed) of ``config``; writes one result JSON each. Returns the summary (mean over tasks).

    ``progress(name, unit)`` gives an ``update(done, total)`` per phase: each task's tokens, and the
    (task, seed) runs, whose ETA is the command's."""
    config.validate()
    device = encoder.device
    per_seed: dict[int, dict[str, float]] = {s: {} for s in config.seeds}
    files, experts, timings = [], {}, {}
    total_start = time.perf_counter()
    runs_total, runs_done = len(demo_sets) * len(config.seeds), 0
    runs_progress = progress("behaviour-cloning runs (task x seed)", "run") if progress else None
    if runs_progress is not None:
        runs_progress(0, runs_total)
    for task, demos in demo_sets.items():
        t0 = time.perf_counter()
        tokens, cache_info = demo_tokens(encoder, demos, cache_dir, amp=config.amp,
                                         progress=progress(f"tokens {task}", "frame") if progress else None)
        tokens = tokens.to(device)
        features_s = time.perf_counter() - t0
        num_workers = min(workers or default_workers(), config.eval_episodes)
        slots_wanted = envs_per_worker or math.ceil(config.eval_episodes / num_workers)
        t0 = time.perf_counter()
        rule = SuccessRule.parse(config.success_rule, demos.spec)
        with RolloutPool(demos.spec, demos.render, demos.codec, encoder.img_size, workers=num_workers,
                         envs_per_worker=max(1, slots_wanted)) as pool:
            pool_start_s = time.perf_counter() - t0
            experts[task] = expert_baseline(pool, demos, config)
            log.info(f"{task}: expert success on the {config.eval_episodes} evaluation episodes: "
                + ", ".join(f"{k} {v:.0f}%" for k, v in experts[task].items()))
            for seed in config.seeds:
                run = run_task(encoder, demos, config, pool, seed, tokens)
                per_seed[seed][task] = run.best_success_rate
                path = result_path(out_dir, encoder_slug, task, seed)
                write_result(
                    path, KIND, result_records(run, encoder.spec, method, pretrain_dataset, config, demos),
                    encoder_info=encoder.describe(),
                    config={**asdict(config), "catalog": str(demos.catalog), "build_digest": demos.build_digest,
                            "task_spec": demos.spec.to_dict(), "camera": demos.camera, "horizon": demos.horizon,
                            "action_repeat": demos.spec.action_repeat, "render": demos.render.to_dict(),
                            "codec": asdict(demos.codec), "device": str(device)},
                    details={"curve": run.curve, "expert_success": experts[task], "seconds": run.seconds,
                             "features": {**cache_info, "seconds": round(features_s, 2),
                                          "shape": list(tokens.shape)},
                             "rollout_workers": pool.num_workers, "envs_per_worker": pool.envs_per_worker,
                             "pool_start_s": round(pool_start_s, 2), "num_frames": run.num_frames})
                files.append(str(path))
                runs_done += 1
                if runs_progress is not None:
                    runs_progress(runs_done, runs_total)
                log.info(f"{task} seed {seed}: best {run.best_success_rate:.1f}% at step {run.best_step} "
                    f"({rule.name}), last {run.last_success_rate:.1f}% -> {path}")
            timings[task] = {"features_s": round(features_s, 2), **{k: round(v, 2) for k, v in pool.stats.items()}}
        del tokens
        if device.type == "cuda":  # pragma: no cover - CUDA only
            torch.cuda.empty_cache()
    means = {seed: float(np.mean(list(v.values()))) for seed, v in per_seed.items() if v}
    values = list(means.values())
    rules = {task: SuccessRule.parse(config.success_rule, demos.spec) for task, demos in demo_sets.items()}
    names = sorted({r.name for r in rules.values()})
    return {
        "success_rule": config.success_rule, "success_rules": {t: r.name for t, r in rules.items()},
        "success_rule_text": "; ".join(sorted({r.describe() for r in rules.values()})) if names else "",
        "suites": sorted({d.suite for d in demo_sets.values()}), "tasks": list(demo_sets),
        "per_seed_mean_over_tasks": means,
        "mean": float(np.mean(values)) if values else float("nan"),
        "std_over_seeds": float(np.std(values, ddof=1)) if len(values) > 1 else 0.0,
        "per_task": {task: [per_seed[s][task] for s in config.seeds] for task in demo_sets},
        "expert_success": experts, "files": files, "timings": timings,
        "total_s": round(time.perf_counter() - total_start, 1),
    }
