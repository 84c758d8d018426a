"""SQL over built catalogs with DuckDB: every `<out>/<name>/catalog.parquet` that has a build.json is a
view named after it (`inet-241k` -> `inet_241k`), and `catalogs` is the union of all of them with a
`catalog` column. Only read statements are accepted."""

from __future__ import annotations

from pathlib import Path

import duckdb

from .recipes import view_name

READ_ONLY_TYPES = {"SELECT", "EXPLAIN"}


class QueryError(Exception):
    pass


def built_catalogs(out: Path) -> dict[str, Path]:
    """name -> catalog.parquet for every complete build under `out`."""
    out = Path(out)
    if not out.is_dir():
        return {}
    return {d.name: d / "catalog.parquet" for d in sorted(out.iterdir())
            if (d / "catalog.parquet").is_file() and (d / "build.json").is_file()}


def _sql_str(path: Path) -> str:
    return "'" + str(path).replace("'", "''") + "'"


def connect(out: Path, extra: dict[str, Path] | None = None) -> duckdb.DuckDBPyConnection:
    con = duckdb.connect(":memory:")
    catalogs = built_catalogs(out) | dict(extra or {})
    parts = []
    for name, path in catalogs.items():
        view = view_name(name)
        con.execute(f'CREATE VIEW "{view}" AS SELECT * FROM read_parquet({_sql_str(path)})')
        parts.append(f"SELECT '{name}' AS catalog, * FROM \"{view}\"")
    if parts:
        con.execute("CREATE VIEW catalogs AS " + " UNION ALL BY NAME ".join(parts))
    return con


def check_read_only(sql: str) -> None:
    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryError(f"SQL does not parse: {str(exc).splitlines()[0]}") from None
    if not statements:
        raise QueryError("no SQL statement given")
    for st in statements:
        kind = st.type.name
        if kind not in READ_ONLY_TYPES:
            raise QueryError(f"only read queries (SELECT, WITH, EXPLAIN) are allowed, got {kind}")


def run(sql: str, out: Path) -> duckdb.DuckDBPyRelation | None:
    check_read_only(sql)
    con = connect(out)
    try:
        return con.sql(sql)
    except duckdb.Error as exc:
        hint = ""
        if "does not exist" in str(exc):
            names = ", ".join(view_name(n) for n in built_catalogs(out)) or "none"
            hint = f" (views under {out}: {names}, plus 'catalogs')"
        raise QueryError(str(exc).splitlines()[0] + hint) from None
