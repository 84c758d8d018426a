"""`builders query` reads the catalogs and nothing else (issue 15, items 1, 2 and 14), through the real CLI:
the statement check by DuckDB's parser, DuckDB's sandbox, quoting of folder names, and bad folders skipped."""

from __future__ import annotations

import hashlib
import json
import os
import shutil

import pyarrow.parquet as pq
import pytest

from builders.query import QueryError, check_read_only
from tests.helpers import run_cli


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _copy_build(src, dst):
    """A queryable copy of a build (catalog + build.json; queries never read shards)."""
    dst.mkdir(parents=True)
    for name in ("catalog.parquet", "build.json"):
        shutil.copy(src / name, dst / name)
    return dst


@pytest.fixture()
def home(tmp_path):
    """A fresh HOME, so an extension install or a DuckDB home folder would show up here."""
    h = tmp_path / "home"
    h.mkdir()
    return h


def _query(sql, out, home, cwd, *extra):
    return run_cli("query", sql, "--out", str(out), *extra, cwd=cwd, env={"HOME": str(home)}, check=False)


def _refused(proc, *words):
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    for w in words:
        assert w in lines[0], proc.stderr


@pytest.mark.parametrize("sql", [
    "SELECT 1", "select 1; select 2", "WITH a AS (SELECT 1 AS x) SELECT * FROM a", "FROM demo", "VALUES (1)",
    "EXPLAIN SELECT 1", "/* note */ explain select * from demo", "DESCRIBE demo", "SUMMARIZE SELECT 1",
    "(SELECT 1) UNION ALL (SELECT 2)",
])
def test_statement_check_accepts_reads(sql):
    assert check_read_only(sql)


@pytest.mark.parametrize("sql", [
    "EXPLAIN ANALYZE COPY (SELECT 1) TO 'x.csv'", "explain analyse select 1", "EXPLAIN ANALYZE SELECT 1",
    "/* c */ EXPLAIN /* c */ ANALYZE INSTALL httpfs", "EXPLAIN ANALYZE LOAD httpfs", "EXPLAIN ANALYZE SET threads = 1",
    "EXPLAIN ANALYZE CHECKPOINT", "EXPLAIN COPY (SELECT 1) TO 'x.csv'", "EXPLAIN (ANALYZE) SELECT 1",
    "EXPLAIN EXPLAIN ANALYZE SELECT 1", "COPY (SELECT 1) TO 'x.csv'", "SELECT 1; COPY (SELECT 1) TO 'x.csv'",
    "INSTALL httpfs", "LOAD httpfs", "SET enable_external_access = true", "RESET lock_configuration", "PRAGMA version",
    "CALL pragma_version()", "ATTACH 'x.db'", "CREATE TABLE t AS SELECT 1", "CHECKPOINT", "EXPORT DATABASE 'd'",
    "PIVOT demo ON source", "SELECT", "",
])
def test_statement_check_refuses_everything_else(sql):
    with pytest.raises(QueryError):
        check_read_only(sql)


def test_explain_analyze_cannot_write(demo_build, tmp_path, home):
    out = tmp_path / "cats"
    cat = _copy_build(demo_build, out / "demo") / "catalog.parquet"
    before = _sha(cat)
    for sql in (f"EXPLAIN ANALYZE COPY (SELECT 'x' AS x) TO '{cat}' (FORMAT parquet)",
                f"EXPLAIN ANALYZE COPY (SELECT 'x' AS x) TO '{tmp_path}/w.csv'",
                "EXPLAIN ANALYZE INSTALL httpfs", "EXPLAIN ANALYZE LOAD httpfs", "EXPLAIN ANALYZE SET threads = 1",
                "EXPLAIN ANALYZE CHECKPOINT"):
        _refused(_query(sql, out, home, tmp_path), "EXPLAIN ANALYZE")
    _refused(_query(f"COPY (SELECT 'x' AS x) TO '{cat}' (FORMAT parquet)", out, home, tmp_path), "only read")
    assert _sha(cat) == before and not (tmp_path / "w.csv").exists()
    ok = _query("EXPLAIN SELECT count(*) FROM demo", out, home, tmp_path)
    assert ok.returncode == 0 and "physical_plan" in ok.stdout


