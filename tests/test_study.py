"""slotmim-study end to end, in real processes: the tiny study shortened (a few training steps per cell, small
evaluations) runs every cell, a second run does nothing, a changed override redoes exactly that method's cells,
a SIGKILL in a training cell resumes to the same states and values as an uninterrupted run, the slurm executor
on a real one-node SLURM gives the local executor's results, and bad input is one line (exit 2) while a failing
cell leaves the others' results."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch

from tests.helpers.slurm_cluster import Cluster, missing_binaries

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "COLUMNS": "200", "MUJOCO_GL": "egl",
       "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)}

TRAIN = ('"train.max_steps={steps}", "train.batch_size=8", "train.num_workers=0", "model.depth=2", '
         '"train.shuffle_buffer=16", "train.checkpoint_every=2", "train.log_every=1"')

MAIN = """
name = "short"
description = "the tiny study, shortened for the tests"
[run]
jobs = 2
threads = 1
data_root = "{data_root}"
[[data]]
name = "sample-inet"
recipe = "sample-inet"
[[data]]
name = "sample-coco"
recipe = "sample-coco"
[[method]]
name = "slotmim"
preset = "cpu-smoke"
set = [{slotmim_set}]
[[method]]
name = "mae"
preset = "mae-cpu-smoke"
set = [{mae_set}]
[eval]
seeds = [0]
img_size = 64
[eval.objectness]
voc_root = "sample"
limit = 6
[eval.kbar]
catalog = "sample-coco"
limit = 16
[eval.knn]
train = "sample-inet"
test = "sample-inet-val"
limit_train = 40
limit_test = 20
[eval.manipulation]
preset = "cpu-smoke"
suites = ["metaworld"]
seeds = [0]
steps = 10
eval_every = 10
eval_episodes = 2
demos_per_task = 2
rollout_workers = 1
"""

# one data set, one method, 6 steps with a checkpoint every 2: the SIGKILL and slurm tests
SMALL = """
name = "small"
[run]
threads = 1
cpus_per_task = 1
data_root = "{data_root}"
[[data]]
name = "sample-inet"
recipe = "sample-inet"
[[method]]
name = "slotmim"
preset = "cpu-smoke"
set = [{slotmim_set}]
[eval]
seeds = [0]
img_size = 64
[eval.objectness]
voc_root = "sample"
limit = 6
[eval.knn]
train = "sample-inet"
test = "sample-inet-val"
limit_train = 40
limit_test = 20
"""


def study(*args: str, env: dict | None = None, check: bool = True, timeout: float = 1500):
    proc = subprocess.run([sys.executable, "-m", "study", *args], cwd=REPO, env={**ENV, **(env or {})},
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"slotmim-study {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def write_main(path: Path, data_root: Path, mae_extra: str = "") -> Path:
    path.write_text(MAIN.format(data_root=data_root, slotmim_set=TRAIN.format(steps=4),
                                mae_set=TRAIN.format(steps=4) + mae_extra))
    return path


def states(study_dir: Path) -> dict[str, str]:
    return {c["key"]: c["state"] for c in json.loads((study_dir / "study.json").read_text())["cells"]}


def markers(study_dir: Path) -> dict[str, dict]:
    return {m["key"]: m for m in (json.loads(p.read_text()) for p in (study_dir / "cells").glob("*.json"))}


def result_values(study_dir: Path) -> dict[tuple, float]:
    out = {}
    for path in sorted((study_dir / "results").rglob("*.json")):
        for r in json.loads(path.read_text())["records"]:
            out[(str(path.relative_to(study_dir)), r["metric"], r["task"])] = r["value"]
    return out


@pytest.fixture(scope="module")
def main_run(sample_root, tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    file = write_main(root / "short.toml", sample_root)
    out = root / "out"
    first = study("run", str(file), "--out", str(out))
    return file, out, first


@pytest.mark.slow
def test_every_cell_runs_and_a_second_run_does_nothing(main_run):
    file, out, first = main_run
    assert set(states(out).values()) == {"done"}, states(out)
    cells = states(out)
    kinds = {k.split("/")[0] + ("/" + k.split("/")[1] if k.startswith("eval/") else "") for k in cells}
    assert kinds == {"build", "train", "export", "eval/objectness", "eval/kbar", "eval/knn", "eval/manipulation"}
    assert len([k for k in cells if k.startswith("train/")]) == 4  # 2 data x 2 methods x 1 seed
    assert "eval/kbar/sample-inet/mae/s0" not in cells  # K-bar only for encoders with prototypes
    # the k-NN train set is the sample-inet pre-training build: one cell, not two
    assert len([k for k in cells if k.startswith("build/sample-inet")]) == 2  # sample-inet and sample-inet-val
    values = result_values(out)
    assert any(k[1] == "success_rate" for k in values) and any(k[1] == "jaccard" for k in values)
    before = markers(out)
    second = study("run", str(file), "--out", str(out))
    assert "nothing to do" in second.stderr
    assert markers(out) == before  # no cell ran again
    status = study("status", str(file), "--out", str(out))
    assert f"{len(cells)} done, 0 stale, 0 todo" in status.stdout


@pytest.mark.slow
def test_changed_override_redoes_only_that_methods_cells(main_run, tmp_path, sample_root):
    file, out, _ = main_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    changed = write_main(tmp_path / "short.toml", sample_root, mae_extra=', "optim.base_lr=1e-3"')
    plan = study("plan", str(changed), "--out", str(copy))
    assert "stale" in plan.stdout
    before = markers(copy)
    study("run", str(changed), "--out", str(copy))
    after = markers(copy)
    redone = {k for k in after if after[k]["started"] != before[k]["started"]}
    expected = {k for k in before if "/mae/" in k}
    assert redone == expected and len(expected) == 2 * 2 + 2 * 3  # train+export, objectness, knn, manipulation
    assert set(states(copy).values()) == {"done"}
    old, new = result_values(out), result_values(copy)
    assert {k: v for k, v in old.items() if "mae" not in k[0]} == {k: v for k, v in new.items() if "mae" not in k[0]}


@pytest.mark.slow
def test_report_over_the_study(main_run):
    file, out, _ = main_run
    proc = study("report", str(file), "--out", str(out))
    report = (out / "report" / "report.md").read_text()
    assert "## objectness" in report and "## manipulation" in report and "sample-coco" in report
    assert (out / "report" / "objectness_vs_success.png").is_file()
    assert any((out / "report" / "results").rglob("*.json"))  # what builders serve --results shows
    assert f"builders serve --results {out / 'report'}" in proc.stdout


def _small(path: Path, data_root: Path, executor: str = "local") -> Path:
    text = SMALL.format(data_root=data_root, slotmim_set=TRAIN.format(steps=6))
    path.write_text(text.replace("[run]\n", f'[run]\nexecutor = "{executor}"\n'))
    return path


@pytest.fixture(scope="module")
def small_reference(sample_root, tmp_path_factory):
    root = tmp_path_factory.mktemp("small")
    file = _small(root / "small.toml", sample_root)
    study("run", str(file), "--out", str(root / "out"))
    return file, root / "out"


def _checkpoint(study_dir: Path) -> dict:
    return torch.load(study_dir / "runs/sample-inet/slotmim/s0/checkpoints/last.pt", map_location="cpu",
                      weights_only=True)


@pytest.mark.slow
def test_sigkill_during_training_then_run_again_gives_the_same_study(small_reference, tmp_path):
    file, reference = small_reference
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "study", "run", str(file), "--out", str(out)], cwd=REPO, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    metrics = out / "runs/sample-inet/slotmim/s0/metrics.jsonl"
    ckpt = out / "runs/sample-inet/slotmim/s0/checkpoints/last.pt"
    deadline = time.time() + 600
    while time.time() < deadline and not (ckpt.is_file() and metrics.is_file() and metrics.read_text().strip()):
        time.sleep(0.2)
    step = json.loads(metrics.read_text().splitlines()[-1])["step"]
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 2 <= step < 6, f"killed at step {step}: the test wants a kill inside the run"
    assert markers(out)["train/sample-inet/slotmim/s0"]["state"] == "running"
    plan = study("plan", str(file), "--out", str(out))
    assert "resumes from its checkpoint" in plan.stdout
    study("run", str(file), "--out", str(out))
    assert states(out) == states(reference)
    assert result_values(out) == result_values(reference)
    a, b = _checkpoint(out), _checkpoint(reference)
    assert a["step"] == b["step"] == 6
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    assert markers(out)["train/sample-inet/slotmim/s0"]["outputs"]["resumed"] is True


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    missing = missing_binaries()
    if missing:
        pytest.skip(f"SLURM binaries not installed ({', '.join(missing)}): "
                    "apt-get install -y --no-install-recommends slurm-wlm munge")
    pytest.importorskip("submitit", reason="the slurm executor needs submitit (pip install 'slotmim-data[slurm]')")
    # munged runs as the munge user: its folder must be reachable, and pytest's temp root is private to root
    root = Path(tempfile.mkdtemp(prefix="study-slurm-"))
    root.chmod(0o755)
    cluster = Cluster(root / "cluster")
    try:
        yield cluster.start()
    finally:
        cluster.stop()
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.slow
def test_slurm_executor_gives_the_local_results(small_reference, slurm, sample_root, tmp_path):
    _, reference = small_reference
    file = _small(tmp_path / "small.toml", sample_root, executor="slurm")
    out = tmp_path / "out"
    proc = study("run", str(file), "--out", str(out), env=slurm.env)
    assert "submitted" in proc.stderr and "array job" in proc.stderr
    assert states(out) == states(reference)
    assert result_values(out) == result_values(reference)
    assert {m["executor"] for m in markers(out).values()} == {"slurm"}
    assert any((out / "slurm").iterdir())  # submitit's job folders


# ------------------------------------------------------------------------------------------ bad input

def test_broken_study_file_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[eval]\nsedes = [0]\n')
    proc = study("plan", str(bad), check=False)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "unknown key 'sedes'" in lines[0] and "did you mean 'seeds'" in lines[0], proc.stderr
    bad.write_text('name = "bad"\n[run]\njobs = "two"\n')
    proc = study("run", str(bad), "--out", str(tmp_path / "o"), check=False)
    assert proc.returncode == 2 and "jobs" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
    proc = study("plan", "tinny", check=False)
    assert proc.returncode == 2 and "did you mean 'tiny'" in proc.stderr


def test_missing_recipe_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[[data]]\nname = "x"\nrecipe = "no-such-recipe"\n'
                   '[[method]]\nname = "m"\npreset = "cpu-smoke"\n')
    proc = study("run", str(bad), "--out", str(tmp_path / "o"), check=False)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "no-such-recipe" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_failing_cell_is_one_line_and_the_others_keep_their_results(sample_root, tmp_path):
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    file = tmp_path / "enc.toml"
    file.write_text(f"""
