"""evals.manipulation.rollout's worker protocol on one physics-only worker: an input kind it does not know, a
command it does not know (raised in the worker, one line here), and a worker still busy when the pool closes
(terminated after the timeout)."""

from __future__ import annotations

import time

import pytest

from evals.manipulation.frames import FrameCodec
from evals.manipulation.rollout import RolloutError, RolloutPool, evaluation_seeds
from slotmim_core.robots import TaskSpec
from slotmim_core.robots.metaworld import RenderSettings
from tests.helpers.metaworld_demos import HORIZON, SIZE, TASK

SPEC = TaskSpec("metaworld", TASK, "corner", HORIZON, action_repeat=2, success_steps=10)


def test_an_unknown_input_kind_is_refused_before_any_worker_starts():
    with pytest.raises(ValueError) as info:
        RolloutPool(SPEC, RenderSettings(96, 72, resize=SIZE), FrameCodec(), SIZE, workers=1, inputs="pixels")
    assert str(info.value) == "inputs 'pixels': expected frames or state"


def test_unknown_commands_fail_in_the_worker_and_a_busy_worker_is_terminated_on_close():
    pool = RolloutPool(SPEC, RenderSettings(96, 72, resize=SIZE), FrameCodec(), SIZE, workers=1, inputs="state")
    try:
        conn, proc = pool._conns[0], pool._procs[0]
        conn.send(("bogus", None))
        with pytest.raises(RolloutError) as info:
            pool._receive(conn)
        assert str(info.value) == (f"a rollout worker for {TASK} failed: ValueError: unknown rollout command "
                                   "'bogus' (traceback above); no result was written for this run")
        proc.join(timeout=30)
        assert proc.exitcode == 0  # it reported the error and left
    finally:
        pool.close()
    busy = RolloutPool(SPEC, RenderSettings(96, 72, resize=SIZE), FrameCodec(), SIZE, workers=1, inputs="state")
    proc = busy._procs[0]
    busy._conns[0].send(("expert", (evaluation_seeds(TASK, 200),)))  # minutes of expert episodes
    start = time.monotonic()
    busy.close(timeout=0.5)  # its close request waits behind them: terminated
    assert not proc.is_alive() and proc.exitcode != 0 and time.monotonic() - start < 10
    assert busy._procs == busy._conns == []
