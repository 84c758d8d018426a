"""``slotmim-eval manipulation`` (a typer sub-app of :mod:`evals.cli`) and ``slotmim-eval robot-objectness``.

:mod:`evals.cli` adds this app with ``app.add_typer`` and registers ``robot_objectness_command``. Nothing heavy
(torch) is imported before a command runs: the modules that need it are imported by the commands.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import typer

from evals.cli_common import (
    BatchSizeOpt,
    DeviceOpt,
    EncoderOpt,
    FractionOpt,
    MapsOpt,
    MethodOpt,
    PretrainDatasetOpt,
    Progress,
    SeedOpt,
    ThreadsOpt,
    default_results_dir,
    fail,
    friendly,
    labels,
    load_encoder,
    slug,
    split_list,
)
from evals.errors import EvalInputError
from evals.results import make_record, write_result
from slotmim_core.cli import App
from slotmim_core.robots import as_spec, get_suite

log = logging.getLogger(__name__)

app = App(add_completion=False,
          help="Behaviour cloning with attentive probing on simulated robot tasks (docs/manipulation.md).")


@app.callback(invoke_without_command=True)
@friendly
def manipulation_command(
    ctx: typer.Context,
    encoder: Optional[str] = typer.Option(None, "--encoder", "-e",
                                          help="encoder spec (see `slotmim-eval encoders`) [default: the preset's]"),
    preset: str = typer.Option("paper", help="paper | cpu-smoke | a preset .toml (evals/presets/manipulation-*.toml)"),
    suite: Optional[Literal["metaworld", "kitchen", "all"]] = typer.Option(None, help="the suites evaluated "
                                        "[default: the preset's, all]"),
    catalog: Optional[list[Path]] = typer.Option(
        None, metavar="DIR", help="demo catalog folder(s), repeatable [default: each suite's demos_catalogs entry "
        "of the preset under $SLOTMIM_CATALOGS or ./catalogs, built on first use]"),
    tasks: Optional[str] = typer.Option(None, help="comma-separated task subset, e.g. hammer-v3,door-open-v3"),
    demos_per_task: Optional[int] = typer.Option(None, min=1),
    steps: Optional[int] = typer.Option(None, min=1, help="behaviour-cloning steps per run"),
    batch_size: Optional[int] = typer.Option(None, min=1),
    lr: Optional[float] = typer.Option(None),
    eval_every: Optional[int] = typer.Option(None, min=1),
    eval_episodes: Optional[int] = typer.Option(None, min=1, help="rollouts per evaluation"),
    seeds: Optional[str] = typer.Option(None, help="comma-separated policy seeds, e.g. 0,1,2"),
    success_rule: Optional[str] = typer.Option(None, help="hu (the task's hu2023pre rule) | any | final | "
                                               "more_than_N (headline number; all are stored)"),
    pool_head: Optional[Literal["map", "mha"]] = typer.Option(None, help="map (Voltron's MAP block) | mha (one query, "
                                            "nn.MultiheadAttention)"),
    mlp: Optional[Literal["hu", "plain"]] = typer.Option(None, help="hu (LayerNorm, tanh, orthogonal init) | plain"),
    img_size: Optional[int] = typer.Option(None, min=16, help="encoder input size (frames are resized to it)"),
    input: Optional[str] = typer.Option(None, "--input", help="frames (an encoder's tokens) | state (the "
                                        "state-based oracle: the same BC on the simulator's low-dim state, no "
                                        "encoder) [default: the preset's, frames]"),
    workers: int = typer.Option(0, min=0, help="rollout worker processes [0: one per core]"),
    envs_per_worker: int = typer.Option(0, min=0, help="environments per worker [0: enough for one wave]"),
    demo_seed: int = typer.Option(0, help="seed of the demo catalog when it has to be built"),
    build_demos: bool = typer.Option(True, help="build the preset's demo catalog when it is missing"),
    cache_dir: Optional[Path] = typer.Option(None, help="demo-token cache [default: $SLOTMIM_CACHE/manipulation "
                                             "or ~/.cache/slotmim-eval/manipulation]"),
    method: MethodOpt = None,
    pretrain_dataset: PretrainDatasetOpt = None,
    out: Optional[Path] = typer.Option(None, help="results folder [default: runs/evals/manipulation]; one JSON "
                                       "per (encoder, task, seed)"),
    device: DeviceOpt = "cpu",
    threads: Optional[int] = typer.Option(None, help="torch intra-op threads of the main process "
                                          "[default: the preset's]"),
) -> None:
    """Behaviour cloning with attentive probing: success rate per task, mean over tasks."""
    if ctx.invoked_subcommand is not None:
        return
    import json

    from evals.manipulation.demos import load_suite_demos, selected_suites, tasks_by_suite  # start-up: torch
    from evals.manipulation.presets import load_preset  # start-up: torch (the config lives with the trainer)
    from evals.manipulation.train import evaluate_manipulation  # start-up: torch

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
        from evals.manipulation.state import ENCODER, evaluate_state_oracle, summary_lines  # start-up: torch

        summary = evaluate_state_oracle(demo_sets, config, out, workers=workers, envs_per_worker=envs_per_worker,
                                        device=device)
        summary_path = out / ENCODER / "summary.json"
        summary_path.parent.mkdir(parents=True, exist_ok=True)
        summary_path.write_text(json.dumps({"schema": "slotmim-eval/manipulation-summary/v1", "encoder": ENCODER,
                                            "preset": config.preset, **summary}, indent=1) + "\n")
        for line in summary_lines(summary, out / ENCODER):
            typer.echo(line)
        return
    from evals.manipulation.rollout import RolloutError  # start-up: PIL (the frame codec) and multiprocessing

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


@friendly
def robot_objectness_command(
    encoder: EncoderOpt,
    catalog: Path = typer.Option(..., help="demo catalog folder (builders build metaworld-demos, or kitchen-demos)"),
    tasks: Optional[str] = typer.Option(None, help="comma-separated task subset"),
    every: int = typer.Option(5, min=1, help="score every N-th step of each demo"),
    demos_per_task: Optional[int] = typer.Option(None, min=1, help="only the first N demos of each task"),
    img_size: int = typer.Option(224, help="encoder input size; frames and masks are resized to it"),
    maps: MapsOpt = "auto",
    fraction: FractionOpt = None,
    batch_size: BatchSizeOpt = 32,
    method: MethodOpt = None,
    pretrain_dataset: PretrainDatasetOpt = None,
    seed: SeedOpt = None,
    out: Optional[Path] = typer.Option(None, help="result JSON [default: runs/evals/robot-objectness-<encoder>.json]"),
    device: DeviceOpt = "cpu",
    threads: ThreadsOpt = None,
) -> None:
    """Jaccard of attention / prototype maps vs MuJoCo masks of the manipulated object and target, on demo frames."""
    from evals.manipulation.robot_objectness import KIND, evaluate_robot_objectness  # start-up: torch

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


@app.command("experts")
@friendly
def experts_command(
    suite: Literal["metaworld", "kitchen", "all"] = typer.Option("all", help="the suites whose experts run"),
    tasks: Optional[str] = typer.Option(None, help="comma-separated task subset [default: every task of the suites]"),
    episodes: int = typer.Option(50, min=1, help="evaluation episodes per task"),
    eval_seed: int = typer.Option(0, help="seed of the evaluation-episode stream (the presets' eval_seed)"),
    workers: int = typer.Option(0, min=0, help="processes, one task each [0: one per core]"),
) -> None:
    """The scripted experts' success per task on the evaluation episodes (physics only), under every rule."""
    import os

    from evals.manipulation.demos import selected_suites, tasks_by_suite  # start-up: torch
    from evals.manipulation.experts import expert_success  # start-up: PIL and multiprocessing (the rollouts)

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
