"""Every CLI error path: one line, exit code 2, nothing written."""

from __future__ import annotations

import io

from tests.helpers import run_cli


def assert_clean_error(proc, *needles):
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip().startswith("error:")]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in proc.stderr, (n, proc.stderr)


def nothing_written(out):
    return not out.exists() or not any(out.rglob("build.json")) and not any(out.rglob("*.tar"))


def test_missing_data_root(tmp_path):
    out = tmp_path / "out"
    proc = run_cli("build", "inet-241k", "--data-root", str(tmp_path / "nope"), "--out", str(out), check=False)
    assert_clean_error(proc, str(tmp_path / "nope"), "--data-root")
    assert nothing_written(out)


def test_unknown_recipe(tmp_path):
    proc = run_cli("build", "inet-9000", "--out", str(tmp_path / "out"), check=False)
    assert_clean_error(proc, "inet-9000", "inet-241k")
    proc = run_cli("build", str(tmp_path / "mine.toml"), "--out", str(tmp_path / "out"), check=False)
    assert_clean_error(proc, "mine.toml")
    assert nothing_written(tmp_path / "out")


def test_bad_recipe_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[[components]]\nsource = "imagenet"\ncount = -3\n')
    assert_clean_error(run_cli("build", str(bad), "--out", str(tmp_path / "o"), check=False), "count")
    bad.write_text("name = \n")
    assert_clean_error(run_cli("build", str(bad), "--out", str(tmp_path / "o"), check=False), "TOML")
    bad.write_text('name = "x"\n[[components]]\nsource = "nosuch"\n')
    assert_clean_error(run_cli("build", str(bad), "--data-root", str(tmp_path), "--out", str(tmp_path / "o"),
                               check=False), "nosuch")


def test_source_layout_missing(tmp_path):
    (tmp_path / "imagenet").mkdir()
    proc = run_cli("build", "inet-241k", "--data-root", str(tmp_path), "--out", str(tmp_path / "out"), check=False)
    assert_clean_error(proc, "imagenet/train")
    (tmp_path / "coco/train2017").mkdir(parents=True)
    (tmp_path / "coco/unlabeled2017").mkdir(parents=True)
    proc = run_cli("build", "coco-plus", "--data-root", str(tmp_path), "--out", str(tmp_path / "out"), check=False)
    assert_clean_error(proc, "instances_train2017.json")
    assert nothing_written(tmp_path / "out")


def test_too_few_images_suggests_size(sample_root, tmp_path):
    out = tmp_path / "out"
    proc = run_cli("build", "inet-241k", "--data-root", str(sample_root / "sample"), "--out", str(out), check=False)
    assert_clean_error(proc, "has 200 images", "241690", "--size")
    proc = run_cli("build", "inet-241k", "--data-root", str(sample_root / "sample"), "--out", str(out),
                   "--size", "5000", check=False)
    assert_clean_error(proc, "--size 200")
    assert nothing_written(out)


def test_bad_options(sample_root, tmp_path):
    proc = run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(tmp_path / "o"), "--size", "0",
                   check=False)
    assert_clean_error(proc, "--size")
    proc = run_cli("query", "SELECT 1", "--out", str(tmp_path), "--format", "xml", check=False)
    assert_clean_error(proc, "xml")
    proc = run_cli("query", "SELECT 1", "--out", str(tmp_path), "--format", "parquet", check=False)
    assert_clean_error(proc, "--output")
    proc = run_cli("query", "SELEC oops", "--out", str(tmp_path), check=False)
    assert_clean_error(proc, "parse")


def test_stats_and_verify_of_missing_build(tmp_path):
    for cmd in ("stats", "verify"):
        proc = run_cli(cmd, "inet-241k", "--out", str(tmp_path), check=False)
        assert_clean_error(proc, "inet-241k", "builders build")