def test_sandbox_reads_catalogs_only(demo_build, tmp_path, home):
    out = tmp_path / "cats"
    _copy_build(demo_build, out / "demo")
    shutil.copy(demo_build / "rejects.parquet", out / "demo" / "rejects.parquet")
    for sql in ("SELECT * FROM read_text('/etc/hostname')", "SELECT * FROM read_csv('/etc/passwd')",
                "SELECT * FROM glob('/root/*')", f"SELECT * FROM glob('{out}/*')",
                "SELECT * FROM read_csv('https://example.com/data.csv')",
                f"SELECT * FROM read_text('{out}/demo/build.json')"):
        _refused(_query(sql, out, home, tmp_path), "disabled by configuration")
    assert not (home / ".duckdb").exists(), "DuckDB created its home folder (an extension install?)"
    assert list(home.iterdir()) == []
    ok = _query("SELECT count(*) AS n FROM catalogs", out, home, tmp_path, "--format", "json")
    assert ok.returncode == 0 and json.loads(ok.stdout) == [{"n": 360}]
    # A build's report tables are views (issue 25), so their files are readable; nothing else of the build is.
    ok = _query("SELECT (SELECT count(*) FROM demo__rejects) AS a, count(*) AS b FROM "
                f"read_parquet('{out}/demo/rejects.parquet')", out, home, tmp_path, "--format", "json")
    assert ok.returncode == 0 and json.loads(ok.stdout) == [{"a": 0, "b": 0}], ok.stderr
    # The parquet output is written by the CLI, not by the locked-down connection.
    res = tmp_path / "r.parquet"
    ok = _query("SELECT id FROM demo", out, home, tmp_path, "--format", "parquet", "--output", str(res))
    assert ok.returncode == 0 and res.stat().st_size > 0


