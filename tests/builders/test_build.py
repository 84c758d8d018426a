"""A build loses nothing: a finished build stays until its replacement is finished, one build per folder at a
time, plan.json that a crash cut short is not trusted, changed input files are redone, disk full is one line."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from tests.helpers import BIN, run_cli


def _cmd(sample_root, out, *extra):
    return [str(BIN / "builders"), "build", "demo", "--data-root", str(sample_root), "--out", str(out),
            "--workers", "1", "--shard-size-mb", "0.1", "--no-check-leakage", *extra]


def _count(out) -> int:
    proc = run_cli("query", "SELECT count(*) AS n FROM demo", "--out", str(out), "--format", "csv")
    return int(proc.stdout.split()[1])


def _wait_for(predicate, timeout=120.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def _parts(folder: Path) -> int:
    parts = folder / ".build" / "parts"
    return len(list(parts.glob("*[0-9].parquet"))) if parts.exists() else 0


def test_killed_rebuild_with_other_parameters_keeps_the_finished_build(sample_root, tmp_path):
    out = tmp_path / "out"
    subprocess.run(_cmd(sample_root, out), check=True, capture_output=True)
    before = pq.read_table(out / "demo" / "catalog.parquet").to_pylist()
    assert len(before) == 360
    proc = subprocess.Popen(_cmd(sample_root, out, "--size", "200"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    staging = out / ".demo.staging"
    assert _wait_for(lambda: _parts(staging) >= 1), "the new build works in a staging folder"
    os.killpg(proc.pid, signal.SIGSTOP)  # frozen mid-build (workers too), so it cannot finish while we look
    assert staging.exists(), "the new build had not finished yet"
    assert _count(out) == 360  # the finished build is still queryable while the new one runs
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert pq.read_table(out / "demo" / "catalog.parquet").to_pylist() == before  # untouched by the killed run
    assert run_cli("verify", "demo", "--out", str(out)).returncode == 0
    rerun = run_cli(*_cmd(sample_root, out, "--size", "200")[1:])
    assert "resuming" in rerun.stderr  # the staging folder is resumed, not started over
    assert _count(out) == 200 and not staging.exists() and not list(out.glob(".demo.old-*"))
    run_cli("verify", "demo", "--out", str(out))


def test_two_builds_of_one_folder(sample_root, tmp_path):
    out = tmp_path / "out"
    first = subprocess.Popen(_cmd(sample_root, out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    assert _wait_for(lambda: _parts(out / "demo") >= 1)
    second = subprocess.run(_cmd(sample_root, out), capture_output=True, text=True, timeout=120)
    err = " ".join(second.stderr.split())
    assert second.returncode == 2 and f"is being built by process {first.pid}" in err and "Traceback" not in err
    assert first.wait(timeout=300) == 0, first.stderr.read()
    assert _count(out) == 360 and not list(out.rglob("*.tmp-*"))
    run_cli("verify", "demo", "--out", str(out))


def test_a_cut_plan_json_and_dead_temps_are_not_trusted(sample_root, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(_cmd(sample_root, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    assert _wait_for(lambda: _parts(out / "demo") >= 2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    (out / "demo" / ".build" / "plan.json").write_bytes(b"")  # what a crash on a full disk left
    from slotmim_core.atomic import pid_alive

    dead = next(pid for pid in range(4_000_000, 4_001_000) if not pid_alive(pid))
    stray = out / "demo" / "shards" / f".000007.tar.tmp-{dead}"
    stray.write_bytes(b"half a shard")
    rerun = run_cli(*_cmd(sample_root, out)[1:])
    assert "starting over" in rerun.stderr and not stray.exists()
    assert _count(out) == 360
    run_cli("verify", "demo", "--out", str(out))


def test_a_changed_input_file_redoes_its_shard(sample_root, tmp_path):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(sample_root, data)
    out = tmp_path / "out"
    subprocess.run(_cmd(data, out), check=True, capture_output=True)
    rows = pq.read_table(out / "demo" / "catalog.parquet").to_pylist()
    target = rows[10]
    path = data / "sample" / target["source_path"]
    from PIL import Image
    Image.new("RGB", (200, 150), (250, 10, 10)).save(path, "JPEG")  # same name, other picture
    rerun = run_cli(*_cmd(data, out)[1:])
    info = json.loads((out / "demo" / "build.json").read_text())
    assert info["resumed_shards"] == len(info["shards"]) - 1, rerun.stderr  # exactly its shard is redone
    new = {r["id"]: r for r in pq.read_table(out / "demo" / "catalog.parquet").to_pylist()}
    assert new[target["id"]]["sha256"] != target["sha256"] and new[target["id"]]["width"] == 200
    assert all(new[r["id"]]["sha256"] == r["sha256"] for r in rows if r["id"] != target["id"])
    run_cli("verify", "demo", "--out", str(out))


@pytest.mark.parametrize("code, message", [(errno.ENOSPC, "no space left on"), (errno.EROFS, "cannot write")])
def test_disk_full_and_read_only_are_one_line(sample_root, tmp_path, monkeypatch, code, message):
    from builders import shards
    from builders.build import BuildError, BuildOptions, build

    def full(self, *args, **kwargs):
        raise OSError(code, os.strerror(code), str(self.path))

    monkeypatch.setattr(shards.ShardWriter, "add", full)
    with pytest.raises(BuildError, match=message) as info:
        build(BuildOptions(recipe="demo", data_root=sample_root, out=tmp_path, workers=1, check_leakage=False))
    assert "\n" not in str(info.value) and ".tar" in str(info.value)
    assert not (tmp_path / "demo" / "build.json").exists()


def _tree_digest(folder: Path) -> dict:
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("sig", [signal.SIGSTOP, signal.SIGKILL])
def test_rerun_after_an_input_changed_never_rewrites_the_live_build(sample_root, tmp_path, sig):
    """Issue 26 item 2: same parameters, changed input files: the shards to redo are written in the staging
    folder and swapped in as a whole; frozen or killed in the window, the live build is the old one, intact."""
    import shutil

    from PIL import Image

    data = tmp_path / "data"
    shutil.copytree(sample_root, data)
    out = tmp_path / "out"
    subprocess.run(_cmd(data, out), check=True, capture_output=True)
    live = out / "demo"
    rows = pq.read_table(live / "catalog.parquet").to_pylist()
    shards = sorted({r["shard"] for r in rows})
    assert len(shards) >= 3
    changed = [next(r for r in rows if r["shard"] == s) for s in (shards[0], shards[-1])]
    for i, row in enumerate(changed):  # same names, other pictures: the first and the last shard are redone
        Image.new("RGB", (200, 150), (250, 10 + i, 10)).save(data / "sample" / row["source_path"], "JPEG")
    before = _tree_digest(live)
    first_ino = (live / "shards" / shards[0]).stat().st_ino
    proc = subprocess.Popen(_cmd(data, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:  # a failed assertion must not leave the rerun frozen (SIGSTOP) for ever

        def rewritten():  # a new tar of the first shard exists, wherever the rerun writes it
            return any(p.stat().st_ino != first_ino for p in out.glob(f"*demo*/shards/{shards[0]}"))

        assert _wait_for(rewritten), "the rerun redoes the changed shard"
        os.killpg(proc.pid, sig)  # in the window: the first shard is rewritten, the last one not yet
        if sig == signal.SIGSTOP:
            assert proc.poll() is None, "the rerun had not finished yet"
        assert _tree_digest(live) == before, "the live build was partly rewritten"
        assert _count(out) == 360
        assert run_cli("verify", "demo", "--out", str(out), check=False).returncode == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert _tree_digest(live) == before
    rerun = run_cli(*_cmd(data, out)[1:])
    assert "resuming" in rerun.stderr
    new = {r["id"]: r for r in pq.read_table(live / "catalog.parquet").to_pylist()}
    assert all(new[r["id"]]["width"] == 200 for r in changed)
    assert not (out / ".demo.staging").exists() and not list(out.glob(".demo.old-*"))
    run_cli("verify", "demo", "--out", str(out))


def test_disk_full_without_a_file_name_names_the_build_folder_and_its_mount(sample_root, tmp_path, monkeypatch):
    """Issue 26 item 12: an ENOSPC that carries no file name named the cwd's mount ("the output folder")."""
    from builders import shards
    from builders.build import BuildError, BuildOptions, build
    from slotmim_core.atomic import mount_point

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(shards.ShardWriter, "add", full)
    monkeypatch.chdir("/")
    out = tmp_path / "out"
    with pytest.raises(BuildError) as info:
        build(BuildOptions(recipe="demo", data_root=sample_root, out=out, workers=1, check_leakage=False,
                           engine="serial"))
    assert f"no space left on {mount_point(out)} writing {out / 'demo'}" in str(info.value)


