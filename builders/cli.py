"""The `builders` command line: list, sample-data, build, query, stats, verify (`serve` is added on top by
`viewer.cli`, the console script's entry point, so the builder never imports the viewer)."""

from __future__ import annotations

import contextlib
import json
import math
import sys
from pathlib import Path
from typing import Literal, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from slotmim_core.atomic import atomic_path, write_error
from slotmim_core.catalogs import BadCatalog, BuildInfo, catalogs_root, data_root, inside, resolve_catalog
from slotmim_core.cli import App
from slotmim_core.errors import UserError
from slotmim_core.log import ProgressLines

from .recipes import all_recipes

app = App(no_args_is_help=True,
          help="Build, query and check pre-training datasets (Parquet catalogs + webdataset shards).")
console = Console(stderr=True, soft_wrap=True)  # messages stay whole lines in a log file or a pipe
out_console = Console()


def default_data_root() -> Path:
    return data_root()


def default_out() -> Path:
    return catalogs_root()


def fail(message: str, code: int = 2) -> None:
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)  # text, not markup
    raise typer.Exit(code)


class RateColumn(ProgressColumn):
    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        return Text(f"{speed:,.0f} img/s" if speed else "- img/s", style="progress.data.speed")


class RichReporter:
    def __init__(self):
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), RateColumn(), TimeElapsedColumn(), TextColumn("ETA"),
                                 TimeRemainingColumn(), console=console, transient=False)
        self.task = None

    def __enter__(self):
        self.progress.start()
        return self

    def __exit__(self, *exc):
        self.progress.stop()

    def phase(self, name, total=None):
        self.task = self.progress.add_task(name, total=total)

    def advance(self, n):
        if self.task is not None and n:
            self.progress.advance(self.task, n)

    def done(self):
        if self.task is not None:
            t = self.progress.tasks[self.task]
            self.progress.update(self.task, total=t.completed)
            self.progress.stop_task(self.task)

    def message(self, text):
        self.progress.console.print(text)


class PlainReporter:
    """The build's progress as plain lines (stderr is not a terminal): one line every
    $SLOTMIM_PROGRESS_EVERY seconds (10) per phase with count, rate and ETA, and a final line per phase."""

    def __init__(self):
        self.current: ProgressLines | None = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:  # no "done" line for a phase an error or Ctrl-C cut short
            self.done()

    def phase(self, name, total=None):
        self.done()
        self.current = ProgressLines(name, total)

    def advance(self, n):
        if self.current is not None and n:
            self.current.advance(n)

    def done(self):
        if self.current is not None:
            self.current.finish()
            self.current = None

    def message(self, text):
        print(text, file=sys.stderr, flush=True)


def reporter() -> RichReporter | PlainReporter:
    """Rich bars at a terminal; plain lines (nothing cut to a width) in a log file, a pipe or CI."""
    return RichReporter() if console.is_terminal else PlainReporter()


def build_dir_for(name: str, out: Path) -> Path:
    """The build folder ``name`` names (a folder, its catalog.parquet, or a build name under ``out``), by the core's
    one rule (a finished build has its build.json); whether that build.json parses is for the command to say."""
    return resolve_catalog(name, out)


@app.command("list")
def list_cmd(data_root: Path = typer.Option(None, help="Raw-data root [env SLOTMIM_DATA, default ./datasets]")):
    """The recipes and sources that exist, their sizes and where each expects its raw data."""
    from .sources import get_source, source_names  # start-up: the readers pull numpy and pyarrow

    data_root = data_root or default_data_root()
    t = Table(title="recipes", title_justify="left")
    for col in ("recipe", "images", "type", "sources", "description"):
        t.add_column(col)
    for name, r in sorted(all_recipes().items()):
        srcs = ", ".join(f"{c.source}[{'+'.join(c.splits or ())}]" if c.splits else c.source for c in r.components)
        t.add_row(name, f"{r.size:,}" if r.size else "all", r.type, srcs, r.description)
    out_console.print(t)
    s = Table(title=f"sources (data root: {data_root})", title_justify="left")
    for col in ("source", "kind", "expects", "present"):
        s.add_column(col)
    for name in source_names():
        src = get_source(name)
        if not src.needs_raw_data:  # the simulators render their frames: nothing to look for under the root
            s.add_row(name, src.kind, src.layout, "[cyan]not needed[/] (simulated)")
            continue
        present = (data_root / src.dirname).is_dir()
        s.add_row(name, src.kind, src.layout, "[green]yes[/]" if present else "[dim]no[/]")
    out_console.print(s)