def test_folder_names_are_quoted(demo_build, tmp_path, home):
    out = tmp_path / "cats"
    evil = "z' AS catalog, 1 AS x; COPY (SELECT 1 AS p) TO 'pwn.csv'; SELECT 'q"
    names = [evil, 'q"x', "[red]markup"]
    for n in names:
        _copy_build(demo_build, out / n)
    proc = _query("SELECT catalog, count(*) AS n FROM catalogs GROUP BY 1 ORDER BY 1", out, home, tmp_path,
                  "--format", "json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == [{"catalog": n, "n": 360} for n in sorted(names)]
    assert not list(tmp_path.rglob("pwn.csv")), "a folder name's SQL ran"
    table = _query("SELECT DISTINCT catalog FROM catalogs", out, home, tmp_path).stdout
    assert "[red]markup" in table  # shown as text, not as terminal markup


def test_bad_folders_are_skipped(demo_build, tmp_path, home):
    out = tmp_path / "cats"
    _copy_build(demo_build, out / "demo")
    _copy_build(demo_build, out / "a-b")
    _copy_build(demo_build, out / "a_b")  # same view name as a-b
    _copy_build(demo_build, out / "catalogs")  # the union's name
    bad = _copy_build(demo_build, out / "broken")
    bad.joinpath("catalog.parquet").write_bytes(b"PAR1 this is not a parquet file PAR1")
    proc = _query("SELECT catalog, count(*) AS n FROM catalogs GROUP BY 1 ORDER BY 1", out, home, tmp_path,
                  "--format", "json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == [{"catalog": "a-b", "n": 360}, {"catalog": "demo", "n": 360}]
    warnings = [ln for ln in proc.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 3 and len(proc.stderr.strip().splitlines()) == 3, proc.stderr
    assert any("a_b" in w and "already taken" in w for w in warnings)
    assert any("catalogs" in w and "already taken" in w for w in warnings)
    assert any("broken" in w and "does not read" in w for w in warnings)
    ok = _query("SELECT count(*) AS n FROM a_b", out, home, tmp_path, "--format", "json")
    assert ok.returncode == 0 and json.loads(ok.stdout) == [{"n": 360}]


def test_sandbox_allows_no_folder_not_even_duckdbs_temp(demo_build, tmp_path, home):
    """Issue 26 item 1: DuckDB allows its temp_directory (default `<cwd>/.tmp/`) to a locked connection;
    spilling is off, so `allowed_directories` is empty and `allowed_paths` is the catalog files only."""
    out = tmp_path / "cats"
    _copy_build(demo_build, out / "demo")
    cwd = tmp_path / "work"
    (cwd / ".tmp").mkdir(parents=True)
    (cwd / ".tmp" / "s.txt").write_text("SECRET\n")
    for sql in ("SELECT content FROM read_text('.tmp/s.txt')", f"SELECT content FROM read_text('{cwd}/.tmp/s.txt')",
                "SELECT * FROM glob('.tmp/*')"):
        proc = _query(sql, out, home, cwd, "--format", "csv")
        assert "SECRET" not in proc.stdout and "s.txt" not in proc.stdout
        _refused(proc, "disabled by configuration")
    proc = _query("SELECT name, value FROM duckdb_settings() WHERE name IN "
                  "('allowed_directories', 'allowed_paths', 'temp_directory') ORDER BY name", out, home, cwd,
                  "--format", "json")
    assert proc.returncode == 0, proc.stderr
    settings = {r["name"]: r["value"] for r in json.loads(proc.stdout)}
    assert settings["allowed_directories"] == "[]", settings
    assert settings["allowed_paths"] == f"[{out / 'demo' / 'catalog.parquet'}]", settings
    assert settings["temp_directory"] == ""


SLOW = "SELECT count(*) AS n FROM range(100000000) a, range(100000) b WHERE a.range + b.range = -1"


def test_ctrl_c_stops_a_running_query(tmp_path, home):
    """Issue 26 item 9: SIGINT at its default disposition (restored in the child: a shell's `&` jobs and some
    runners start with it ignored) stops a query inside DuckDB at once: one line, exit 130."""
    import signal
    import subprocess
    import time

    from tests.helpers import BIN

    def restore_sigint():
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen([str(BIN / "builders"), "query", SLOW, "--out", str(tmp_path), "--timeout", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=restore_sigint,
                            env={**os.environ, "HOME": str(home), "COLUMNS": "200"})
    time.sleep(3.0)  # start-up, then well inside the query
    assert proc.poll() is None, proc.communicate()
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    stopped_after = time.monotonic() - sent
    assert proc.returncode == 130, (out, err)
    assert stopped_after < 5, f"the query ran {stopped_after:.1f} s after SIGINT"
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0] and out == ""


def test_timeout_stops_a_query_and_matches_the_page(tmp_path, home):
    from builders import query

    proc = _query(SLOW, tmp_path, home, tmp_path, "--timeout", "1.5")
    _refused(proc, "ran longer than 1.5 s", "--timeout")
    assert query.DEFAULT_TIMEOUT_S == 60.0  # the CLI's default (a literal there: the CLI starts without duckdb)
    help_text = run_cli("query", "--help").stdout
    assert "60" in help_text and "--timeout" in help_text


@pytest.mark.parametrize("sql, shown", [
    ("SELECT 'infinity'::DATE AS d", "infinity"), ("SELECT make_date(10000, 1, 1) AS d", "10000-01-01"),
    ("SELECT 'infinity'::TIMESTAMP AS d", "infinity"), ("SELECT count(*) AS n FROM test_all_types()", "3"),
])
def test_values_python_cannot_hold_are_shown_as_duckdb_text(tmp_path, home, sql, shown):
    """Issue 26 item 11: pyarrow cannot make Python values of DuckDB's infinite dates or year 10000: the
    column is shown as DuckDB's text instead of a traceback, in every text format."""
    for fmt in ("table", "csv", "json"):
        proc = _query(sql, tmp_path, home, tmp_path, "--format", fmt)
        assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
        assert shown in proc.stdout, (fmt, proc.stdout)
    proc = _query("SELECT * FROM test_all_types()", tmp_path, home, tmp_path, "--format", "json")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)
    assert len(rows) == 3 and sum(isinstance(r["date"], str) for r in rows) == 2  # min and max date, as text
    assert rows[0]["int"] == -2147483648  # the columns Python can hold keep their types


def test_output_file_errors_are_one_line_and_writes_are_atomic(tmp_path, home):
    """Issue 26 item 11: -o into a missing folder or onto a folder is one line before the query runs; a result
    that cannot be written completely (EFBIG under `ulimit -f`) leaves the old file as it was."""
    import resource
    import subprocess

    from tests.helpers import BIN, without_coverage

    _refused(_query("SELECT 1", tmp_path, home, tmp_path, "-o", str(tmp_path / "nope" / "r.csv"), "-f", "csv"),
             "does not exist")
    _refused(_query("SELECT 1", tmp_path, home, tmp_path, "-o", str(tmp_path), "-f", "csv"), "is a folder")
    target = tmp_path / "r.json"
    target.write_text("[]\n")

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))

    for fmt in ("json", "csv", "table", "parquet"):
        sql = "SELECT range AS x, 'row ' || range AS y FROM range(200000)"
        proc = subprocess.run([str(BIN / "builders"), "query", sql, "--out", str(tmp_path), "-f", fmt,
                               "-o", str(target), "--max-rows", "100000"], capture_output=True, text=True,
                              preexec_fn=small_files, env=without_coverage({**os.environ, "HOME": str(home)}))
        _refused(proc, str(target), "largest file allowed")
        assert target.read_text() == "[]\n", fmt
        assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == [], "a temporary was left"
    ok = _query("SELECT 42 AS x", tmp_path, home, tmp_path, "-o", str(target), "-f", "json")
    assert ok.returncode == 0 and json.loads(target.read_text()) == [{"x": 42}]


