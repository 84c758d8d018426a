"""One set of CLI conventions for `builders`, `slotmim-train` and `slotmim-eval` (issue 25), run as real
processes: -h and --help, typer's shell completion, help text that keeps its brackets and lists the
values of choice options, one-line usage errors, `slotmim-train --preset PATH.toml`, `builders list`
on simulated sources, and progress lines with an ETA when stderr is not a terminal."""

from __future__ import annotations

import json
import os
import re
import subprocess
import tarfile

import pytest

from tests.helpers import BIN, run_cli

TOOLS = ("builders", "slotmim-train", "slotmim-eval")


def _help(tool: str, *args: str, flag: str = "--help") -> str:
    proc = run_cli(*args, flag, tool=tool)
    assert proc.returncode == 0 and proc.stderr == ""
    return proc.stdout


@pytest.mark.parametrize("tool, args", [("builders", ()), ("builders", ("build",)), ("builders", ("query",)),
                                        ("slotmim-train", ()), ("slotmim-train", ("export",)),
                                        ("slotmim-eval", ()), ("slotmim-eval", ("knn",)),
                                        ("slotmim-eval", ("manipulation",))])
def test_short_and_long_help_agree_and_carry_no_bool_placeholder(tool, args):
    long = _help(tool, *args)
    assert _help(tool, *args, flag="-h") == long
    assert "-h, --help" in long and "<bool>" not in long
    if not args:  # the top level offers typer's completion
        assert "--install-completion" in long and "--show-completion" in long


def test_help_keeps_bracketed_text_and_lists_choice_values():
    build = _help("builders", "build")
    flat = " ".join(build.split())
    assert "[default: the recipe's [dedup] table, else off]" in flat  # rich markup used to eat "[dedup]"
    assert "[default: 1000, or the recipe's]" in flat
    assert "--near-dups <off|report|remove>" in flat and "--engine <local|serial|processes|ray>" in flat
    assert "--decode-check / --no-decode-check" in flat
    assert "--format <table|csv|json|parquet>" in " ".join(_help("builders", "query").split())
    knn = " ".join(_help("slotmim-eval", "knn").split())
    assert "--pool <mean|cls>" in knn
    assert "--limit-train <int> only the first N selected train images" in knn
    assert "--limit-test <int> only the first N selected test images" in knn
    assert "--maps <auto|attention|prototypes>" in " ".join(_help("slotmim-eval", "objectness").split())
    manipulation = " ".join(_help("slotmim-eval", "manipulation").split())
    for choice in ("--suite <metaworld|kitchen|all>", "--pool-head <map|mha>", "--mlp <hu|plain>", "--catalog DIR"):
        assert choice in manipulation


@pytest.mark.parametrize("tool, args, message", [
    ("builders", ("query", "SELECT 1", "--format", "xml"),
     "Invalid value for '--format' / '-f': 'xml' is not one of 'table', 'csv', 'json', 'parquet' "
     "(see `builders query -h`)"),
    ("builders", ("nosuch",), "No such command 'nosuch' (see `builders -h`)"),
    ("slotmim-eval", ("knn", "-e", "timm:vit_tiny_patch16_224", "--train", "a", "--test", "b", "--pool", "max"),
     "Invalid value for '--pool': 'max' is not one of 'mean', 'cls' (see `slotmim-eval knn -h`)"),
    ("slotmim-eval", ("manipulation", "--suite", "lab"),
     "Invalid value for '--suite': 'lab' is not one of 'metaworld', 'kitchen', 'all' "
     "(see `slotmim-eval manipulation -h`)"),
    ("slotmim-train", ("--nosuch",), "No such option: --nosuch"),
])
def test_usage_errors_are_one_line_with_exit_2(tool, args, message, tmp_path):
    proc = run_cli(*args, "--out", str(tmp_path), tool=tool, check=False) if tool != "slotmim-train" \
        else run_cli(*args, tool=tool, check=False)
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1 and message in proc.stderr, proc.stderr


@pytest.mark.parametrize("tool, words, expected", [
    ("builders", "builders bu", {"build"}),
    ("builders", "builders build --engine ", {"local", "serial", "processes", "ray"}),
    ("slotmim-eval", "slotmim-eval knn --pool ", {"mean", "cls"}),
    ("slotmim-train", "slotmim-train ex", {"export"}),
])
def test_shell_completion_answers(tool, words, expected):
    """What the installed bash completion asks each command (typer's protocol, the real console script)."""
    env = {**os.environ, f"_{tool.upper().replace('-', '_')}_COMPLETE": "complete_bash", "COMP_WORDS": words,
           "COMP_CWORD": str(len(words.split()) - (0 if words.endswith(" ") else 1))}
    proc = subprocess.run([str(BIN / tool)], env=env, capture_output=True, text=True)
    assert proc.returncode == 0 and set(proc.stdout.split()) == expected, proc.stdout + proc.stderr