@app.command("sample-data")
def sample_data_cmd(directory: Path = typer.Argument(..., help="Folder to create (must be new or empty)")):
    """Write the embedded sample raw tree (ImageNet, COCO and VOC layouts), generated procedurally."""
    from .sample_data import SAMPLE_IMAGES, write_sample_tree  # kept off the CLI's start-up
    try:
        with reporter() as rep:
            rep.phase(f"writing the sample tree to {directory}", total=SAMPLE_IMAGES)
            counts = write_sample_tree(directory, on_image=rep.advance)
            rep.done()
    except FileExistsError as exc:
        fail(str(exc))
    console.print(f"wrote {sum(counts.values())} images to {directory}: "
                  + ", ".join(f"{k} {v}" for k, v in counts.items()))


@app.command()
def build(
    recipe: str = typer.Argument(..., help="Recipe name (see `builders list`) or path to a recipe .toml"),
    data_root: Optional[Path] = typer.Option(None, help="Raw-data root [env SLOTMIM_DATA, default ./datasets]"),
    out: Optional[Path] = typer.Option(None, help="Output root [env SLOTMIM_CATALOGS, default ./catalogs]"),
    workers: int = typer.Option(0, min=0, help="Worker processes, each writing whole shards (0 = all cores)"),
    seed: int = typer.Option(0, help="Sampling seed: the sample is a function of (seed, id) only"),
    size: Optional[int] = typer.Option(None, help="Build a smaller subset (nested in every larger one)"),
    max_side: int = typer.Option(512, min=0, help="Shorter side of stored images at most this (0 = originals)"),
    shard_size_mb: Optional[float] = typer.Option(None,
                                                  help="Target shard size in MB [default: 1000, or the recipe's]"),
    quality: int = typer.Option(90, min=1, max=100, help="JPEG quality of re-encoded images"),
    decode_check: bool = typer.Option(False, help="Fully decode passed-through JPEGs too (default: marker check)"),
    name: Optional[str] = typer.Option(None, help="Output folder name (default: the recipe name)"),
    check_leakage: bool = typer.Option(True, help="Hash the plan against the evaluation sets under the data root "
                                                  "(COCO val2017, VOC 2012 val, ImageNet val) and report overlaps"),
    decontaminate: bool = typer.Option(False, help="Drop images that equal an evaluation image (exact hash)"),
    near_dups: Optional[Literal["off", "report", "remove"]] = typer.Option(
        None, help="Perceptual-hash near duplicates: off, report or remove "
                                                       "[default: the recipe's [dedup] table, else off]"),
    near_dup_distance: Optional[int] = typer.Option(
        None, min=0, max=16, help="Near-duplicate threshold in bits of the 64-bit pHash [default 3]"),
    engine: Literal["local", "serial", "processes", "ray"] = typer.Option(
        "local", help="Where shard tasks run: local (= processes: worker processes), serial (in this process) "
                      "or ray (a Ray cluster; data root and --out on a file system every node sees)"),
    ray_address: Optional[str] = typer.Option(None, help="--engine ray: the cluster's address (e.g. auto, "
                                                         "ray://head:10001) [env RAY_ADDRESS, else a local Ray]"),
):
    """Build a recipe into OUT/NAME/{catalog.parquet, shards/, build.json, rejects.parquet}."""
    from .build import BuildOptions  # the build driver (pyarrow, duckdb, PIL): kept off the CLI's start-up
    from .build import build as run_build  # (as above; looked up per call)

    if name is not None:
        inside(out or default_out(), name)  # a safe folder name that stays inside --out, before anything is written
    if shard_size_mb is not None and not (math.isfinite(shard_size_mb) and shard_size_mb > 0):
        fail(f"--shard-size-mb {shard_size_mb}: expected a positive number of megabytes")
    opts = BuildOptions(recipe=recipe, data_root=data_root or default_data_root(), out=out or default_out(),
                        workers=workers, seed=seed, size=size, max_side=max_side, shard_size_mb=shard_size_mb,
                        quality=quality, decode_check=decode_check, name=name,
                        check_leakage=check_leakage, decontaminate=decontaminate, near_duplicates=near_dups,
                        near_max_distance=near_dup_distance, engine=engine, ray_address=ray_address)
    try:
        with reporter() as rep:
            info = run_build(opts, rep)
    except UserError as exc:  # BuildError, RecipeError, BadName, LayoutError: one line, exit 2
        fail(str(exc))
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/]: finished shards are kept; rerun the same command to resume")
        raise typer.Exit(130) from None
    out_dir = opts.out / (name or info["recipe"])
    rej = sum(info["rejects"].values())
    console.print(f"[bold green]built[/] {info['recipe']}: {info['images']:,} images in {len(info['shards'])} shards "
                  f"({info['timings']['total_s']:.1f} s, {info['passthrough']:,} passed through) -> {out_dir}")
    if rej:
        console.print(f"[yellow]{rej} rejected[/] ({', '.join(f'{k}: {v}' for k, v in info['rejects'].items())}); "
                      f"see {out_dir / 'rejects.parquet'}")
    for msg in info.get("warnings", []):
        console.print(f"[yellow]warning:[/] {msg}")


