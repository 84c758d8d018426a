"""SQL over built catalogs with DuckDB: every `<out>/<name>/catalog.parquet` of a finished build (its build.json
parses: `slotmim_core.catalogs.is_finished`) is a view named after it (`inet-241k` -> `inet_241k`), and
`catalogs` is the union of all of them with a `catalog` column. A build's report tables are views too:
`<view>__duplicates`, `<view>__near_duplicates`, `<view>__leakage` and `<view>__rejects` (where the build wrote
that file).

The connection reads the catalogs and nothing else, by two mechanisms together:

- a statement check by DuckDB's own parser: only SELECT statements pass (WITH, VALUES, DESCRIBE, SUMMARIZE
  and SHOW parse as SELECT), and EXPLAIN only of a SELECT and without ANALYZE (EXPLAIN ANALYZE executes
  its statement, so `EXPLAIN ANALYZE COPY ... TO` would write);
- DuckDB's sandbox, set after the views exist: `allowed_paths` is the catalog files, external access is
  off (no other file, no URL, no glob), `allowed_directories` is empty (spilling to disk is off: DuckDB
  would otherwise allow its temp folder, `<cwd>/.tmp/`), extensions are neither installed nor loaded on demand, and the
  configuration is locked so no statement can undo any of it.

Folder names are user data: they reach SQL only as properly quoted identifiers and literals. A folder
that cannot be served (a catalog.parquet that does not read, a view name another folder already has, a
name that is reserved) is skipped with a one-line warning; the other catalogs stay queryable.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import pyarrow as pa

from slotmim_core.catalogs import CATALOG_FILE, finished_builds

from .recipes import UNION_VIEW, view_name

log = logging.getLogger(__name__)

REPORT_TABLES = ("duplicates", "near_duplicates", "leakage", "rejects")  # <build>/<name>.parquet
DEFAULT_TIMEOUT_S = 60.0  # `builders query --timeout` and the viewer's SQL box: a runaway query is stopped


class QueryError(Exception):
    pass


def quote_ident(name: str) -> str:
    """A DuckDB identifier, double-quoted, embedded quotes doubled."""
    return '"' + name.replace('"', '""') + '"'


def quote_literal(value: str) -> str:
    """A DuckDB string literal (standard SQL: no backslash escapes), embedded quotes doubled."""
    if "\x00" in value:
        raise ValueError("a NUL byte cannot be part of an SQL string")
    return "'" + value.replace("'", "''") + "'"


def glob_literal(path: str | Path) -> str:
    """`path` as a DuckDB file pattern that matches exactly that file: `read_parquet` expands `*`, `?` and `[...]`
    (so a folder named `demo-v?` or `*` would read other catalogs, or the hidden staging folder of a build in
    progress); each is escaped as a one-character class. DuckDB's globs have no other metacharacter (a
    backslash is literal)."""
    return "".join(f"[{ch}]" if ch in "*?[" else ch for ch in str(path))


def built_catalogs(out: Path) -> dict[str, Path]:
    """name -> catalog.parquet for every finished build under `out` (the core's one rule: its build.json parses)."""
    return {name: folder / CATALOG_FILE for name, folder in finished_builds(out).items()}


@dataclass
class Catalogs:
    """A sandboxed connection and what it serves."""
    con: duckdb.DuckDBPyConnection
    views: dict[str, str] = field(default_factory=dict)  # catalog name -> view name
    paths: dict[str, Path] = field(default_factory=dict)  # catalog name -> catalog.parquet
    warnings: list[str] = field(default_factory=list)
    on_warning: object = None  # called with each warning instead of logging it
    reports: dict[str, dict[str, str]] = field(default_factory=dict)  # catalog -> report table -> view
    report_files: list[Path] = field(default_factory=list)

    def cursor(self) -> duckdb.DuckDBPyConnection:
        """A cursor on the same (sandboxed, locked) database, for use from another thread."""
        return self.con.cursor()


def _warn(cats: Catalogs, message: str) -> None:
    cats.warnings.append(message)
    if cats.on_warning is not None:
        cats.on_warning(message)
    else:
        log.warning("%s", message)


def open_catalogs(out: Path, extra: dict[str, Path] | None = None, on_warning=None) -> Catalogs:
    """Creates the views over every build under `out` (plus `extra`), then locks the connection down."""
    # No spilling: DuckDB adds its temp_directory (default `.tmp` under the process's cwd) to the folders a
    # locked connection may read, which would open every file there to queries.
    con = duckdb.connect(":memory:", config={"autoinstall_known_extensions": False,
                                             "autoload_known_extensions": False, "temp_directory": ""})
    cats = Catalogs(con, on_warning=on_warning)
    taken = {UNION_VIEW: "the union of all catalogs"}
    union_parts: list[str] = []
    for name, path in (built_catalogs(out) | dict(extra or {})).items():
        view = view_name(name)
        where = f"{Path(path).parent}"
        if view in taken:
            _warn(cats, f"skipping catalog {where}: its view name {view!r} is already taken by {taken[view]}; "
                        f"rename the folder")
            continue
        try:
            lit = quote_literal(glob_literal(path))
            con.execute(f"DESCRIBE SELECT * FROM read_parquet({lit})")  # reads the footer: fails if corrupt
            con.execute(f"CREATE VIEW {quote_ident(view)} AS SELECT * FROM read_parquet({lit})")
        except (duckdb.Error, ValueError, UnicodeError) as exc:
            _warn(cats, f"skipping catalog {where}: catalog.parquet does not read "
                        f"({str(exc).splitlines()[0]}); rebuild it")
            _drop(con, view)
            continue
        part = f"SELECT {quote_literal(name)} AS catalog, * FROM {quote_ident(view)}"
        try:  # the union binds every part: a catalog whose columns clash with the others stays out of it
            con.execute(f"CREATE OR REPLACE VIEW {UNION_VIEW} AS " + " UNION ALL BY NAME ".join([*union_parts, part]))
            union_parts.append(part)
        except duckdb.Error as exc:
            _warn(cats, f"catalog {where} is left out of {UNION_VIEW!r}: {str(exc).splitlines()[0]}")
        taken[view] = f"catalog {where}"
        cats.views[name] = view
        cats.paths[name] = Path(path)
        _report_views(con, cats, name, view, taken)
    if union_parts:
        con.execute(f"CREATE OR REPLACE VIEW {UNION_VIEW} AS " + " UNION ALL BY NAME ".join(union_parts))
    else:
        _drop(con, UNION_VIEW)
    # The escaped pattern of a name with glob characters is checked against allowed_paths as it is, then the one
    # file it matches: both are allowed (the pattern matches nothing else).
    _lock_down(con, sorted({s for p in [*cats.paths.values(), *cats.report_files] for s in (str(p), glob_literal(p))}))
    return cats


def _report_views(con, cats: Catalogs, name: str, view: str, taken: dict[str, str]) -> None:
    """`<view>__<table>` over each report file the build wrote; one that does not read is skipped with a warning."""
    build = cats.paths[name].parent
    for table in REPORT_TABLES:
        path = build / f"{table}.parquet"
        rview = f"{view}__{table}"
        if not path.is_file():
            continue
        if rview in taken:
            _warn(cats, f"skipping report {path}: its view name {rview!r} is already taken by {taken[rview]}")
            continue
        try:
            lit = quote_literal(glob_literal(path))
            con.execute(f"CREATE VIEW {quote_ident(rview)} AS SELECT * FROM read_parquet({lit})")
            con.execute(f"DESCRIBE {quote_ident(rview)}")
        except (duckdb.Error, ValueError, UnicodeError) as exc:
            _warn(cats, f"skipping report {path}: it does not read ({str(exc).splitlines()[0]})")
            _drop(con, rview)
            continue
        taken[rview] = f"report {path}"
        cats.reports.setdefault(name, {})[table] = rview
        cats.report_files.append(path)


def _drop(con, view: str) -> None:
    try:
        con.execute(f"DROP VIEW IF EXISTS {quote_ident(view)}")
    except duckdb.Error:
        pass


def _lock_down(con: duckdb.DuckDBPyConnection, files: list[str]) -> None:
    con.execute("SET allowed_paths = ?", [files])
    con.execute("SET enable_external_access = false")
    con.execute("SET autoinstall_known_extensions = false")
    con.execute("SET autoload_known_extensions = false")
    con.execute("SET lock_configuration = true")


def connect(out: Path, extra: dict[str, Path] | None = None) -> duckdb.DuckDBPyConnection:
    return open_catalogs(out, extra).con


def _tokens(sql: str) -> list[tuple[int, str, str]]:
    """(offset, type, lower-case text) of each non-comment token."""
    toks = duckdb.tokenize(sql)
    out = []
    for i, (off, kind) in enumerate(toks):
        end = toks[i + 1][0] if i + 1 < len(toks) else len(sql)
        if kind.name != "comment":
            out.append((off, kind.name, sql[off:end].strip().lower()))
    return out


def _check_explain(query: str) -> None:
    toks = _tokens(query)
    if not toks or toks[0][2] != "explain":
        raise QueryError("EXPLAIN is allowed only as EXPLAIN SELECT ...")
    rest = toks[1:]
    if rest and rest[0][2] in ("analyze", "analyse"):
        raise QueryError("EXPLAIN ANALYZE is not allowed: it executes its statement (plain EXPLAIN shows the plan)")
    if rest and rest[0][2] == "(":
        raise QueryError("EXPLAIN with options is not allowed: write EXPLAIN SELECT ...")
    inner = query[rest[0][0]:] if rest else ""
    try:
        inner_sts = duckdb.extract_statements(inner)
    except duckdb.Error:
        inner_sts = []
    if len(inner_sts) != 1 or inner_sts[0].type.name != "SELECT":
        kind = inner_sts[0].type.name if len(inner_sts) == 1 else "something else"
        raise QueryError(f"EXPLAIN is allowed only of a SELECT, got EXPLAIN {kind}")


def check_read_only(sql: str) -> list[str]:
    """The statements of `sql` if every one is a read (SELECT, or EXPLAIN of a SELECT); QueryError otherwise."""
    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryError(f"SQL does not parse: {_sandbox_advice(str(exc).splitlines()[0])}") from None
    except (TypeError, UnicodeError) as exc:  # a lone surrogate: argv bytes that are not UTF-8
        bad = [i for i, ch in enumerate(sql) if 0xD800 <= ord(ch) <= 0xDFFF] if isinstance(sql, str) else []
        why = (f"character {bad[0]} is not text (bytes that are not UTF-8?)" if bad
               else str(exc).splitlines()[0])  # DuckDB's TypeError lists its signature on further lines
        raise QueryError(f"SQL does not parse: {why}; give the query as UTF-8 text") from None
    if not statements:
        raise QueryError("no SQL statement given")
    for st in statements:
        kind = st.type.name
        if kind == "EXPLAIN":
            _check_explain(st.query)
        elif kind != "SELECT":
            raise QueryError(f"only read queries (SELECT, WITH, EXPLAIN SELECT) are allowed, got {kind}")
    return [st.query for st in statements]


def execute(cats: Catalogs | duckdb.DuckDBPyConnection, sql: str, out: Path | None = None,
            timeout_s: float | None = None):
    """Checks `sql`, runs it on the sandboxed connection and returns the last statement's result as a
    pyarrow Table. Every refusal or SQL error is a one-line QueryError; so is a query stopped after
    `timeout_s` seconds (None or 0: no limit).

    The statements run in a worker thread while this one waits: a Python signal handler runs only between
    bytecodes of the main thread, never while it is inside DuckDB, so Ctrl-C would otherwise wait for the
    query to end. On KeyboardInterrupt (in the main thread) the query is interrupted (DuckDB's
    `interrupt()`) and the KeyboardInterrupt goes on up."""
    queries = check_read_only(sql)
    con = cats.cursor() if isinstance(cats, Catalogs) else cats
    done: dict = {}
    finished = threading.Event()  # waited on, not Thread.join: a join that Ctrl-C interrupts marks the thread done

    def work():
        try:
            for q in queries:  # at least one, each a SELECT or EXPLAIN SELECT: each gives a relation
                rel = con.sql(q)
            tbl = rel.arrow()
            done["table"] = tbl.read_all() if hasattr(tbl, "read_all") else tbl
        except BaseException as exc:  # noqa: BLE001 - handed to the waiting thread, which raises it
            done["error"] = exc
        finally:
            finished.set()

    deadline = time.monotonic() + timeout_s if timeout_s else None
    timed_out = False
    worker = threading.Thread(target=work, name="builders-query", daemon=True)
    worker.start()
    try:
        while not finished.wait(0.1):
            if deadline is not None and time.monotonic() >= deadline and not timed_out:
                timed_out = True
                con.interrupt()
    except KeyboardInterrupt:
        con.interrupt()
        while not finished.wait(0.1):  # the interrupted query ends at its next check, within milliseconds
            pass
        worker.join()  # its DuckDB objects are released before the process may exit
        raise
    worker.join()
    if "table" in done and not timed_out:
        return done["table"]
    exc = done.get("error")
    if timed_out:
        raise QueryError(f"the query ran longer than {timeout_s:g} s and was stopped; narrow it (WHERE, LIMIT) "
                         "or allow more time (--timeout SECONDS, 0 for none)")
    if isinstance(exc, duckdb.Error):
        raise QueryError(_error_line(exc, cats, out)) from None
    raise exc


def _sandbox_advice(msg: str) -> str:
    """DuckDB's message, less advice the locked connection refuses (SET is not a read): "Use SET max_expression_depth
    TO x to increase ..." becomes what a user can do."""
    if "SET " in msg and "max_expression_depth" in msg:
        head = msg.split(" Use ", 1)[0].rstrip()
        return f"{head} (the limit is fixed here: write the expression with less nesting)"
    return msg


def _error_line(exc: duckdb.Error, cats, out: Path | None) -> str:
    msg = _sandbox_advice(str(exc).splitlines()[0])
    hint = ""
    if "does not exist" in msg and isinstance(cats, Catalogs):
        names = ", ".join(cats.views.values()) or "none"
        hint = f" (views{f' under {out}' if out else ''}: {names}, plus {UNION_VIEW!r})"
    elif "disabled by configuration" in msg or "Permission Error" in msg:
        hint = " (queries read the catalogs' views only: no other files, URLs or extensions)"
    return msg + hint


def python_values(column: pa.ChunkedArray | pa.Array) -> list:
    """The values of one result column as Python objects. Values Python cannot hold (DuckDB's infinite dates
    and timestamps, years past 9999, ...) make pyarrow's conversion raise: such a column is rendered as
    DuckDB's own text for each value instead (our fixed SQL, on a private connection that reads only this
    in-memory column)."""
    try:
        return column.to_pylist()
    except (OverflowError, ValueError, TypeError, NotImplementedError, pa.ArrowException):
        with duckdb.connect(":memory:", config={"enable_external_access": False}) as con:
            rel = con.from_arrow(pa.table({"v": column}))
            return [row[0] for row in rel.project("CAST(v AS VARCHAR)").fetchall()]


def python_rows(tbl: pa.Table) -> list[dict]:
    """The rows of a result as dicts of Python values (see `python_values`)."""
    columns = [python_values(tbl.column(i)) for i in range(tbl.num_columns)]
    names = tbl.column_names
    return [dict(zip(names, values)) for values in zip(*columns)] if columns else [{} for _ in range(tbl.num_rows)]


def run(sql: str, out: Path, on_warning=None, timeout_s: float | None = DEFAULT_TIMEOUT_S):
    """`builders query`: the result of `sql` over the builds under `out`, as a pyarrow Table."""
    check_read_only(sql)  # refuse before touching any catalog
    return execute(open_catalogs(out, on_warning=on_warning), sql, out, timeout_s=timeout_s)