def test_install_completion_writes_the_bash_script(tmp_path):
    # The shell named explicitly: typer otherwise detects it from the process's ancestors, and a test run need
    # not have a shell among them (CI's runner, a job started with `(... &)`).
    proc = run_cli("--install-completion", "bash", tool="slotmim-eval",
                   env={"HOME": str(tmp_path), "_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION": "1"})
    assert proc.returncode == 0, proc.stderr
    script = tmp_path / ".bash_completions" / "slotmim-eval.sh"
    assert "_SLOTMIM_EVAL_COMPLETE" in script.read_text()
    assert str(script) in (tmp_path / ".bashrc").read_text()


def test_builders_list_says_simulated_sources_need_no_raw_data(tmp_path):
    out = run_cli("list", "--data-root", str(tmp_path)).stdout
    rows = {line.split("│")[1].strip(): line for line in out.splitlines() if line.count("│") > 3}
    for name in ("metaworld", "kitchen"):
        assert "not needed (simulated)" in rows[name]
    assert rows["imagenet"].rstrip(" │").endswith("no")


def test_train_preset_from_a_toml_path(demo_build, tmp_path):
    from slotmim.cli import build_config

    preset = tmp_path / "my-smoke.toml"
    preset.write_text('description = "mine"\nbase = "cpu-smoke"\n[train]\nbatch_size = 16\nthreads = 1\n')
    cfg = build_config(str(preset), [], None, 3, None, "demo", 360)
    assert (cfg.preset, cfg.description, cfg.train.batch_size, cfg.train.threads, cfg.model.img_size) == (
        "my-smoke", "mine", 16, 1, 64)
    missing = run_cli("--catalog", str(demo_build), "--preset", str(tmp_path / "nope.toml"), tool="slotmim-train",
                      check=False)
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1
    assert f"preset file {tmp_path / 'nope.toml'} does not exist" in missing.stderr
    preset.write_text('base = "cpu-smoke"\n[train]\nthreds = 1\n')
    bad = run_cli("--catalog", str(demo_build), "--preset", str(preset), tool="slotmim-train", check=False)
    assert bad.returncode == 2 and "unknown key 'threds' (did you mean 'threads'?)" in bad.stderr


def test_thread_choice_never_oversubscribes():
    from slotmim.train import choose_threads

    assert choose_threads(0, 1, 1, 2, None) == (1, "auto")  # 2 cores: 1 thread + 1 loader worker
    assert choose_threads(0, 0, 1, 2, None) == (2, "auto")
    assert choose_threads(0, 10, 1, 16, None) == (6, "auto")
    assert choose_threads(0, 8, 8, 16, None) == (1, "auto")  # 8 ranks on 16 cores: at least one thread
    assert choose_threads(0, 1, 1, 2, "3") == (3, "OMP_NUM_THREADS")  # the user's choice stands
    assert choose_threads(0, 1, 1, 2, "x") == (1, "auto")
    assert choose_threads(4, 1, 1, 2, "3") == (4, "train.threads")
    for workers in range(0, 9):
        for cores in range(1, 33):
            threads, _ = choose_threads(0, workers, 1, cores, None)
            assert threads >= 1 and (threads + workers <= cores or threads == 1)


# ---------------------------------------------------------------------- progress without a terminal
def test_progress_lines_count_rate_and_eta():
    from io import StringIO

    from slotmim_core.log import ProgressLines

    now = [0.0]
    out = StringIO()
    line = ProgressLines("hashing", 400, every=5, stream=out, now=lambda: now[0])
    for _ in range(4):
        now[0] += 2.5
        line.advance(50)
    line.finish()
    line.finish()  # once
    assert out.getvalue().splitlines() == [
        "hashing: 100/400 (25%), 20.0 img/s, elapsed 0:00:05, ETA 0:00:15",
        "hashing: 200/400 (50%), 20.0 img/s, elapsed 0:00:10, ETA 0:00:10",
        "hashing: 200/400, 20.0 img/s, done in 0:00:10",
    ]