@app.command()
def query(
    sql: str = typer.Argument(..., help="SQL; every built catalog is a view (inet-241k -> inet_241k), "
                                        "plus `catalogs`, the union of all with a `catalog` column"),
    out: Optional[Path] = typer.Option(None, help="Output root holding the builds [env SLOTMIM_CATALOGS]"),
    format: Literal["table", "csv", "json", "parquet"] = typer.Option("table", "--format", "-f",
                                                                       help="Output format"),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Write the result here (needed for parquet)"),
    max_rows: int = typer.Option(100, help="Rows shown in table format"),
    timeout: float = typer.Option(60.0, min=0,  # = query.DEFAULT_TIMEOUT_S (a test checks)
                                  help="Stop the query after this many seconds, 0 for no limit "
                                       "(the viewer's SQL box stops at 60 s too)"),
):
    """Run a read-only DuckDB query over the built catalogs (Ctrl-C stops it)."""
    from .query import QueryError, python_rows, run  # duckdb: kept off the CLI's start-up

    if format not in ("table", "csv", "json", "parquet"):
        fail(f"--format {format!r}: expected table, csv, json or parquet")
    if format == "parquet" and output is None:
        fail("--format parquet needs --output FILE.parquet")
    if output is not None:
        _check_output_file(output)
    out = out or default_out()
    try:
        tbl = run(sql, out, timeout_s=timeout or None,
                  on_warning=lambda m: console.print(f"[yellow]warning:[/] {escape(m)}", highlight=False,
                                                     soft_wrap=True))
    except QueryError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        fail("interrupted: the query was stopped", code=130)
    try:
        _write_result(tbl, format, output, max_rows, python_rows)
    except KeyboardInterrupt:
        fail("interrupted: nothing was written" if output else "interrupted", code=130)
    except OSError as exc:
        message = write_error(exc, output or "standard output")
        if message is None and output is not None:
            message = f"cannot write {output} ({exc.strerror or exc})"
        if message is None:
            raise
        fail(f"{message}; nothing was written" if output else message)


