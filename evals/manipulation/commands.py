"""What ``slotmim-eval manipulation``, ``slotmim-eval robot-objectness`` and ``slotmim-eval manipulation experts``
do once their options are read: the bodies behind :mod:`evals.manipulation.cli`.

This module imports the behaviour cloning, the rollouts and the demo catalogs (torch, PIL, multiprocessing) at
the top; :mod:`evals.manipulation.cli` imports it only when one of its commands runs.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from evals.cli_common import Progress, default_results_dir, fail, labels, slug, split_list
from evals.commands import load_encoder
from evals.errors import EvalInputError
from evals.manipulation.demos import load_suite_demos, selected_suites, tasks_by_suite
from evals.manipulation.experts import expert_success
from evals.manipulation.presets import load_preset
from evals.manipulation.robot_objectness import KIND, evaluate_robot_objectness
from evals.manipulation.rollout import RolloutError
from evals.manipulation.state import ENCODER, evaluate_state_oracle, summary_lines
from evals.manipulation.train import evaluate_manipulation
from evals.results import make_record, write_result
from slotmim_core.robots import as_spec, get_suite


def manipulation(encoder: Optional[str], preset: str, suite: Optional[str], catalog: Optional[list[Path]],
                 tasks: Optional[str], demos_per_task: Optional[int], steps: Optional[int],
                 batch_size: Optional[int], lr: Optional[float], eval_every: Optional[int],
                 eval_episodes: Optional[int], seeds: Optional[str], success_rule: Optional[str],
                 pool_head: Optional[str], mlp: Optional[str], img_size: Optional[int], input: Optional[str],
                 workers: int, envs_per_worker: int, demo_seed: int, build_demos: bool, cache_dir: Optional[Path],
                 method: Optional[str], pretrain_dataset: Optional[str], out: Optional[Path], device: str,
                 threads: Optional[int]) -> None:
    config = load_preset(preset)
    overrides = dict(suite=suite, demos_per_task=demos_per_task, steps=steps, batch_size=batch_size, lr=lr,
                     eval_every=eval_every, eval_episodes=eval_episodes, seeds=split_list(seeds, int),
                     success_rule=success_rule, img_size=img_size, pool_head=pool_head, mlp=mlp, input=input)
    for key, value in overrides.items():
        if value is not None:
            setattr(config, key, value)
    config.validate()  # EvalInputError: one line, exit 2
    encoder = encoder or config.encoder
    if not encoder and config.input == "frames":
        raise EvalInputError(f"preset {config.preset!r} names no encoder; pass --encoder SPEC")
    suites = selected_suites(config.suite)
    if tasks is not None:
        config.tasks = tasks_by_suite(split_list(tasks), suites)
    elif config.tasks_per_suite:
        for name in suites:
            config.tasks.setdefault(name, list(get_suite(name).TASKS)[:config.tasks_per_suite])
    demo_sets = load_suite_demos(suites, config.tasks, config.demos_per_task, catalogs=catalog,
                                 catalog_names=config.demos_catalogs, recipes=config.demos_recipes, build=build_demos,
                                 seed=demo_seed, workers=workers, strict=tasks is not None)
    out = out or default_results_dir() / "manipulation"
    if config.input == "state":
        summary = evaluate_state_oracle(demo_sets, config, out, workers=workers, envs_per_worker=envs_per_worker,
                                        device=device)
        summary_path = out / ENCODER / "summary.json"
        summary_path.parent.mkdir(parents=True, exist_ok=True)
        summary_path.write_text(json.dumps({"schema": "slotmim-eval/manipulation-summary/v1", "encoder": ENCODER,
                                            "preset": config.preset, **summary}, indent=1) + "\n")
        for line in summary_lines(summary, out / ENCODER):
            typer.echo(line)
        return
    enc = load_encoder(encoder, config.img_size, device, threads or config.threads or None)
    method, pretrain_dataset = labels(enc, method, pretrain_dataset)
    encoder_slug = slug(encoder)
    try:
        with Progress() as progress:
            summary = evaluate_manipulation(enc, demo_sets, config, out, encoder_slug, method=method,
                                            pretrain_dataset=pretrain_dataset, cache_dir=cache_dir, workers=workers,
                                            envs_per_worker=envs_per_worker, progress=progress.callback)
    except RolloutError as exc:  # a worker killed or raising: one line, exit 1 (its traceback went to stderr)
        fail(str(exc), code=1)
    summary_path = out / encoder_slug / "summary.json"
    summary_path.parent.mkdir(parents=True, exist_ok=True)
    # Not a result file (its own schema): `slotmim-eval report` recomputes the mean from the per-seed files.
    summary_path.write_text(json.dumps({"schema": "slotmim-eval/manipulation-summary/v1", "encoder": encoder,
                                        "preset": config.preset, **summary}, indent=1) + "\n")
    for task, values in summary["per_task"].items():
        expert = summary["expert_success"][task][summary["success_rules"][task]]
        typer.echo(f"{task:26s} " + " ".join(f"{v:5.1f}" for v in values)
                   + f"   (expert {expert:.0f}%)")
    std = f" ± {summary['std_over_seeds']:.1f} over {len(config.seeds)} seeds" if len(config.seeds) > 1 else ""
    typer.echo(f"{encoder}: mean success over {len(summary['tasks'])} task(s) of {', '.join(summary['suites'])} "
               f"{summary['mean']:.1f}%{std} "
               f"[success rule: {summary['success_rule']} = {summary['success_rule_text']}; best of each run] "
               f"({summary['total_s']:.0f} s) -> {out / encoder_slug}")


def robot_objectness(encoder: str, catalog: Path, tasks: Optional[str], every: int, demos_per_task: Optional[int],
                     img_size: int, maps: str, fraction: Optional[float], batch_size: int, method: Optional[str],
                     pretrain_dataset: Optional[str], seed: Optional[int], out: Optional[Path], device: str,
                     threads: Optional[int]) -> None:
    enc = load_encoder(encoder, img_size, device, threads)
    method, pretrain_dataset = labels(enc, method, pretrain_dataset)
    with Progress() as progress:
        result = evaluate_robot_objectness(enc, catalog, tasks=split_list(tasks), every=every, maps=maps,
                                           fraction=fraction, demos_per_task=demos_per_task, batch_size=batch_size,
                                           progress=progress.callback)
    common = dict(method=method, pretrain_dataset=pretrain_dataset, seed=seed, map_kind=result["map_kind"],
                  fraction=result["fraction"])
    label = "+".join(result["suites"]) + "-demos"  # metaworld-demos, kitchen-demos, kitchen+metaworld-demos
    records = [make_record(KIND, encoder, "jaccard", result["jaccard"], task=label,
                           num_items=result["num_images_scored"], **common)]
    for role in ("object", "target"):
        if result["roles"].get(role, {}).get("count"):
            records.append(make_record(KIND, encoder, f"jaccard_{role}", result["roles"][role]["jaccard"],
                                       task=label, num_items=result["roles"][role]["count"], **common))
    for task, entry in result["per_task"].items():
        records.append(make_record(KIND, encoder, "jaccard", entry["jaccard"], task=task,
                                   num_items=entry["num_images_scored"], **common))
    out = out or default_results_dir() / f"robot-objectness-{slug(encoder)}.json"
    write_result(out, KIND, records, encoder_info=enc.describe(), details=result,
                 config={"catalog": str(catalog), "tasks": tasks, "every": every, "img_size": img_size, "maps": maps,
                         "fraction": result["fraction"], "demos_per_task": demos_per_task})
    typer.echo(f"{encoder}: robot-camera Jaccard {result['jaccard']:.2f} over {result['num_images_scored']} frames "
               + ", ".join(f"{role} {v['jaccard']:.2f}" for role, v in result["roles"].items() if v["count"])
               + f"; {result['map_kind']} maps, mass {result['fraction']} -> {out}")


def experts(suite: str, tasks: Optional[str], episodes: int, eval_seed: int, workers: int) -> None:
    suites = selected_suites(suite)
    wanted = tasks_by_suite(split_list(tasks), suites) if tasks else {}
    specs = [as_spec(spec) for name in suites for task, spec in get_suite(name).TASKS.items()
             if not wanted or task in wanted.get(name, [])]
    rates = expert_success(specs, episodes, eval_seed, workers or os.cpu_count() or 1)
    typer.echo(f"{'task':26s} {'suite':9s} {'rule':>13s} {'hu':>5s} {'any':>5s} {'final':>5s}   ({episodes} episodes; "
               "variant: another success test, same rule)")
    for spec in specs:
        r = rates[spec.name]
        others = "".join(f"  {k.split(':')[0]} {v:.0f}" for k, v in r.items() if k == k.split(":")[0] + ":"
                         + spec.success_rule)
        typer.echo(f"{spec.name:26s} {spec.suite:9s} {spec.success_rule:>13s} {r['hu']:5.0f} {r['any']:5.0f} "
                   f"{r['final']:5.0f}   {r['seconds']:.0f} s{others}")
    typer.echo(f"mean over {len(specs)} task(s): {np.mean([rates[s.name]['hu'] for s in specs]):.1f}% (hu rule)")
