"""Where cells run: ``local`` (child processes, one after another or N at a time, each with its share of the
CPU threads / GPUs) and ``slurm`` (submitit: one job per build, training run and export, with its GPU and node
count from the preset's batch size; each evaluation kind as one array job; dependencies as SLURM
``afterok`` dependencies). Both run :func:`study.work.run_cell` in a process of its own, which writes the cell's
marker; the executor only starts, watches and reports.
"""

from __future__ import annotations

import ctypes
import json
import math
import multiprocessing
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from slotmim_core.extras import require

from .cells import Cell, Graph, cpu_count, data_root_of
from .config import RunSettings, StudyError
from .state import log_path, read_marker
from .work import child_main

console = Console(stderr=True)
POLL_S = 0.5


@dataclass
class Outcome:
    done: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # key -> one line
    blocked: list[str] = field(default_factory=list)  # not run: a dependency failed

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked


class Display:
    """Rich progress: one line per running cell (training cells count their steps) and the overall bar."""

    def __init__(self, total: int, enabled: bool | None = None):
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), console=console, transient=False,
                                 disable=not (console.is_terminal if enabled is None else enabled))
        self.overall = self.progress.add_task("[bold]study", total=total)
        self.tasks: dict[str, int] = {}

    def __enter__(self) -> Display:
        self.progress.start()
        return self

    def __exit__(self, *exc) -> None:
        self.progress.stop()

    def started(self, cell: Cell) -> None:
        total = cell.params.get("steps") if cell.kind == "train" else 1
        self.tasks[cell.key] = self.progress.add_task(cell.key, total=total or 1)

    def poll(self, study_dir: Path, cell: Cell) -> None:
        if cell.kind != "train" or cell.key not in self.tasks:
            return
        step = last_step(study_dir / cell.out / "metrics.jsonl")
        if step is not None:
            self.progress.update(self.tasks[cell.key], completed=step)

    def finished(self, cell: Cell, ok: bool, line: str = "") -> None:
        task = self.tasks.pop(cell.key, None)
        if task is not None:
            self.progress.remove_task(task)
        self.progress.advance(self.overall)
        if ok:
            self.progress.console.print(f"[green]done[/] {cell.key}{line}", highlight=False)
        else:
            self.progress.console.print(f"[bold red]failed[/] {cell.key}: {line}", highlight=False, soft_wrap=True)


def last_step(metrics: Path) -> int | None:
    try:
        with open(metrics, "rb") as f:
            f.seek(max(0, f.seek(0, 2) - 4096))
            lines = [line for line in f.read().decode(errors="replace").splitlines() if line.startswith("{")]
        return int(json.loads(lines[-1])["step"]) if lines else None
    except (OSError, ValueError, KeyError):
        return None


def failure_line(study_dir: Path, key: str, fallback: str) -> str:
    marker = read_marker(study_dir, key) or {}
    error = marker.get("error") if marker.get("state") == "failed" else None
    return f"{error or fallback} (log: {log_path(study_dir, key)})"