def _check_output_file(output: Path) -> None:
    """`-o FILE`: its folder must exist, and FILE must not be a folder (refused before the query runs)."""
    if output.is_dir():
        fail(f"--output {output} is a folder; give a file name inside it (e.g. {output / 'result.csv'})")
    parent = output.parent
    if not parent.is_dir():
        fail(f"--output {output}: the folder {parent} does not exist; create it or pick another path")
    if output.exists() and not output.is_file():
        fail(f"--output {output} exists and is not a regular file; pick another path")


def _write_result(tbl, format: str, output: Path | None, max_rows: int, python_rows) -> None:
    """The result on stdout, or written to `output` atomically (a temporary renamed once complete: a full disk or
    Ctrl-C leaves the old file or none, never a truncated one)."""
    if format == "parquet":
        import pyarrow.parquet as pq

        with atomic_path(output) as tmp:
            pq.write_table(tbl, tmp)
        console.print(f"wrote {output}")
        return
    with contextlib.ExitStack() as stack:
        if output is not None:
            tmp = stack.enter_context(atomic_path(output))
            stream = stack.enter_context(open(tmp, "w", newline="", encoding="utf-8"))
        else:
            stream = sys.stdout
        if format == "table":
            t = Table(*tbl.column_names)
            for row in python_rows(tbl.slice(0, max_rows)):
                t.add_row(*(Text("" if v is None else str(v)) for v in row.values()))  # values are data, not markup
            (Console(file=stream) if output else out_console).print(t)
        elif format == "csv":
            import csv
            w = csv.writer(stream)
            w.writerow(tbl.column_names)
            for row in python_rows(tbl):
                w.writerow(["" if v is None else v for v in row.values()])
        else:
            json.dump(python_rows(tbl), stream, default=str, indent=1)
            stream.write("\n")
        stream.flush()
    if format == "table" and tbl.num_rows > max_rows:
        console.print(f"({tbl.num_rows:,} rows, {max_rows} shown; --max-rows or --format csv for all)")


@app.command()
def stats(
    name: str = typer.Argument(..., help="A built recipe (folder under --out) or a build folder"),
    out: Optional[Path] = typer.Option(None, help="Output root [env SLOTMIM_CATALOGS]"),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables"),
):
    """The paper's Table 1 columns (#Image, #Obj/Img, #Class, Type, Video) and size summaries."""
    from .stats import catalog_stats  # duckdb: kept off the CLI's start-up

    d = build_dir_for(name, out or default_out())
    st = catalog_stats(d)
    if as_json:
        out_console.print_json(json.dumps(st, default=str))
        return
    t = Table(title=f"{st['name']}  (paper Table 1 columns)", title_justify="left")
    for col in st["table1"]:
        t.add_column(col)
    t.add_row(*[("--" if v is None else ("✓" if v is True else "✗" if v is False
                                         else f"{v:,}" if isinstance(v, int) else str(v)))
                for v in st["table1"].values()])
    out_console.print(t)
    r = st["resolution"]
    out_console.print(f"original size: mean {r['orig_mean'][0]:.0f}x{r['orig_mean'][1]:.0f}, median "
                      f"{r['orig_median'][0]:.0f}x{r['orig_median'][1]:.0f}, shortest side >= {r['orig_min_side']}, "
                      f"longest side <= {r['orig_max_side']}; "
                      f"stored mean {r['stored_mean'][0]:.0f}x{r['stored_mean'][1]:.0f}; "
                      f"bytes {st['bytes']['total']:,} ({st['bytes']['mean']:,.0f} per image)")
    s = Table(title="per source", title_justify="left")
    for col in ("source", "split", "images", "#Obj/Img", "#Class", "bytes"):
        s.add_column(col)
    for p in st["per_source"]:
        s.add_row(p["source"], p["split"], f"{p['images']:,}",
                  "--" if p["obj_per_img"] is None else f"{p['obj_per_img']:.1f}",
                  str(p["classes"] or "--"), f"{p['bytes']:,}")
    out_console.print(s)
    if st["rejects"]:
        out_console.print("rejects: " + ", ".join(f"{k} {v}" for k, v in st["rejects"].items()))
    _print_dedup_and_leakage(st)


