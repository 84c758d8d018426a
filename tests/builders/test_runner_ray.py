"""`--engine ray`: the same plan's shard tasks as Ray tasks on a local instance (`ray.init(num_cpus=2)`,
started once for this module: ~15-20 s on 2 shared cores). Catalog, rejects and every shard byte for
byte equal to the local engine's; resume under Ray and across engines; a task whose worker dies after
writing its shard is retried by Ray without a second copy of the shard."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

from builders import runner, shard_task
from builders.build import BuildOptions, build
from builders.records import LayoutError

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.ray


@pytest.fixture(scope="module")
def ray_local():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # crash_once below runs on the workers
    yield
    ray.shutdown()


def files(build_dir: Path) -> dict[str, bytes]:
    """The bytes a build must reproduce: catalog, rejects and every shard (build.json holds timings)."""
    out = {name: (build_dir / name).read_bytes() for name in ("catalog.parquet", "rejects.parquet")}
    out.update({f"shards/{p.name}": p.read_bytes() for p in sorted((build_dir / "shards").iterdir())})
    return out


def opts(sample_root: Path, out: Path, **kw) -> BuildOptions:
    return BuildOptions(recipe="demo", data_root=sample_root, out=out, shard_size_mb=0.4, check_leakage=False, **kw)


original_run_shard = shard_task.run_shard


def crash_once(task, progress):
    """The shard task, then (first attempt of shard 1 only) the worker dies before its result is sent:
    the shard is on disk, Ray never got the result."""
    result = original_run_shard(task, progress)
    marker = Path(task.parts_dir) / f"crashed-{task.index}"
    if task.index == 1 and not marker.exists():
        marker.touch()
        os._exit(1)
    return result


def nap(seconds: float, progress) -> float:
    time.sleep(seconds)
    return seconds


def test_the_engine_starts_and_stops_its_own_ray_and_cancels_what_is_left():
    """No Ray instance in this process (this test runs before the module's `ray_local`): the engine starts a
    local one and shuts it down when done; a caller that stops reading early cancels the task still running."""
    if ray.is_initialized():
        pytest.skip("a Ray instance already runs in this process (run this test first)")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # nap runs on the workers
    results = runner.RayEngine().map(nap, [0.0, 60.0])  # no on_progress: results only
    t0 = time.monotonic()
    assert next(results) == 0.0 and ray.is_initialized()
    results.close()  # the caller stops: the 60 s task is cancelled, the engine's Ray is stopped
    assert not ray.is_initialized() and time.monotonic() - t0 < 50


def test_ray_engine_equals_local_byte_for_byte_resumes_and_retries(ray_local, sample_root, tmp_path):
    local = build(opts(sample_root, tmp_path / "local", workers=1))  # serial: no pool to start
    reference = files(tmp_path / "local" / "demo")
    assert len(local["shards"]) >= 10

    seen: list[int] = []
    via_ray = build(opts(sample_root, tmp_path / "ray", engine="ray"), reporter=Progress(seen))
    assert files(tmp_path / "ray" / "demo") == reference
    assert via_ray["plan_digest"] == local["plan_digest"] and via_ray["engine"] == "ray"
    assert sum(seen) == local["images"] + sum(local["rejects"].values())  # progress reached the driver

    # A killed driver: some shards finished, no catalog. A rerun under Ray, and one with the local
    # engine, finish the same build.
    for engine in ("ray", "processes"):
        build_dir = tmp_path / "ray" / "demo"
        for marker in ("catalog.parquet", "build.json"):
            (build_dir / marker).unlink()
        for i in (0, 3, 4):
            (build_dir / ".build" / "parts" / f"{i:06d}.parquet").unlink()
        resumed = build(opts(sample_root, tmp_path / "ray", engine=engine, workers=2))
        assert resumed["resumed_shards"] == len(local["shards"]) - 3
        assert files(build_dir) == reference

    # A worker dying after writing shard 1: Ray runs the task again; one result per shard, same bytes.
    (tmp_path / "retry").mkdir()
    shard_task.run_shard = crash_once
    try:
        retried = build(opts(sample_root, tmp_path / "retry", engine="ray"))
    finally:
        shard_task.run_shard = original_run_shard
    assert (tmp_path / "retry" / "demo" / ".build" / "parts" / "crashed-1").exists()
    assert [s["name"] for s in retried["shards"]] == [s["name"] for s in local["shards"]]
    assert files(tmp_path / "retry" / "demo") == reference


class Progress:
    def __init__(self, seen: list[int]):
        self.seen = seen

    def phase(self, name, total=None):
        self.seen.clear() if name.startswith("writing") else None

    def advance(self, n):
        self.seen.append(n)

    def done(self):
        pass

    def message(self, text):
        pass


def fail_on_two(x: int, progress) -> int:
    if x == 2:
        raise LayoutError(f"task {x}: bad layout")
    progress(1)
    return x


def test_a_ray_task_exception_reaches_the_caller_as_itself(ray_local):
    """As on the local engines: the task's own exception type and message (not Ray's wrapper), not retried."""
    seen: list[int] = []
    with pytest.raises(LayoutError, match="task 2: bad layout"):
        list(runner.RayEngine().map(fail_on_two, [1, 2], on_progress=seen.append))
    assert sum(seen) <= 1