def test_glob_characters_in_folder_names_and_out_read_exactly_one_catalog(demo_build, tmp_path, home):
    """Issue 26 item 12: `read_parquet` expanded `*`, `?` and `[...]` in folder names: `demo-v?` read demo-v1 too,
    and a build named `*` matched the hidden staging folder of another build, which broke the union view."""
    import pyarrow.parquet as pq

    out = tmp_path / "c*ts?"
    names = ["demo-v1", "demo-v?", "*", "a[1]", "a1"]
    for n in names:
        _copy_build(demo_build, out / n)
    staging = _copy_build(demo_build, out / ".old.staging")  # a build in progress: never read
    small = pq.read_table(staging / "catalog.parquet").slice(0, 7)
    pq.write_table(small, staging / "catalog.parquet")
    for n in ("a1", "demo-v1"):  # each catalog its own size: a view reading two would show it
        pq.write_table(small.slice(0, 3 if n == "a1" else 5), out / n / "catalog.parquet")
    _copy_build(demo_build, tmp_path / "cats" / "demo")  # a sibling of --out that `c*ts?` would match
    proc = _query("SELECT catalog, count(*) AS n FROM catalogs GROUP BY 1 ORDER BY 1", out, home, tmp_path,
                  "--format", "json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == [{"catalog": "*", "n": 360}, {"catalog": "a1", "n": 3},
                                       {"catalog": "a[1]", "n": 360}, {"catalog": "demo-v1", "n": 5},
                                       {"catalog": "demo-v?", "n": 360}]
    proc = _query('SELECT count(*) AS n FROM "demo_v_"', out, home, tmp_path, "--format", "json")
    assert proc.returncode == 0 and json.loads(proc.stdout) == [{"n": 360}], proc.stderr
    _refused(_query(f"SELECT * FROM read_parquet('{out}/[.]old.staging/catalog.parquet')", out, home, tmp_path),
             "disabled by configuration")