def _print_dedup_and_leakage(st: dict) -> None:
    """Per-source offered/kept/removed-as-duplicate-of table and the evaluation-overlap table."""
    sources = st.get("sources") or {}
    if any("removed_as_duplicate_of" in e for e in sources.values()):
        d = Table(title=f"sources: offered, kept, removed as duplicates ({st['duplicates_removed']:,} in all)",
                  title_justify="left")
        for col in ("source", "offered", "selected", "kept", "rejected", "removed as duplicate of", "decontaminated"):
            d.add_column(col)
        for name, e in sources.items():
            dup = ", ".join(f"{other} {n:,}" for other, n in e.get("removed_as_duplicate_of", {}).items()) or "--"
            extra = f" ({e['version']})" if e.get("version") else ""
            d.add_row(name + extra, f"{e.get('offered', 0):,}", f"{e.get('selected', 0):,}", f"{e.get('kept', 0):,}",
                      f"{e.get('rejected', 0):,}", dup, f"{e.get('decontaminated', 0):,}")
        out_console.print(d)
    near = (st.get("dedup") or {}).get("near", {})
    if near.get("mode", "off") != "off":
        out_console.print(f"near duplicates ({near.get('hash')}, <= {near.get('max_distance')} bits): "
                          f"{near.get('pairs', 0):,} pairs, {near.get('cross_source_pairs', 0):,} across sources, "
                          f"{near.get('removed', 0):,} removed; see near_duplicates.parquet")
    leak = st.get("leakage") or {}
    if not leak.get("checked"):
        out_console.print("evaluation overlap: not checked (built with --no-check-leakage or by an older version)")
        return
    t = Table(title=f"overlap with evaluation sets (by {leak.get('hash')})", title_justify="left")
    for col in ("evaluation set", "images", "overlap", "by source", "removed"):
        t.add_column(col)
    for name, e in leak.get("eval_sets", {}).items():
        if not e.get("present"):
            t.add_row(name, "[dim]not under the data root[/]", "--", "--", "--")
            continue
        by = ", ".join(f"{src} {n:,}" for src, n in e.get("by_source", {}).items()) or "--"
        style = "[bold red]" if e["overlap"] and not leak.get("decontaminated") else ""
        t.add_row(name, f"{e['images']:,}", f"{style}{e['overlap']:,}", by,
                  f"{e['overlap']:,}" if leak.get("decontaminated") else "0")
    out_console.print(t)


@app.command()
def verify(
    name: str = typer.Argument(..., help="A built recipe (folder under --out) or a build folder"),
    out: Optional[Path] = typer.Option(None, help="Output root [env SLOTMIM_CATALOGS]"),
):
    """Re-read every shard: each row's member at its offset, sha256 of its bytes, counts vs build.json."""
    from .verify import verify as run_verify  # pyarrow: kept off the CLI's start-up

    d = build_dir_for(name, out or default_out())
    try:
        info = BuildInfo.read(d)
        total, shards = info.images, len(info.shards)
    except BadCatalog:
        total, shards = None, 0  # verify() reports what is wrong with it
    with reporter() as rep:
        rep.phase(f"verifying {shards} shards", total=total)
        problems = run_verify(d, rep.advance)
        rep.done()
    if problems:
        for p in problems[:50]:
            console.print(f"[red]mismatch:[/] {p}", highlight=False)
        fail(f"{d}: {len(problems)} problem(s) found", code=1)
    console.print(f"[bold green]ok[/] {d}: {total:,} images in {shards} shards match the catalog")


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    app()
