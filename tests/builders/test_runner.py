"""The runner's engines (one signature, several engines) and the reader protocol's declared defaults."""

from __future__ import annotations

import pytest

from builders import runner, shard_task
from builders.records import BuildError, Record
from builders.runner import Progress
from builders.sources import get_source, source_names
from builders.sources.base import Source
from slotmim_core.registry import Registry


def square_and_report(x: int, progress) -> int:
    progress(x)  # reported from whatever process runs the task
    return x * x


def absolute(x: int, progress) -> int:
    return abs(x)


@pytest.mark.parametrize("engine", ["serial", "processes", "auto"])
def test_engines_return_every_result_and_carry_progress(engine):
    seen = []
    got = sorted(runner.run(square_and_report, range(1, 8), workers=2, engine=engine, on_progress=seen.append))
    assert got == [x * x for x in range(1, 8)]
    assert sum(seen) == sum(range(1, 8))  # every count arrives, whatever the batching


def test_progress_without_a_sink_goes_nowhere():
    runner.Progress()(5)  # nobody listening: a no-op, not an error


def test_an_engine_registers_under_its_name(monkeypatch):
    class Reversed:
        def __init__(self, workers: int):
            self.workers = workers

        def map(self, fn, tasks, on_progress=None):
            for task in reversed(tasks):
                yield fn(task, runner.Progress(on_progress))

    engines = Registry("engine", error=BuildError)
    engines.add("reversed-test", Reversed, "test")
    monkeypatch.setattr(runner, "ENGINES", engines)
    assert list(runner.run(absolute, [-1, -2, -3], workers=1, engine="reversed-test")) == [3, 2, 1]
    monkeypatch.undo()
    with pytest.raises(BuildError, match="unknown engine 'nope'"):
        runner.run(absolute, [1], workers=1, engine="nope")


def test_unknown_engine_is_a_build_error(tmp_path):
    from builders.build import BuildError, BuildOptions, build

    with pytest.raises(BuildError, match="engine 'nope'"):
        build(BuildOptions(recipe="demo", data_root=tmp_path, out=tmp_path, engine="nope"))
    assert not any(tmp_path.iterdir()), "nothing is written for a bad option"


def test_reader_protocol_is_declared_not_probed():
    kinds = {name: get_source(name).payload_kind for name in source_names()}
    # File readers (the default load) and CC12M (member bytes) are hashed; decoded frames and renders not.
    assert kinds["imagenet"] == kinds["coco"] == kinds["cc12m"] == "bytes"
    assert kinds["ego4d"] == kinds["metaworld"] == "image"
    assert get_source("lvis").top_dirs == ("coco",) and get_source("coco").top_dirs == ("coco",)
    assert not get_source("metaworld").needs_raw_data and get_source("metaworld").seeded_by_build
    assert get_source("imagenet").needs_raw_data and not get_source("imagenet").seeded_by_build

    class Renders(Source):  # overrides load() without a word: taken as decoded images
        name, dirname, splits, default_splits, layout = "renders-test", "", ("a",), ("a",), "-"

        def load(self, root, records):
            yield from ()

    assert Renders.payload_kind == "image" and Source.payload_kind == "bytes"


def test_fresh_reader_keeps_options_not_state():
    src = get_source("objects365", {"version": "v1"})
    src.details["version"] = "v1"
    clone = src.fresh()
    assert type(clone) is type(src) and clone.options == {"version": "v1"} and clone.options is not src.options
    assert clone.details == {}


def test_engines_map_no_tasks_to_nothing_without_starting_workers():
    from builders.runner import ProcessEngine, RayEngine

    calls = []
    assert list(ProcessEngine(2).map(calls.append, [], on_progress=calls.append)) == []
    assert list(RayEngine().map(calls.append, [], on_progress=calls.append)) == []  # ray is not even imported
    assert calls == []


def _rec(i: int | str, source: str = "demo") -> Record:
    rid = f"{source}/{i}"
    return Record(id=rid, source=source, source_split="train", source_path=f"{source}/{i}.jpg")


class _FailingSource:
    """A reader whose third payload raises (a decoder bug, a vanished disk)."""

    dirname = "demo"

    def load(self, root, records):
        from PIL import Image
        for n, rec in enumerate(records):
            if n == 2:
                raise RuntimeError("disk went away")
            yield rec, Image.new("RGB", (8, 8), (n * 40, 0, 0))


def test_a_worker_exception_aborts_its_shard_and_removes_the_temporary(tmp_path):
    (tmp_path / "shards").mkdir()
    (tmp_path / "parts").mkdir()
    task = shard_task.ShardTask(index=0, name=shard_task.shard_name(0), first_key=0,
                                records=[_rec(i) for i in range(4)], readers={"demo": _FailingSource()},
                                data_root=str(tmp_path), max_side=0, quality=90, decode_check=False,
                                shard_dir=str(tmp_path / "shards"), parts_dir=str(tmp_path / "parts"))
    with pytest.raises(RuntimeError, match="disk went away"):
        shard_task.run_shard(task, Progress())
    assert list((tmp_path / "shards").iterdir()) == [] and list((tmp_path / "parts").iterdir()) == []