def test_build_names_that_could_never_be_queried_are_refused(sample_root, tmp_path):
    out = tmp_path / "out"
    for name, message in [("catalogs", "the union of all catalogs")]:
        proc = run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--name", name,
                       check=False)
        _refused(proc, message, "--name")
    run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--name", "a-b", "--workers", "1",
            "--no-check-leakage")
    proc = run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--name", "a.b", check=False)
    _refused(proc, "cannot be queried beside", "'a_b'")
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["a-b"]


def test_a_too_deep_expression_is_not_told_to_use_set(tmp_path, home):
    """Issue 26 item 12: DuckDB's parser says `Use "SET max_expression_depth TO x"`, which the sandbox refuses."""
    for sql in ("SELECT " + "(" * 1200 + "1" + ")" * 1200, "SELECT " + "1 + " * 3000 + "1"):
        line = _query(sql, tmp_path, home, tmp_path).stderr.strip()
        _refused(_query(sql, tmp_path, home, tmp_path), "Max expression depth", "less nesting")
        assert "SET" not in line, line


def test_query_literals_missing_out_and_explain_rules(tmp_path):
    from builders.query import QueryError, _check_explain, built_catalogs, check_read_only, quote_literal

    assert quote_literal("it's") == "'it''s'"
    with pytest.raises(ValueError, match="NUL byte"):
        quote_literal("a\x00b")
    assert built_catalogs(tmp_path / "nowhere") == {}
    with pytest.raises(QueryError, match="only as EXPLAIN SELECT"):
        _check_explain("SELECT 1")
    assert check_read_only("EXPLAIN SELECT 1") == ["EXPLAIN SELECT 1"]


def test_query_over_an_empty_out_has_no_union_view_and_refuses_file_access(tmp_path):
    from builders.query import UNION_VIEW, QueryError, execute, open_catalogs

    (tmp_path / "out").mkdir()
    cats = open_catalogs(tmp_path / "out")
    assert cats.views == {}
    with pytest.raises(QueryError, match="does not exist"):
        execute(cats, f"SELECT * FROM {UNION_VIEW}", tmp_path / "out")
    secret = tmp_path / "secret.csv"
    secret.write_text("a\n1\n")
    with pytest.raises(QueryError, match="no other files, URLs or extensions"):
        execute(cats, f"SELECT * FROM read_csv('{secret}')")
    with pytest.raises(QueryError) as got:  # any other SQL error: its first line, no hint
        execute(cats, "SELECT 'a' + 1")
    assert "(" not in str(got.value).split("Error", 1)[0] and "views" not in str(got.value)


def test_query_cli_csv_to_a_file_and_a_table_cut_at_max_rows(demo_build, tmp_path):
    from tests.helpers import run_cli

    out = str(demo_build.parent)
    target = tmp_path / "ids.csv"
    run_cli("query", "SELECT id, source FROM demo ORDER BY id LIMIT 3", "--out", out, "-f", "csv", "-o", str(target))
    lines = target.read_text().splitlines()
    assert lines[0] == "id,source" and len(lines) == 4 and lines[1].split(",")[1] in ("imagenet", "coco")
    proc = run_cli("query", "SELECT id FROM demo ORDER BY id", "--out", out, "--max-rows", "2")
    assert "(360 rows, 2 shown; --max-rows or --format csv for all)" in proc.stderr
    ids = sorted(pq.read_table(demo_build / "catalog.parquet", columns=["id"]).column("id").to_pylist())
    assert ids[0] in proc.stdout and ids[1] in proc.stdout and ids[2] not in proc.stdout


