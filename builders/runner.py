"""Where stage work runs: one signature, several engines (the model is img2dataset's `distributor.py`; what
one shard's work is lives apart, in `shard_task.py`).

    for result in runner.run(fn, tasks, workers=8, on_progress=advance):
        ...

`fn` is a module-level function `fn(task, progress)` of one picklable task; results come back in completion
order. `progress(n)` reports n items done, whatever process the task runs in: each engine hands its task a
`progress` that carries the counts to `on_progress` in the calling process. Engines (`ENGINES`, a
`slotmim_core.registry.Registry`):

* `serial`: in the calling process (one worker, one task, or a pool that would cost more to start
  than it saves);
* `processes`: up to `workers` spawned worker processes (spawn, not fork: workers start without the
  parent's threads and locks). Ctrl-C reaches the whole process group; workers ignore it and the
  calling process ends them.
* `ray`: Ray tasks, one CPU each, on a Ray cluster (or a local Ray instance); see `RayEngine` and
  docs/distributed.md.

"local" names the default choice (serial or processes). Another engine (a cluster scheduler) is one more
entry, `ENGINES.add(name, cls, description)`: a class constructed with `workers` (and the keyword options
`run` is given) whose `map(fn, tasks, on_progress)` yields the results.
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.pool
import pickle
import queue
import signal
from collections.abc import Callable, Iterable, Iterator

from slotmim_core.extras import require
from slotmim_core.registry import Registry

from .records import BuildError

ProgressFn = Callable[[int], None]


class Progress:
    """A task's `progress`: `progress(n)` passes n > 0 on to `sink` (none: counts go nowhere)."""

    def __init__(self, sink: ProgressFn | None = None):
        self.sink = sink

    def __call__(self, n: int) -> None:
        if n and self.sink is not None:
            self.sink(n)


class _SharedCount:
    """A worker process's `progress`: adds to a counter shared with the calling process, which relays it."""

    def __init__(self, counter):
        self.counter = counter

    def __call__(self, n: int) -> None:
        if n:
            with self.counter.get_lock():
                self.counter.value += n


ENGINES: Registry[type] = Registry("engine", error=BuildError)


@ENGINES.register("serial", "in the calling process")
class SerialEngine:
    name = "serial"

    def __init__(self, workers: int = 1):
        self.workers = 1

    def map(self, fn: Callable, tasks: list, on_progress: ProgressFn | None = None) -> Iterator:
        progress = Progress(on_progress)
        for task in tasks:
            yield fn(task, progress)