def _recipe(tmp_path: Path, text: str, name: str = "r.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_recover_swap_finishes_or_undoes_an_interrupted_swap(tmp_path):
    from builders.build import recover_swap, staging_dir

    final = tmp_path / "demo"
    old = tmp_path / ".demo.old-123"
    # Crash after the old build was moved aside, the new one complete in staging: the swap is finished.
    old.mkdir()
    (old / "build.json").write_text("old")
    staging_dir(final).mkdir()
    (staging_dir(final) / "build.json").write_text("new")
    recover_swap(final)
    assert (final / "build.json").read_text() == "new" and not old.exists() and not staging_dir(final).exists()
    # Crash with staging incomplete: the previous build is put back.
    os.rename(final, old)
    staging_dir(final).mkdir()
    recover_swap(final)
    assert (final / "build.json").read_text() == "new" and not old.exists() and staging_dir(final).exists()
    # An old build left beside a finished one is deleted.
    (tmp_path / ".demo.old-7").mkdir()
    recover_swap(final)
    assert not (tmp_path / ".demo.old-7").exists() and (final / "build.json").is_file()


def test_writing_errors_keep_other_os_errors():
    import errno

    from builders.build import BuildError, _writing_errors

    with pytest.raises(BuildError, match=r"cannot write /x/y \(Read-only file system\)"):
        with _writing_errors(Path("/x")):
            raise OSError(errno.EROFS, "Read-only file system", "/x/y")
    with pytest.raises(FileNotFoundError):
        with _writing_errors(Path("/x")):
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", "/x/y")


def test_build_refuses_bad_shard_size_unknown_split_and_an_empty_tree(tmp_path):
    from builders.build import BuildError, BuildOptions, build

    with pytest.raises(BuildError, match=r"--shard-size-mb must be positive and at most 1,000,000 \(1 TB\), got 0"):
        build(BuildOptions("demo", tmp_path, tmp_path / "out", shard_size_mb=0))
    recipe = _recipe(tmp_path, 'name = "tiny"\n[[components]]\nsource = "imagenet"\nsplits = ["test"]\n', "tiny.toml")
    with pytest.raises(BuildError, match=r"source imagenet has no split 'test' \(splits: train, val\)"):
        build(BuildOptions(str(recipe), tmp_path, tmp_path / "out"))
    (tmp_path / "imagenet" / "train" / "n01440764").mkdir(parents=True)  # a class folder with no images
    recipe.write_text('name = "tiny"\n[[components]]\nsource = "imagenet"\nsplits = ["train"]\n')
    with pytest.raises(BuildError, match=f"recipe tiny: no images found under {tmp_path}"):
        build(BuildOptions(str(recipe), tmp_path, tmp_path / "out", workers=1))
    assert not (tmp_path / "out" / "tiny").exists()


def test_build_refuses_when_decontamination_removes_every_image(tmp_path):
    from builders.build import BuildError, BuildOptions, build
    from builders.sample_data import render_scene

    rng = np.random.default_rng(0)
    for split, n in (("train", 1), ("val", 3)):
        (tmp_path / "imagenet" / split / "n01440764").mkdir(parents=True)
        for i in range(n):
            Image.fromarray(render_scene(rng, 48, 40, 1)[0]).save(
                tmp_path / "imagenet" / split / "n01440764" / f"{split}_{i}.JPEG", quality=85)
    recipe = _recipe(tmp_path, 'name = "valonly"\n[[components]]\nsource = "imagenet"\nsplits = ["val"]\n')
    # Every image of imagenet/val is an image of the imagenet-val evaluation set: decontaminating drops all.
    with pytest.raises(BuildError, match="recipe valonly: every image was removed as a duplicate or evaluation"):
        build(BuildOptions(str(recipe), tmp_path, tmp_path / "out", workers=1, decontaminate=True))
    assert not (tmp_path / "out" / "valonly" / "build.json").exists()


def test_a_missing_data_root_with_a_source_that_does_not_exist(tmp_path):
    """Whether a recipe builds without raw data is asked of its sources; a source name that does not exist needs
    raw data as far as the data root check knows (the unknown name is refused once a data root is there)."""
    from builders.build import BuildError, BuildOptions, build

    recipe = tmp_path / "typo.toml"
    recipe.write_text('name = "typo"\n[[components]]\nsource = "imagenett"\n')
    with pytest.raises(BuildError, match=f"data root {tmp_path / 'none'} does not exist; pass --data-root DIR"):
        build(BuildOptions(recipe=str(recipe), data_root=tmp_path / "none", out=tmp_path / "out", workers=1))
    (tmp_path / "data").mkdir()
    with pytest.raises(BuildError, match="imagenett"):
        build(BuildOptions(recipe=str(recipe), data_root=tmp_path / "data", out=tmp_path / "out", workers=1))
    assert not (tmp_path / "out" / "typo").exists()