def test_sample_data_and_build_print_progress_lines_outside_a_terminal(tmp_path):
    env = {"SLOTMIM_PROGRESS_EVERY": "0"}
    proc = run_cli("sample-data", str(tmp_path / "sample"), env=env)
    lines = proc.stderr.splitlines()
    assert re.fullmatch(r"writing the sample tree to .*: 1/500 \(0%\), [\d.,]+ img/s, elapsed \d:\d\d:\d\d, "
                        r"ETA \d:\d\d:\d\d", lines[0]), lines[0]
    assert re.fullmatch(r"writing the sample tree to .*: 500/500, [\d.,]+ img/s, done in \d:\d\d:\d\d", lines[-2])
    assert lines[-1].startswith("wrote 500 images to ") and len(lines) >= 500
    build = run_cli("build", "demo", "--data-root", str(tmp_path), "--out", str(tmp_path / "out"), "--workers",
                    "1", "--no-check-leakage", env={"SLOTMIM_PROGRESS_EVERY": "3600"})
    lines = build.stderr.splitlines()  # one final line per phase when they are shorter than an hour
    assert any(re.fullmatch(r"writing \d+ shards with 1 workers: 360/360, [\d.,]+ img/s, done in [\d:]+", line)
               for line in lines), lines
    assert "…" not in build.stderr and lines[-1].startswith("built demo: 360 images in ")
    assert lines[-1].endswith(str(tmp_path / "out" / "demo"))  # the whole path on the line (no wrap)


def test_eval_progress_prints_plain_lines_outside_a_terminal(capsys, monkeypatch):
    from evals.cli_common import Progress

    monkeypatch.setenv("SLOTMIM_PROGRESS_EVERY", "0")
    with Progress(terminal=False) as progress:
        update = progress.callback("features train")
        for done in (32, 64, 70):
            update(done, 70)
        progress.callback("runs", "run")(1, 4)
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("features train: 32/70 (46%), ") and "ETA " in err[0]
    assert len(err) == 5 and err[2].startswith("features train: 70/70, ") and "done in" in err[2]  # no 100% line
    assert err[3].startswith("runs: 1/4 (25%), ") and " run/s" in err[3]
    assert err[-1].startswith("runs: 1/4, ") and "done in" in err[-1]  # closed with the command


def test_knn_prints_progress_lines_with_eta(demo_build, tmp_path):
    proc = run_cli("knn", "-e", "timm:vit_tiny_patch16_224", "--train", str(demo_build), "--test", str(demo_build),
                   "--train-where", "source = 'imagenet'", "--test-where", "source = 'imagenet'",
                   "--limit-train", "40", "--limit-test", "8", "--img-size", "32", "--batch-size", "8",
                   "--out", str(tmp_path / "knn.json"), tool="slotmim-eval",
                   env={"SLOTMIM_PROGRESS_EVERY": "0", "OMP_NUM_THREADS": "1"})
    lines = proc.stderr.splitlines()
    assert any(re.fullmatch(r"features train: 16/40 \(40%\), [\d.,]+ img/s, elapsed [\d:]+, ETA [\d:]+", ln)
               for ln in lines), lines
    assert any(ln.startswith("features test: 8/8, ") and "done in" in ln for ln in lines), lines
    assert "top-1" in proc.stdout and (tmp_path / "knn.json").is_file()


# ---------------------------------------------------------------------- shards and exact duplicates
def test_every_sample_json_carries_every_key(demo_build):
    """A reader that infers its schema from the first samples (Hugging Face `datasets` reads webdataset
    shards that way) sees num_objects and meta in ImageNet rows too (null there)."""
    key_sets, values = set(), {}
    for shard in sorted((demo_build / "shards").glob("*.tar")):
        with tarfile.open(shard) as tar:
            for member in tar.getmembers():
                if member.name.endswith(".json"):
                    sample = json.loads(tar.extractfile(member).read())
                    key_sets.add(frozenset(sample))
                    values.setdefault(sample["source"], []).append(sample)
    assert len(key_sets) == 1
    assert {"num_objects", "meta", "label", "label_index", "video_uid", "frame_time_s"} <= next(iter(key_sets))
    assert all(s["num_objects"] is None and s["meta"] is None for s in values["imagenet"])
    assert all(isinstance(s["num_objects"], int) and isinstance(s["meta"], dict) for s in values["coco"]
               if s["source_split"] == "train2017")


RECIPE = """name = "inet-copies"
description = "the sample's ImageNet train images, with byte-identical copies inside the source"
type = "Object"
provenance = "test"
data_subdir = "sample"

[[components]]
source = "imagenet"
splits = ["train"]
count = "all"

[dedup]
exact = "bytes"
"""