name = "enc"
[run]
threads = 1
data_root = "{sample_root}"
[[encoder]]
name = "random-tiny"
spec = "timm:vit_tiny_patch16_224"
pretrain_dataset = "none"
method = "random-init"
[[encoder]]
name = "broken"
spec = "timm:vit_tiny_patch16_224@garbage.pth"
pretrain_dataset = "none"
method = "broken"
[eval]
img_size = 64
[eval.objectness]
voc_root = "sample"
limit = 4
""")
    out = tmp_path / "out"
    proc = study("run", str(file), "--out", str(out), check=False)
    assert proc.returncode == 1
    failed = [line for line in proc.stderr.splitlines() if line.startswith("failed eval/objectness/broken")]
    assert len(failed) == 1 and "(log: " in failed[0] and "eval__objectness__broken.log" in failed[0], proc.stderr
    assert states(out) == {"eval/objectness/random-tiny": "done", "eval/objectness/broken": "todo"}
    good = out / "results/objectness/random-tiny.json"
    assert good.is_file()
    stamp = good.stat().st_mtime_ns
    again = study("run", str(file), "--out", str(out), check=False)  # only the failed cell is tried again
    assert again.returncode == 1 and good.stat().st_mtime_ns == stamp
    assert "1 cells to run (1 done)" in again.stderr
