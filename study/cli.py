"""``slotmim-study``: plan, run, status and report a study (data x method x scale -> cells -> report).

    slotmim-study plan STUDY [--out DIR]
    slotmim-study run STUDY [--out DIR] [--only PATTERN] [--executor local|slurm] [--jobs N]
    slotmim-study status STUDY [--out DIR]
    slotmim-study report STUDY [--out DIR]

STUDY is a shipped study's name (``slotmim-study list``) or a path to a ``.toml``; ``--out`` is the study folder
(default ``studies/<name>``). Bad input is one ``error:`` line and exit 2; ``run`` exits 1 when a cell failed.
"""

from __future__ import annotations

import fnmatch
import json
import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from slotmim_core.cli import App

from .cells import Graph, build_graph, cpu_count, gpu_hours
from .config import Study, StudyError, load_study, shipped_studies
from .executors import Display, Outcome, run_local, run_slurm
from .report import make_report
from .state import cell_state, locked, prepare, write_study_json

app = App(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
          help="Run the study: pre-training data x method x scale -> objectness and manipulation, resumable, "
               "on this machine or a SLURM cluster.")
out_console = Console(width=None if Console().is_terminal else 160)
err = Console(stderr=True)

StudyArg = typer.Argument(..., help="a shipped study (slotmim-study list) or a path to a study .toml")
OutOpt = typer.Option(None, "--out", help="study folder [default: studies/<name>]")


def _open(study_arg: str, out: Optional[Path]) -> tuple[Study, Path, Graph]:
    study = load_study(study_arg)
    study_dir = (out or Path("studies") / study.name).resolve()
    return study, study_dir, build_graph(study, study_dir)


def _cost_text(value: float | None, unit: str) -> str:
    if value is None:
        return "?"
    if value == 0:
        return "-"
    return f"{value:,.0f} {unit}"


def _states(study_dir: Path, graph: Graph) -> dict[str, tuple[str, str]]:
    return {key: cell_state(study_dir, cell) for key, cell in graph.cells.items()}


STATE_STYLE = {"done": "green", "stale": "yellow", "todo": "cyan"}


@app.command("list")
def list_command() -> None:
    """The shipped studies."""
    for name, path in shipped_studies().items():
        study = load_study(str(path))
        out_console.print(f"{name:24s} {study.description}", highlight=False)


@app.command("plan")
def plan_command(study_arg: str = StudyArg, out: Optional[Path] = OutOpt) -> None:
    """The cell graph (what, depends on, state, cost) and the study's total cost, before anything runs."""
    study, study_dir, graph = _open(study_arg, out)
    states = _states(study_dir, graph)
    table = Table(title=f"study {study.name}: {len(graph.cells)} cells ({study_dir})", title_justify="left")
    for col in ("cell", "depends on", "state", "cost"):
        table.add_column(col, overflow="fold")
    for key, cell in graph.cells.items():
        state, note = states[key]
        deps = ", ".join(cell.deps) if len(cell.deps) <= 2 else f"{cell.deps[0]} +{len(cell.deps) - 1}"
        alias = f" (= {', '.join(cell.aliases)})" if cell.aliases else ""
        table.add_row(escape(key + alias), escape(deps), f"[{STATE_STYLE[state]}]{state}[/]"
                      + (f" [dim]{escape(note)}[/]" if note else ""), _cost_text(cell.cost, cell.cost_unit))
    out_console.print(table)
    print_totals(study, graph, states)


def totals(study: Study, graph: Graph) -> dict:
    train = [c for c in graph.cells.values() if c.kind == "train"]
    evals = [c for c in graph.cells.values() if c.kind == "eval"]
    passes = sum(c.cost or 0 for c in train)
    unknown = sum(1 for c in train if c.cost is None)
    rate = study.run.images_per_s_per_gpu
    return {
        "cells": len(graph.cells), "train_cells": len(train), "train_image_passes": passes,
        "train_unknown": unknown, "gpu_hours": gpu_hours(passes, rate), "images_per_s_per_gpu": rate,
        "rate_source": study.run.images_per_s_source or "assumed (no MFU benchmark figure measured)",
        "eval_image_passes": sum(c.cost or 0 for c in evals if c.cost_unit == "image passes"),
        "rollouts": sum(c.cost or 0 for c in evals if c.cost_unit == "rollouts"),
        "build_images": sum(c.cost or 0 for c in graph.cells.values() if c.kind == "build"),
    }


def print_totals(study: Study, graph: Graph, states: dict) -> None:
    t = totals(study, graph)
    counts = {s: sum(1 for v in states.values() if v[0] == s) for s in ("done", "stale", "todo")}
    out_console.print(
        f"cells: {t['cells']} ({counts['done']} done, {counts['stale']} stale, {counts['todo']} todo); "
        f"{t['train_cells']} training runs: {t['train_image_passes']:,.0f} image passes = "
        f"{t['gpu_hours']:,.1f} GPU-hours at {t['images_per_s_per_gpu']:,.0f} images/s per GPU "
        f"[{t['rate_source']}]" + (f" ({t['train_unknown']} runs of unknown size not counted)"
                                  if t["train_unknown"] else ""), highlight=False)
    out_console.print(f"evaluations: {t['eval_image_passes']:,.0f} image passes, {t['rollouts']:,.0f} rollouts; "
                      f"builds: {t['build_images']:,.0f} images", highlight=False)