@pytest.mark.parametrize("within", [False, True])
def test_exact_copies_inside_one_source_are_kept_or_removed(within, sample_root, tmp_path):
    import shutil

    import pyarrow.parquet as pq

    root = tmp_path / "data"
    shutil.copytree(sample_root / "sample", root / "sample", ignore=shutil.ignore_patterns("coco", "voc"))
    train = root / "sample" / "imagenet" / "train"
    copies = [("n01440764/n01440764_1.JPEG", "n01530575/n01530575_copy.JPEG"),
              ("n01440764/n01440764_1.JPEG", "n01843383/n01843383_copy.JPEG"),
              ("n02085620/n02085620_3.JPEG", "n02085620/n02085620_copy.JPEG")]
    for src, dst in copies:
        shutil.copyfile(train / src, train / dst)
    recipe = tmp_path / "inet-copies.toml"
    recipe.write_text(RECIPE + ("exact_within_source = true\n" if within else ""))
    out = tmp_path / "out"
    run_cli("build", str(recipe), "--data-root", str(root), "--out", str(out), "--workers", "1",
            "--no-check-leakage")
    info = json.loads((out / "inet-copies" / "build.json").read_text())
    catalog = pq.read_table(out / "inet-copies" / "catalog.parquet").to_pylist()
    removed = pq.read_table(out / "inet-copies" / "duplicates.parquet").to_pylist()
    offered = 200 + len(copies)
    exact = info["dedup"]["exact"]
    if not within:  # the default, as before: counted, kept
        assert len(catalog) == offered and removed == [] and exact["same_source_pairs_kept"] == 3
        assert exact["removed"] == 0 and "within_source" not in exact
        return
    assert len(catalog) == offered - 3 and exact == {**exact, "removed": 3, "within_source": True,
                                                     "same_source_removed": 3, "same_source_pairs_kept": 0}
    by_hash: dict[str, list[dict]] = {}
    for row in catalog:
        by_hash.setdefault(row["sha256"], []).append(row)
    assert all(len(rows) == 1 for rows in by_hash.values())  # no two stored copies of one image
    pairs = {(r["source_path"], r["duplicate_of_path"]) for r in removed}
    assert len(pairs) == 3 and all(r["kind"] == "exact" and r["source"] == r["duplicate_of_source"] == "imagenet"
                                   for r in removed)
    kept_paths = {row["source_path"] for row in catalog}
    assert all(kept in kept_paths and gone not in kept_paths for gone, kept in pairs)
    assert info["sources"]["imagenet"]["removed_as_duplicate_of"] == {"imagenet": 3}


def test_exact_within_source_needs_an_exact_hash(sample_root, tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text(RECIPE.replace('exact = "bytes"', 'exact = "off"\nexact_within_source = true'))
    proc = run_cli("build", str(recipe), "--data-root", str(sample_root), "--out", str(tmp_path / "o"), check=False)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert 'exact_within_source = true needs exact = "bytes" or "pixels"' in proc.stderr
    assert not (tmp_path / "o" / "inet-copies").exists()


def test_training_log_first_line_states_the_threads(tiny_catalog, tmp_path):
    """A real 2-step run without OMP_NUM_THREADS: the auto choice (cores less one per loader worker) is in
    the log's first line and is what torch ran with; the user's OMP_NUM_THREADS is kept and named."""
    from slotmim.train import available_cores
    from tests.helpers.slotmim_catalogs import TINY

    env = {"OMP_NUM_THREADS": None, "MKL_NUM_THREADS": "1"}
    args = ["--catalog", str(tiny_catalog), *TINY, "--max-steps", "2", "--batch-size", "8",
            "--set", "train.num_workers=1"]
    proc = run_cli(*args, "--out", str(tmp_path / "auto"), tool="slotmim-train", env=env)
    cores = available_cores()
    threads = max(1, cores - 1)
    first = proc.stdout.splitlines()[0]
    assert first.endswith(f", {threads} intra-op thread{'s' if threads > 1 else ''} + 1 loader worker on {cores} "
                          f"core{'s' if cores > 1 else ''} (auto)"), first
    assert re.search(r"^step 2/2 .* elapsed \d:\d\d:\d\d  ETA \d:\d\d:\d\d$", proc.stdout, re.M), proc.stdout
    proc = run_cli(*args, "--out", str(tmp_path / "omp"), tool="slotmim-train", env={"OMP_NUM_THREADS": "1"})
    assert proc.stdout.splitlines()[0].endswith(" 1 intra-op thread + 1 loader worker on "
                                                f"{cores} core{'s' if cores > 1 else ''} (OMP_NUM_THREADS)")


def test_unknown_timm_architecture_suggests_its_own_family(demo_build):
    proc = run_cli("kbar", "-e", "timm:vit_smal_patch16_224", "--catalog", str(demo_build), tool="slotmim-eval",
                   check=False)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "(did you mean vit_small_patch16_224, " in proc.stderr
    proc = run_cli("kbar", "-e", "timm:vit_nosuch", "--catalog", str(demo_build), tool="slotmim-eval", check=False)
    assert proc.returncode == 2 and "(did you mean vit_" in proc.stderr and "convit" not in proc.stderr


@pytest.mark.parametrize("tool", ["builders", "slotmim-eval"])
def test_no_arguments_prints_the_help_not_an_error(tool):
    proc = run_cli(tool=tool, check=False)
    assert proc.stderr.startswith(f"Usage: {tool} [OPTIONS] COMMAND") and "Commands:" in proc.stderr
    assert "error:" not in proc.stderr