def _worker(fn: Callable, todo, done, counter) -> None:
    """A worker process: runs fn on tasks from `todo` until None, sending ("ok", result) or ("error", exception)
    to `done`. Ctrl-C signals the whole process group; only the calling process handles it (it ends the
    workers): a worker dying of KeyboardInterrupt would print a traceback for nothing."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    progress = _SharedCount(counter)
    while (task := todo.get()) is not None:
        try:
            done.put(("ok", fn(task, progress)))
        except BaseException as exc:  # the calling process raises it
            try:
                pickle.dumps(exc)
            except Exception:  # an exception that cannot cross processes: its type and text do
                exc = RuntimeError(f"{type(exc).__name__}: {exc}")
            # raised in the calling process with the worker's traceback as its cause, as a Pool does
            done.put(("error", multiprocessing.pool.ExceptionWithTraceback(exc, exc.__traceback__)))
            return


@ENGINES.register("processes", "a pool of spawned worker processes on this machine")
class ProcessEngine:
    name = "processes"
    poll_s = 0.2

    def __init__(self, workers: int):
        self.workers = max(1, workers)

    def map(self, fn: Callable, tasks: list, on_progress: ProgressFn | None = None) -> Iterator:
        if not tasks:
            return
        ctx = mp.get_context("spawn")
        counter = ctx.Value("q", 0)
        todo, done = ctx.Queue(), ctx.Queue()
        n = min(self.workers, len(tasks))
        for task in tasks:
            todo.put(task)
        for _ in range(n):
            todo.put(None)
        procs = [ctx.Process(target=_worker, args=(fn, todo, done, counter), daemon=True) for _ in range(n)]
        seen = 0

        def relay() -> None:
            nonlocal seen
            now = counter.value
            if on_progress is not None and now != seen:
                on_progress(now - seen)
            seen = now

        try:
            for proc in procs:
                proc.start()
            left = len(tasks)
            while left:
                try:
                    kind, value = done.get(timeout=self.poll_s)
                except queue.Empty:
                    relay()
                    dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
                    if dead and done.empty():
                        raise BuildError(f"a worker process died (exit code {dead[0]}); rerun the build: "
                                         "finished shards are kept") from None
                    continue
                relay()
                if kind == "error":
                    raise value
                left -= 1
                yield value
            relay()
        finally:
            for proc in procs:
                if proc.is_alive():
                    proc.terminate()
            for proc in procs:
                if proc.pid is not None:
                    proc.join()
            todo.cancel_join_thread()
            done.cancel_join_thread()


def _ray_task(fn: Callable, task):
    """Runs on a Ray worker: fn(task, progress), and the items it reported, returned with the result (the
    driver advances its progress as results arrive; an attempt that dies adds nothing)."""
    done = 0

    def count(n: int) -> None:
        nonlocal done
        done += n

    return fn(task, count), done


@ENGINES.register("ray", "Ray tasks, one CPU each, on a Ray cluster or a local Ray instance")
class RayEngine:
    """Tasks as Ray tasks (one CPU each) on the Ray cluster at `address`: None connects to the cluster
    named by RAY_ADDRESS, else uses the Ray instance this process already started, else starts a local
    one (and stops it when done). "auto" finds a cluster started with `ray start` on this node.

    Results come back to the calling process (the driver), which merges them as it would local ones.
    A task whose worker process or node dies is run again by Ray (`max_retries`); the shard task
    writes under fixed names (temporary name, then rename), so a second attempt rewrites the same shard
    and the driver gets one result per task. An exception raised by the task itself is not retried: it
    ends the run with that exception, as on the local engines. Every node must see the data root and
    the output folder at the same paths (a shared file system) and import this package."""

    name = "ray"
    max_retries = 3
    poll_s = 0.2

    def __init__(self, workers: int = 0, address: str | None = None):
        self.workers = workers  # unused: the cluster's CPUs set the parallelism
        self.address = address

    def map(self, fn: Callable, tasks: list, on_progress: ProgressFn | None = None) -> Iterator:
        if not tasks:
            return
        ray = require("ray", "--engine ray", "ray")
        started = not ray.is_initialized()
        if started:
            ray.init(address=self.address, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
        pending: list = []
        try:
            remote = ray.remote(_ray_task).options(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)
            fn_ref = ray.put(fn)
            pending = [remote.remote(fn_ref, task) for task in tasks]
            while pending:
                done, pending = ray.wait(pending, num_returns=len(pending), timeout=self.poll_s)
                for ref in done:
                    try:
                        result, n = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:
                        raise exc.as_instanceof_cause() from None  # the task's own exception type
                    if on_progress is not None and n:
                        on_progress(n)
                    yield result
        finally:
            for ref in pending:  # an error or Ctrl-C on the driver: stop what is still queued or running
                ray.cancel(ref, force=True)
            if started:
                ray.shutdown()


def run(fn: Callable, tasks: Iterable, *, workers: int, engine: str = "auto",
        on_progress: ProgressFn | None = None, **engine_options) -> Iterator:
    """Results of fn(task, progress) for every task, in completion order. engine "auto" (or "local"): serial
    for one worker or one task, else processes. `engine_options` go to the engine (ray: address)."""
    tasks = list(tasks)
    if engine in ("auto", "local"):
        engine = "serial" if workers <= 1 or len(tasks) <= 1 else "processes"
    return ENGINES.get(engine)(workers, **engine_options).map(fn, tasks, on_progress)
