"""slotmim_data.atomic: process liveness for lock files."""

from __future__ import annotations

from slotmim_data.atomic import pid_alive


def test_pid_alive_non_positive_pids():
    assert pid_alive(0) is False and pid_alive(-5) is False