def test_sample_data_refuses_non_empty_folder(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("mine")
    proc = run_cli("sample-data", str(tmp_path / "x"), check=False)
    assert_clean_error(proc, "not empty")
    assert (tmp_path / "x" / "file").read_text() == "mine"


# ---------------------------------------------------------------- issue 26 item 11: every bad input one line

def test_stats_of_damaged_builds_is_one_line(demo_build, tmp_path):
    import shutil

    import pyarrow.parquet as pq

    def damaged(name):
        copy = tmp_path / name
        shutil.copytree(demo_build, copy)
        return copy

    cases = []
    a = damaged("a")
    (a / "catalog.parquet").write_bytes(b"PAR1 garbage PAR1")
    cases.append((a, "catalog.parquet: not a readable catalog"))
    b = damaged("b")
    (b / "build.json").write_text("{")
    cases.append((b, "build.json: not JSON"))
    c = damaged("c")
    (c / "build.json").write_text("[1, 2, 3]")
    cases.append((c, "expected a JSON object"))
    d = damaged("d")
    pq.write_table(pq.read_table(d / "catalog.parquet").drop_columns(["orig_width", "size"]), d / "catalog.parquet")
    cases.append((d, "no column orig_width, size"))
    for folder, message in cases:
        for extra in ([], ["--json"]):
            assert_clean_error(run_cli("stats", str(folder), *extra, check=False), str(folder), message)
    assert run_cli("stats", str(demo_build), "--json").returncode == 0


def test_out_and_data_root_that_are_not_folders(sample_root, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("mine")
    for flags, message in [(["--out", str(afile)], "is a file, not a folder"),
                           (["--out", str(afile / "sub")], f"lies under {afile}, which is a file"),
                           (["--out", "/proc"], "/proc/.demo.lock"),
                           (["--data-root", str(afile), "--out", str(tmp_path / "o")], "is a file, not a folder"),
                           (["--shard-size-mb", "1e308", "--out", str(tmp_path / "o")], "at most 1,000,000")]:
        args = ["build", "demo", "--workers", "1", *flags]
        if "--data-root" not in flags:
            args += ["--data-root", str(sample_root)]
        assert_clean_error(run_cli(*args, check=False), message)
    assert afile.read_text() == "mine" and nothing_written(tmp_path / "o")


def test_recipe_files_that_are_not_files_or_too_deep(tmp_path):
    import os
    import subprocess

    from tests.helpers import BIN

    deep = tmp_path / "deep.toml"
    deep.write_text('name = "deep"\nv = ' + "[" * 5000 + "]" * 5000 + "\n")
    os.mkfifo(tmp_path / "fifo.toml")  # reading it would block forever
    (tmp_path / "zero.toml").symlink_to("/dev/zero")  # reading it would never end
    (tmp_path / "folder.toml").mkdir()
    for name, message in [("deep.toml", "nested too deeply"), ("fifo.toml", "is a FIFO"),
                          ("zero.toml", "is a link to /dev/zero, a character device"), ("folder.toml", "is a folder")]:
        proc = subprocess.run([str(BIN / "builders"), "build", str(tmp_path / name), "--out", str(tmp_path / "o")],
                              capture_output=True, text=True, timeout=60)
        assert_clean_error(proc, name, message)


def test_two_first_demo_builds_on_one_fresh_data_root(tmp_path):
    """The sample tree is generated under a lock beside it: the second build waits, then finds it."""
    import subprocess

    from tests.helpers import BIN

    data = tmp_path / "data"
    procs = [subprocess.Popen([str(BIN / "builders"), "build", "demo", "--data-root", str(data), "--out",
                               str(tmp_path / f"out{i}"), "--workers", "1", "--no-check-leakage"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for i in range(2)]
    errs = [p.communicate(timeout=600)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    assert not [p for p in data.iterdir() if ".tmp-" in p.name]
    for i in range(2):
        assert run_cli("verify", "demo", "--out", str(tmp_path / f"out{i}")).returncode == 0


def test_a_file_size_limit_is_one_line(sample_root, tmp_path):
    """EFBIG (`ulimit -f`) is among the writing errors: one line naming the file, exit 2."""
    import resource
    import subprocess

    from tests.helpers import BIN, without_coverage

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    out = tmp_path / "out"
    proc = subprocess.run([str(BIN / "builders"), "build", "demo", "--data-root", str(sample_root), "--out", str(out),
                           "--workers", "1", "--no-check-leakage", "--shard-size-mb", "5"], capture_output=True,
                          text=True, preexec_fn=limit, timeout=300, env=without_coverage())
    assert_clean_error(proc, "grew past the largest file allowed", "ulimit -f", str(out / "demo"))
    assert not (out / "demo" / "build.json").exists()


def test_an_unknown_reader_option_is_refused_by_every_reader(sample_root, tmp_path):
    """Issue 26 item 13: the ImageNet reader accepted any option silently (Ego4D refused it): one rule now."""
    from builders.records import LayoutError
    from builders.sources import get_source, source_names

    for source in source_names():
        src = get_source(source, {"lisitng": "train.txt"})
        try:
            src.check_options()
        except LayoutError as exc:
            assert "unknown option 'lisitng'" in str(exc) and source in str(exc)
        else:
            raise AssertionError(f"source {source} accepted an unknown option")
        get_source(source, {k: None for k in src.known_options}).check_options()  # its own options pass
    recipe = tmp_path / "typo.toml"
    recipe.write_text('name = "typo"\n[[components]]\nsource = "imagenet"\nsplits = ["train"]\n'
                      'options = { lisitng = "train.txt" }\n')
    out = tmp_path / "out"
    proc = run_cli("build", str(recipe), "--data-root", str(sample_root), "--out", str(out), check=False)
    assert_clean_error(proc, "source 'imagenet': unknown option 'lisitng'", "known: listing")
    assert nothing_written(out)


def test_stats_printer_without_dedup_table_with_near_and_absent_eval_sets(monkeypatch):
    from rich.console import Console

    from builders import commands

    buf = io.StringIO()
    monkeypatch.setattr(commands, "out_console", Console(file=buf, width=200))
    commands._print_dedup_and_leakage({"sources": {"coco": {"offered": 3}},
                                  "dedup": {"near": {"mode": "report", "hash": "phash64", "max_distance": 3,
                                                     "pairs": 4, "cross_source_pairs": 1}},
                                  "leakage": {"checked": True, "hash": "sha256",
                                              "eval_sets": {"voc2012-val": {"present": False}}}})
    text = buf.getvalue()
    assert "removed as duplicates" not in text
    assert "near duplicates (phash64, <= 3 bits): 4 pairs, 1 across sources, 0 removed" in text
    assert "voc2012-val" in text and "not under the data root" in text
    buf.truncate(0)
    commands._print_dedup_and_leakage({"leakage": {}})
    assert "evaluation overlap: not checked" in buf.getvalue() and "near duplicates" not in buf.getvalue()


def test_rich_reporter_done_without_a_phase():
    from builders.output import RichReporter

    rep = RichReporter()
    rep.done()  # no phase started: nothing to close
    rep.phase("listing", total=None)
    rep.advance(3)
    rep.done()
    t = rep.progress.tasks[rep.task]
    assert (t.completed, t.total) == (3, 3)


def test_rich_reporter_draws_phases_rates_and_messages(capsys):
    """The terminal reporter: a bar per phase with its count and rate, message lines between; advancing before a
    phase or by nothing draws nothing."""
    from builders.output import RichReporter

    with RichReporter() as rep:
        rep.advance(5)  # no phase yet
        rep.phase("shards", total=4)
        rep.advance(0)
        rep.advance(4)
        rep.message("one message line")
        rep.done()
    err = capsys.readouterr().err
    assert "one message line" in err and "shards" in err and "4/4" in err and "img/s" in err, err
    assert "5/" not in err


def test_query_output_that_cannot_be_written_is_one_line(tmp_path):
    """`-o` into a place that takes no new file (/proc: ENOENT, no advice of its own; /sys: refused), onto a
    device, and stdout on a full device: one line each, exit 2."""
    proc = run_cli("query", "SELECT 1", "--out", str(tmp_path), "-f", "csv", "-o", "/proc/self/x.csv", check=False)
    assert_clean_error(proc, "cannot write /proc/self/x.csv (No such file or directory); nothing was written")
    proc = run_cli("query", "SELECT 1", "--out", str(tmp_path), "-f", "csv", "-o", "/sys/x.csv", check=False)
    assert_clean_error(proc, "cannot write /sys/", "nothing was written")
    proc = run_cli("query", "SELECT 1", "--out", str(tmp_path), "-o", "/dev/null", check=False)
    assert_clean_error(proc, "--output /dev/null exists and is not a regular file")
    long_name = tmp_path / ("x" * 300 + ".csv")  # was a traceback: is_dir() raises ENAMETOOLONG
    proc = run_cli("query", "SELECT 1", "--out", str(tmp_path), "-f", "csv", "-o", str(long_name), check=False)
    assert_clean_error(proc, f"--output {long_name}: File name too long; pick another path")
    import subprocess

    from tests.helpers import BIN

    with open("/dev/full", "w") as full:
        proc = subprocess.run([str(BIN / "builders"), "query", "SELECT 1", "--out", str(tmp_path), "-f", "csv"],
                              stdout=full, stderr=subprocess.PIPE, text=True)
    assert_clean_error(proc, "no space left on", "writing standard output")
    assert "nothing was written" not in proc.stderr


def test_query_stdout_error_without_advice_keeps_its_traceback(tmp_path):
    """An OSError the writing errors do not cover (stdout open read-only: EBADF) is a bug's traceback, not a
    message that would hide it."""
    import subprocess

    from tests.helpers import BIN

    (tmp_path / "stdout").write_text("")
    with open(tmp_path / "stdout", "rb") as read_only:
        proc = subprocess.run([str(BIN / "builders"), "query", "SELECT 1", "--out", str(tmp_path), "-f", "json"],
                              stdout=read_only, stderr=subprocess.PIPE, text=True)
    assert proc.returncode == 1 and "Traceback" in proc.stderr and "Bad file descriptor" in proc.stderr, proc.stderr
    assert "error:" not in proc.stderr.splitlines()[-1]