def _die_with_parent() -> None:
    """A local child ends when the `run` that started it is killed (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


def _child(*args) -> None:
    _die_with_parent()
    os._exit(child_main(*args))


# ------------------------------------------------------------------------------------------ local

def run_local(study_dir: Path, graph: Graph, keys: list[str], settings: RunSettings, jobs: int,
              display: Display, already_done: set[str]) -> Outcome:
    """Cells in dependency order, up to ``jobs`` at a time; a failure blocks only what depends on it."""
    ctx = multiprocessing.get_context("fork")  # the parent has loaded the libraries; a child starts in ms
    threads = settings.threads or max(1, cpu_count() // jobs)
    gpus = _gpu_list(settings.device)
    outcome = Outcome()
    finished = set(already_done)
    pending = list(keys)
    running: dict[str, tuple[multiprocessing.Process, int | None]] = {}
    free_gpus = list(range(len(gpus)))
    while pending or running:
        for key in list(pending):
            deps = graph.cells[key].deps
            if any(d in outcome.failed or d in outcome.blocked for d in deps):
                pending.remove(key)
                outcome.blocked.append(key)
                display.finished(graph.cells[key], False, "not run: a cell it depends on failed")
                continue
            if len(running) >= jobs or not all(d in finished for d in deps):
                continue
            cell = graph.cells[key]
            slot = free_gpus.pop(0) if gpus else None
            gpu = gpus[slot] if slot is not None else None
            proc = ctx.Process(target=_child, args=(str(study_dir), cell.to_dict(), threads, settings.device, "local",
                                                    str(_data_root(graph)), settings.build_workers, gpu))
            proc.start()
            running[key] = (proc, slot)
            pending.remove(key)
            display.started(cell)
        time.sleep(POLL_S)
        for key, (proc, slot) in list(running.items()):
            cell = graph.cells[key]
            display.poll(study_dir, cell)
            if proc.is_alive():
                continue
            proc.join()
            del running[key]
            if slot is not None:
                free_gpus.append(slot)
            marker = read_marker(study_dir, key) or {}
            if proc.exitcode == 0 and marker.get("state") == "done" and marker.get("digest") == cell.digest:
                finished.add(key)
                outcome.done.append(key)
                display.finished(cell, True, f" ({marker.get('seconds', 0):.0f} s)")
            else:
                why = f"exit code {proc.exitcode}" if proc.exitcode is None or proc.exitcode >= 0 else \
                    f"killed by signal {-proc.exitcode}"
                outcome.failed[key] = failure_line(study_dir, key, why)
                display.finished(cell, False, outcome.failed[key])
    return outcome


def _data_root(graph: Graph) -> Path:
    return data_root_of(graph.study)


def _gpu_list(device: str) -> list[str]:
    if not device.startswith("cuda"):
        return []
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible:
        return [g for g in visible.split(",") if g.strip()]
    try:
        import torch  # only with a CUDA device: the parent need not touch torch otherwise

        return [str(i) for i in range(torch.cuda.device_count())]
    except ImportError:
        return []


# ------------------------------------------------------------------------------------------ slurm

def slurm_main(study_dir: str, cell: dict, threads: int, device: str, data_root: str, build_workers: int) -> int:
    """A SLURM job's function: the distributed environment of a multi-GPU training job, then the cell."""
    import submitit  # the optional slurm extra, present on the node

    env = submitit.JobEnvironment()
    if env.num_tasks > 1:
        submitit.helpers.TorchDistributedEnvironment().export()
    code = child_main(study_dir, cell, threads, device, "slurm", data_root, build_workers)
    if code:
        raise RuntimeError(f"cell {cell['key']} failed (exit {code}); see {log_path(Path(study_dir), cell['key'])}")
    return code


def _submitit():
    return require("submitit", "the slurm executor")  # an optional extra: only this executor needs it


def _queued() -> set[str]:
    """Job ids SLURM still holds (pending or running), as squeue prints them (arrays: 12_3 or 12_[0-3])."""
    try:
        out = subprocess.run(["squeue", "-h", "-o", "%i"], capture_output=True, text=True, timeout=60, check=True)
    except (OSError, subprocess.SubprocessError) as exc:
        raise StudyError(f"squeue failed ({exc}); is SLURM reachable from here?") from None
    return {line.strip() for line in out.stdout.splitlines() if line.strip()}


def _alive(job_id: str, queued: set[str]) -> bool:
    base = job_id.split("_")[0]
    return job_id in queued or any(q == base or q.startswith(f"{base}_[") for q in queued)