def _selected(graph: Graph, states: dict, only: Optional[str]) -> list[str]:
    todo = [k for k in graph.cells if states[k][0] != "done"]
    if only is None:
        return todo
    matched = {k for k in graph.cells if fnmatch.fnmatchcase(k, only) or fnmatch.fnmatchcase(k, f"*{only}*")}
    if not matched:
        raise StudyError(f"--only {only!r} matches no cell; `slotmim-study plan` lists them")
    needed = graph.upstream(matched)
    return [k for k in todo if k in needed]


@app.command("run")
def run_command(
    study_arg: str = StudyArg,
    out: Optional[Path] = OutOpt,
    only: Optional[str] = typer.Option(None, "--only", metavar="PATTERN",
                                       help="only cells whose key matches (glob or substring) and what they need"),
    executor: Optional[str] = typer.Option(None, "--executor", help="local or slurm [default: the study's [run]]"),
    jobs: Optional[int] = typer.Option(None, "--jobs", min=1, help="local: cells at a time [default: the study's]"),
    progress: Optional[bool] = typer.Option(None, "--progress/--no-progress",
                                            help="live progress display [default: when stderr is a terminal]"),
) -> None:
    """Run every cell that is not done, in dependency order; a failed cell does not stop independent ones."""
    study, study_dir, graph = _open(study_arg, out)
    executor = executor or study.run.executor
    if executor not in ("local", "slurm"):
        raise StudyError(f"--executor {executor!r}: expected local or slurm")
    jobs = jobs or study.run.jobs
    with locked(study_dir):
        prepare(study_dir)
        states = _states(study_dir, graph)
        keys = _selected(graph, states, only)
        done = {k for k, v in states.items() if v[0] == "done"}
        write_study_json(study_dir, graph)
        if not keys:
            err.print(f"nothing to do: {len(done)} of {len(graph.cells)} cells done ({study_dir})", highlight=False)
            return
        err.print(f"{len(keys)} cells to run ({len(done)} done) with the {executor} executor"
                  + (f", {jobs} at a time, {study.run.threads or max(1, cpu_count() // jobs)} threads each"
                     if executor == "local" else "") + f" -> {study_dir}", highlight=False)
        start = time.time()
        with Display(len(keys), progress) as display:
            if executor == "local":
                outcome = run_local(study_dir, graph, keys, study.run, jobs, display, done)
            else:
                outcome = run_slurm(study_dir, graph, keys, study.run, display, done)
        seconds = time.time() - start
        write_study_json(study_dir, graph, {"last_run": {"executor": executor, "seconds": round(seconds, 1),
                                                         "ran": len(keys), "ok": outcome.ok}})
    _summary(outcome, seconds, study_dir)
    if not outcome.ok:
        raise typer.Exit(1)


def _summary(outcome: Outcome, seconds: float, study_dir: Path) -> None:
    err.print(f"{len(outcome.done)} done, {len(outcome.failed)} failed, {len(outcome.blocked)} not run "
              f"in {seconds:.0f} s; state: {study_dir / 'study.json'}", highlight=False)


@app.command("status")
def status_command(study_arg: str = StudyArg, out: Optional[Path] = OutOpt) -> None:
    """Each cell's state and timing in the study folder."""
    study, study_dir, graph = _open(study_arg, out)
    states = _states(study_dir, graph)
    if study_dir.is_dir():
        write_study_json(study_dir, graph)
    recorded = {}
    try:
        recorded = {c["key"]: c for c in json.loads((study_dir / "study.json").read_text())["cells"]}
    except (OSError, ValueError, KeyError):
        pass
    table = Table(title=f"study {study.name} ({study_dir})", title_justify="left")
    for col in ("cell", "state", "seconds", "finished"):
        table.add_column(col, overflow="fold")
    for key in graph.cells:
        state, note = states[key]
        rec = recorded.get(key, {})
        table.add_row(escape(key), f"[{STATE_STYLE[state]}]{state}[/]" + (f" [dim]{escape(note)}[/]" if note else ""),
                      f"{rec['seconds']:.0f}" if rec.get("seconds") is not None else "",
                      rec.get("finished") or "")
    out_console.print(table)
    counts = {s: sum(1 for v in states.values() if v[0] == s) for s in ("done", "stale", "todo")}
    out_console.print(f"{counts['done']} done, {counts['stale']} stale, {counts['todo']} todo of {len(graph.cells)}",
                      highlight=False)


@app.command("report")
def report_command(study_arg: str = StudyArg, out: Optional[Path] = OutOpt) -> None:
    """slotmim-eval's report over the study's results (+ the success-vs-scale plot with several scales)."""
    study, study_dir, graph = _open(study_arg, out)
    summary = make_report(study_dir, graph)
    out_console.print(f"{summary['num_records']} records from {summary['num_files']} files -> {summary['markdown']}",
                      highlight=False)
    for line in summary["notes"]:
        out_console.print(line, highlight=False)
    out_console.print(f"browse: builders serve --results {study_dir / 'report'}", highlight=False)


def main() -> None:
    app()