def test_warnings_without_a_callback_are_logged_and_a_report_view_name_taken_is_skipped(demo_build, tmp_path, caplog):
    """Without `on_warning` a skipped catalog or report is a log warning. A catalog whose view name is that of
    another build's report (`B--duplicates` -> b__duplicates, beside build `b`'s duplicates.parquet) keeps the
    name; the report is left out, named, and so is a report file that does not read."""
    from builders.query import connect, open_catalogs

    out = tmp_path / "out"
    _copy_build(demo_build, out / "B--duplicates")
    shutil.copy(demo_build / "catalog.parquet", _copy_build(demo_build, out / "b") / "duplicates.parquet")
    (out / "b" / "leakage.parquet").write_bytes(b"PAR1 cut short")  # a damaged report: skipped, named
    (_copy_build(demo_build, out / "broken") / "catalog.parquet").write_bytes(b"PAR1 not a parquet file")
    with caplog.at_level("WARNING", logger="builders.query"):
        cats = open_catalogs(out)
    assert cats.views == {"B--duplicates": "b__duplicates", "b": "b"} and cats.reports == {}
    taken = (f"skipping report {out / 'b' / 'duplicates.parquet'}: its view name 'b__duplicates' is already taken "
             f"by catalog {out / 'B--duplicates'}")
    assert cats.warnings[0] == taken and len(cats.warnings) == 3
    assert cats.warnings[1].startswith(f"skipping report {out / 'b' / 'leakage.parquet'}: it does not read (")
    assert cats.warnings[2].startswith(f"skipping catalog {out / 'broken'}: ")
    assert "b__leakage" not in {r[0] for r in cats.con.execute("SELECT view_name FROM duckdb_views()").fetchall()}
    assert [r.getMessage() for r in caplog.records] == cats.warnings
    rows = connect(out).execute("SELECT count(*) FROM b__duplicates").fetchone()[0]
    assert rows == pq.read_metadata(demo_build / "catalog.parquet").num_rows  # the catalog, not the report


def test_sql_that_is_not_text_is_one_line():
    """A query from argv bytes that are not UTF-8 (a lone surrogate) was DuckDB's several-line TypeError."""
    with pytest.raises(QueryError) as info:
        check_read_only("SELECT 'caf\udce9'")
    assert str(info.value) == ("SQL does not parse: character 11 is not text (bytes that are not UTF-8?); give the "
                               "query as UTF-8 text")


class _Connection:
    """Stands in for a DuckDB connection inside `execute`: its query raises `error`, or (error None) ends 0.3 s
    after interrupt() (DuckDB's own end within milliseconds, before the waiting thread looks again)."""

    def __init__(self, error=None):
        import threading

        self.error, self.interrupted, self.ended = error, threading.Event(), threading.Event()

    def sql(self, query):
        import time

        import duckdb

        try:
            if self.error is not None:
                raise self.error
            self.interrupted.wait(10)
            time.sleep(0.3)
            raise duckdb.InterruptException("INTERRUPT Error: Interrupted!")
        finally:
            self.ended.set()

    def interrupt(self):
        self.interrupted.set()


def test_ctrl_c_waits_for_the_interrupted_query_and_other_errors_pass_through():
    import _thread
    import signal
    import threading

    from builders.query import execute

    con = _Connection()
    # interrupt_main does nothing while SIGINT is SIG_IGN, as a process started in the background (`cmd &` from a
    # script) inherits it: Python's own handler for the length of this test
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        timer = threading.Timer(0.3, _thread.interrupt_main)
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            execute(con, "SELECT 1")
        timer.join()
    finally:
        signal.signal(signal.SIGINT, previous)
    assert con.interrupted.is_set() and con.ended.is_set()  # interrupted, and ended before Ctrl-C went on up
    bug = RuntimeError("not an SQL error")
    with pytest.raises(RuntimeError) as info:
        execute(_Connection(bug), "SELECT 1")
    assert info.value is bug  # a bug keeps its own exception (and traceback), not a QueryError