def run_slurm(study_dir: Path, graph: Graph, keys: list[str], settings: RunSettings, display: Display,
              already_done: set[str]) -> Outcome:
    submitit = _submitit()
    executor = submitit.AutoExecutor(folder=study_dir / "slurm" / "%j", cluster="slurm")
    threads = settings.threads or settings.cpus_per_task
    data_root = str(_data_root(graph))
    job_of: dict[str, str] = {}
    jobs: dict[str, object] = {}
    wanted = set(keys)

    def base_parameters(cell_kind: str) -> dict:
        params = dict(timeout_min=settings.timeout_min, cpus_per_task=max(threads, settings.cpus_per_task),
                      slurm_additional_parameters={"kill-on-invalid-dep": "yes", **settings.slurm_parameters},
                      name=f"study-{graph.study.name}-{cell_kind}")
        if settings.partition:
            params["slurm_partition"] = settings.partition
        return params

    def dependency(deps: list[str]) -> dict:
        ids = sorted({job_of[d] for d in deps if d in job_of})
        return {"dependency": "afterok:" + ":".join(ids)} if ids else {}

    order = [k for k in graph.cells if k in wanted]
    singles = [k for k in order if graph.cells[k].kind != "eval"]
    arrays: dict[str, list[str]] = {}
    for key in order:
        if graph.cells[key].kind == "eval":
            arrays.setdefault(graph.cells[key].eval_kind, []).append(key)
    for key in singles:  # builds, training runs, exports: one job each, in dependency order
        cell = graph.cells[key]
        params = base_parameters(cell.kind)
        if cell.kind == "train" and settings.device.startswith("cuda"):
            gpus = cell.gpus
            nodes = math.ceil(gpus / settings.gpus_per_node)
            per_node = min(gpus, settings.gpus_per_node)
            params.update(nodes=nodes, gpus_per_node=per_node, tasks_per_node=per_node)
        params["slurm_additional_parameters"] = {**params["slurm_additional_parameters"], **dependency(cell.deps)}
        executor.update_parameters(**params)
        job = executor.submit(slurm_main, str(study_dir), cell.to_dict(), threads, settings.device, data_root,
                              settings.build_workers)
        job_of[key], jobs[key] = str(job.job_id), job
        display.started(cell)
    for kind, members in arrays.items():  # each evaluation kind: one array job after everything it needs
        params = base_parameters(f"eval-{kind}")
        if settings.device.startswith("cuda"):
            params.update(gpus_per_node=1, tasks_per_node=1)
        deps = [d for k in members for d in graph.cells[k].deps]
        params["slurm_additional_parameters"] = {**params["slurm_additional_parameters"], **dependency(deps)}
        executor.update_parameters(**params)
        with executor.batch():
            batch = [(k, executor.submit(slurm_main, str(study_dir), graph.cells[k].to_dict(), threads,
                                         settings.device, data_root, settings.build_workers)) for k in members]
        for key, job in batch:
            job_of[key], jobs[key] = str(job.job_id), job
            display.started(graph.cells[key])
    console.print(f"submitted {len(jobs)} cells as SLURM jobs "
                  f"({len(singles)} jobs, {len(arrays)} array jobs); logs under {study_dir / 'slurm'}")
    outcome = Outcome()
    open_keys = list(jobs)
    while open_keys:
        time.sleep(2 * POLL_S)
        queued = _queued()
        for key in list(open_keys):
            cell = graph.cells[key]
            display.poll(study_dir, cell)
            marker = read_marker(study_dir, key) or {}
            if _alive(job_of[key], queued) and marker.get("state") != "done":
                continue
            if marker.get("state") == "running" and _alive(job_of[key], queued):
                continue
            open_keys.remove(key)
            if marker.get("state") == "done" and marker.get("digest") == cell.digest:
                outcome.done.append(key)
                display.finished(cell, True, f" ({marker.get('seconds', 0):.0f} s, job {job_of[key]})")
            elif marker.get("digest") == cell.digest and marker.get("state") in ("failed", "running"):
                outcome.failed[key] = failure_line(study_dir, key, f"job {job_of[key]} ended before the cell did")
                display.finished(cell, False, outcome.failed[key])
            else:  # never started: SLURM cancelled it because a dependency failed
                outcome.blocked.append(key)
                display.finished(cell, False, f"not run (job {job_of[key]}): a cell it depends on failed")
    return outcome
