"""slotmim_core.atomic: process liveness for lock files."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from safetensors.torch import save_file

from slotmim_core import atomic
from slotmim_core.atomic import pid_alive


def test_pid_alive_non_positive_pids():
    assert pid_alive(0) is False and pid_alive(-5) is False


def test_atomic_write_leaves_old_or_new_never_partial(tmp_path):
    target = tmp_path / "plan.json"
    atomic.write_json_atomic(target, {"a": 1})
    assert target.read_text() == '{\n  "a": 1\n}\n'

    class Boom(Exception):
        pass

    with pytest.raises(Boom):
        with atomic.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise Boom
    assert target.read_text() == '{\n  "a": 1\n}\n'  # old content kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.json"]  # temp removed
    with pytest.raises(ValueError):
        atomic.write_json_atomic(target, {"x": float("nan")})  # NaN is not JSON
    assert target.read_text() == '{\n  "a": 1\n}\n'


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_atomic_files_follow_the_umask_like_open(tmp_path, umask):
    """Issue 24 item 11: files landed by atomic_path get 0o666 & ~umask, also when the writer made its temporary
    0o600 (safetensors' save_file does), so collaborators can read checkpoints and exports."""
    previous = os.umask(umask)
    try:
        assert atomic.current_umask() == umask
        plain = tmp_path / "plain.txt"
        with open(plain, "w") as f:
            f.write("x")
        written = atomic.write_atomic(tmp_path / "a.json", "{}")
        with atomic.atomic_path(tmp_path / "w.safetensors") as tmp:
            save_file({"a": torch.zeros(1)}, str(tmp))
            assert os.stat(tmp).st_mode & 0o777 == 0o600  # what the writer itself makes
    finally:
        os.umask(previous)
    want = 0o666 & ~umask
    assert os.stat(plain).st_mode & 0o777 == want
    assert os.stat(written).st_mode & 0o777 == want
    assert os.stat(tmp_path / "w.safetensors").st_mode & 0o777 == want


def test_stale_temps_of_dead_processes_are_swept(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".last.pt.tmp-{dead_pid}"
    live = tmp_path / f".last.pt.tmp-{os.getpid()}"
    other = tmp_path / "keep.txt"
    for p in (stale, live, other):
        p.write_text("x")
    assert atomic.sweep_stale_temps(tmp_path) == [stale]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name])


def test_fsync_dir_of_a_missing_folder_or_one_that_cannot_be_synced(tmp_path):
    """Nothing raised, nothing made: a folder gone before its rename is synced, a file system whose folders
    refuse fsync (procfs answers EINVAL)."""
    atomic.fsync_dir(tmp_path / "gone")
    with pytest.raises(OSError):  # what fsync_dir meets there, and absorbs
        fd = os.open("/proc", os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    atomic.fsync_dir("/proc")
    assert list(tmp_path.iterdir()) == []


def test_umask_by_setting_reads_it_and_leaves_it():
    previous = os.umask(0o027)
    try:
        assert atomic.umask_by_setting() == 0o027 == atomic.current_umask()
        assert atomic.umask_by_setting() == 0o027  # set back after the read
    finally:
        os.umask(previous)
