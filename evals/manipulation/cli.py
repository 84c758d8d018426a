"""``slotmim-eval manipulation`` (a typer sub-app of :mod:`evals.cli`) and ``slotmim-eval robot-objectness``.

:mod:`evals.cli` adds this app with ``app.add_typer`` and registers ``robot_objectness_command``. This module is
the commands' front (options, help text); each body is the function of the same name in
:mod:`evals.manipulation.commands`, which loads torch and the simulators' rollouts: it is imported when a command
runs, so nothing heavy is imported before then.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import typer

from evals.cli_common import (
    BatchSizeOpt,
    DeviceOpt,
    EncoderOpt,
    FractionOpt,
    MapsOpt,
    MethodOpt,
    PretrainDatasetOpt,
    SeedOpt,
    ThreadsOpt,
    friendly,
)
from slotmim_core.cli import App


def commands():
    """:mod:`evals.manipulation.commands`, the commands' bodies (each command calls its function of the same name)."""
    from evals.manipulation import commands  # start-up time: it loads torch, PIL and the rollouts' processes

    return commands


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
    options = dict(locals())
    del options["ctx"]
    commands().manipulation(**options)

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
    commands().robot_objectness(**locals())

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
    commands().experts(**locals())
