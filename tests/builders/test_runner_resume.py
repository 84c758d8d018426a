"""Interruption and determinism: SIGKILL part-way + rerun == uninterrupted; --workers 1 == --workers 2."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pyarrow.parquet as pq

from builders import schemas, shard_task, shards
from tests.helpers import BIN, run_cli

COLUMNS = ["id", "source", "source_split", "source_path", "label", "width", "height", "sha256", "shard",
           "key", "offset", "size"]


def build(sample_root, out, *extra):
    run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--shard-size-mb", "0.4", *extra)
    return out / "demo"


def rows(build_dir: Path):
    return pq.read_table(build_dir / "catalog.parquet", columns=COLUMNS).to_pylist()


def shard_digests(build_dir: Path):
    info = json.loads((build_dir / "build.json").read_text())
    return [(s["name"], s["count"], s["sha256"]) for s in info["shards"]]


def test_workers_do_not_change_the_result(sample_root, tmp_path):
    one = build(sample_root, tmp_path / "w1", "--workers", "1")
    two = build(sample_root, tmp_path / "w2", "--workers", "2")
    assert rows(one) == rows(two)
    assert shard_digests(one) == shard_digests(two)
    assert len(shard_digests(one)) >= 10


def test_sigkill_then_rerun_equals_uninterrupted(sample_root, tmp_path):
    reference = build(sample_root, tmp_path / "ref", "--workers", "2")
    out = tmp_path / "killed"
    cmd = [str(BIN / "builders"), "build", "demo", "--data-root", str(sample_root), "--out", str(out),
           "--shard-size-mb", "0.4", "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    parts = out / "demo/.build/parts"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(parts.glob("*[0-9].parquet")) if parts.exists() else []) < 3:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the runner and its workers, mid-build
    proc.wait()
    done = len(list(parts.glob("*[0-9].parquet")))
    assert done >= 3
    assert not (out / "demo/build.json").exists(), "a killed build must not look complete"
    assert not (out / "demo/catalog.parquet").exists()
    rerun = run_cli(*cmd[1:])
    info = json.loads((out / "demo/build.json").read_text())
    assert info["resumed_shards"] >= 3 and "resuming" in rerun.stderr
    assert rows(out / "demo") == rows(reference)
    assert shard_digests(out / "demo") == shard_digests(reference)
    assert not list((out / "demo").rglob(".*.tmp-*")), "temporary files of the killed run are cleaned up"
    run_cli("verify", "demo", "--out", str(out))


def test_rerun_with_other_parameters_starts_over(sample_root, tmp_path):
    first = build(sample_root, tmp_path, "--workers", "1")
    n_first = len(shard_digests(first))
    run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(tmp_path), "--size", "50",
            "--workers", "1", "--shard-size-mb", "0.4")
    info = json.loads((first / "build.json").read_text())
    assert info["images"] == 50 and info["resumed_shards"] == 0
    assert len(list((first / "shards").glob("*.tar"))) == len(info["shards"]) < n_first


def test_smaller_size_nests_inside_larger(sample_root, tmp_path):
    ids = {}
    for n in (50, 100, 360):
        run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(tmp_path), "--size", str(n),
                "--name", f"demo-{n}", "--workers", "1", "--max-side", "64")
        ids[n] = {r["id"] for r in pq.read_table(tmp_path / f"demo-{n}/catalog.parquet", columns=["id"]).to_pylist()}
    assert len(ids[50]) == 50 and ids[50] < ids[100] < ids[360]
    other_seed = tmp_path / "seed1"
    run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(other_seed), "--size", "50",
            "--seed", "1", "--workers", "1", "--max-side", "64")
    ids_seed1 = {r["id"] for r in pq.read_table(other_seed / "demo/catalog.parquet", columns=["id"]).to_pylist()}
    assert ids_seed1 != ids[50]


def test_ctrl_c_then_rerun_completes(sample_root, tmp_path):
    cmd = [str(BIN / "builders"), "build", "demo", "--data-root", str(sample_root), "--out", str(tmp_path),
           "--shard-size-mb", "0.4", "--workers", "2"]
    # SIGINT at its default disposition: a test run started as a shell's `&` job inherits it ignored
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    parts = tmp_path / "demo/.build/parts"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(parts.glob("*[0-9].parquet")) if parts.exists() else []) < 2:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends to the whole group
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "rerun the same command to resume" in err and "Traceback" not in err
    assert not (tmp_path / "demo/build.json").exists()
    run_cli(*cmd[1:])
    run_cli("verify", "demo", "--out", str(tmp_path))


def test_rerunning_a_finished_build_rewrites_no_shard(sample_root, demo_build, tmp_path):
    """The same command over a finished build: every shard is found complete and kept as it is (same bytes,
    same mtimes), the catalog comes out byte-identical, and the build still verifies."""
    import hashlib
    import shutil

    out = tmp_path / "catalogs"
    shutil.copytree(demo_build.parent, out)  # copy2: mtimes kept, so the copy is the finished build
    finished = out / "demo"
    tars = sorted((finished / "shards").glob("*.tar"))
    assert len(tars) >= 2

    def state():
        return {p.name: (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest()) for p in tars}

    before, catalog = state(), (finished / "catalog.parquet").read_bytes()
    info = json.loads((finished / "build.json").read_text())
    rerun = run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--workers", "2")
    assert f"resuming: {len(tars)} of {len(tars)} shards already complete" in rerun.stderr
    assert state() == before
    assert (finished / "catalog.parquet").read_bytes() == catalog
    again = json.loads((finished / "build.json").read_text())
    assert again["resumed_shards"] == len(tars) and again["shards"] == info["shards"]
    assert again["plan_digest"] == info["plan_digest"] and again["images"] == info["images"]
    assert not (out / ".demo.staging").exists() and not list(out.glob(".demo.old-*"))
    run_cli("verify", "demo", "--out", str(out))


def _catalog_part(path: Path, first: int, n: int) -> None:
    rows = [{"id": f"demo/{first + i}", "source": "demo", "source_split": "train",
             "source_path": f"demo/{first + i}.jpg", "shard": "000000.tar", "key": f"{first + i:09d}",
             "offset": 512 * (first + i), "size": 100} for i in range(n)]
    schemas.write_table(schemas.table(rows, schemas.CATALOG), schemas.CATALOG, path)


def _finished_shard(tmp_path: Path) -> tuple[Path, Path, shard_task.ShardResult]:
    shard_dir, parts_dir = tmp_path / "shards", tmp_path / "parts"
    shard_dir.mkdir(exist_ok=True)
    parts_dir.mkdir(exist_ok=True)
    w = shards.ShardWriter(shard_dir / shard_task.shard_name(3))
    w.add("000000000", b"x" * 1000, b"{}")
    size, digest = w.finish()
    result = shard_task.ShardResult(3, shard_task.shard_name(3), 1, size, digest, {}, 0, inputs="abc")
    schemas.write_table([], schemas.REJECTS, shard_task.part_path(parts_dir, 3, "rejects"))
    _catalog_part(shard_task.part_path(parts_dir, 3), 0, 1)
    table = pq.read_table(shard_task.part_path(parts_dir, 3))
    schemas.write_table(table, schemas.CATALOG, shard_task.part_path(parts_dir, 3),
                        metadata={"shard": json.dumps(result.meta())})
    return shard_dir, parts_dir, result


def test_resume_trusts_a_shard_only_when_part_rejects_inputs_and_tar_agree(tmp_path):
    shard_dir, parts_dir, result = _finished_shard(tmp_path)
    name = shard_task.shard_name(3)
    done = shard_task.completed_shard(parts_dir, shard_dir, 3, name, inputs="abc")
    assert done is not None and done.skipped and (done.count, done.bytes, done.sha256) == (1, result.bytes,
                                                                                           result.sha256)
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name, inputs="changed") is None
    tar = shard_dir / name
    with open(tar, "ab") as f:
        f.write(b"\0" * 512)  # wrong size
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name, inputs="abc") is None
    tar.unlink()  # missing tar
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name, inputs="abc") is None


def test_resume_redoes_a_shard_with_a_damaged_or_missing_part(tmp_path):
    shard_dir, parts_dir, _ = _finished_shard(tmp_path)
    name = shard_task.shard_name(3)
    shard_task.part_path(parts_dir, 3, "rejects").unlink()
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name) is None
    shard_dir, parts_dir, _ = _finished_shard(tmp_path)
    shard_task.part_path(parts_dir, 3).write_bytes(b"PAR1 not really parquet")
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name) is None
    shard_dir, parts_dir, _ = _finished_shard(tmp_path)
    _catalog_part(shard_task.part_path(parts_dir, 3), 0, 1)  # no shard metadata: an older version's part
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name) is None
