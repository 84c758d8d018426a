"""The engines' contract beyond results and progress (tests/test_builders_runner.py): a task's exception reaches
the caller as itself on every local engine (with the worker's traceback as its cause on `processes`), an
exception that cannot be pickled arrives as its type and text, and a worker process that dies ends the run with
a one-line BuildError instead of a hang."""

from __future__ import annotations

import os

import pytest

from builders import runner
from builders.records import BuildError, LayoutError


def fail_on_three(x: int, progress) -> int:
    if x == 3:
        raise LayoutError(f"task {x}: bad layout")
    progress(1)
    return x


class Unpicklable(Exception):
    def __init__(self, handle):
        super().__init__("cannot cross")
        self.handle = handle

    def __reduce__(self):
        raise TypeError("not picklable")


def raise_unpicklable(x: int, progress) -> int:
    raise Unpicklable(lambda: x)


def die_on_two(x: int, progress) -> int:
    if x == 2:
        os._exit(7)
    return x


@pytest.mark.parametrize("engine", ["serial", "processes"])
def test_a_task_exception_reaches_the_caller_as_itself(engine):
    with pytest.raises(LayoutError, match="task 3: bad layout") as info:
        list(runner.run(fail_on_three, [1, 2, 3, 4], workers=2, engine=engine))
    if engine == "processes":
        assert "fail_on_three" in str(info.value.__cause__)  # the worker's traceback, as a Pool gives it


def test_an_unpicklable_exception_arrives_as_its_type_and_text():
    with pytest.raises(RuntimeError, match="Unpicklable: cannot cross"):
        list(runner.run(raise_unpicklable, [1, 2], workers=2, engine="processes"))


def test_a_dead_worker_is_a_build_error_not_a_hang():
    with pytest.raises(BuildError, match=r"a worker process died \(exit code 7\)"):
        list(runner.run(die_on_two, [1, 2], workers=2, engine="processes"))


def test_a_workers_report_of_nothing_leaves_the_shared_count():
    import multiprocessing

    counter = multiprocessing.get_context("spawn").Value("q", 0)
    report = runner._SharedCount(counter)
    report(0)
    assert counter.value == 0
    report(3)
    report(2)
    assert counter.value == 5


def test_a_task_function_that_cannot_reach_the_workers_starts_none():
    """The spawned workers get the task function by pickling: a lambda fails before any worker starts, and the
    engine's clean-up has no process to wait for (none was started)."""
    import multiprocessing
    import pickle

    with pytest.raises((AttributeError, pickle.PicklingError), match="pickle"):
        list(runner.run(lambda x, progress: x, [1, 2], workers=2, engine="processes"))
    assert multiprocessing.active_children() == []
