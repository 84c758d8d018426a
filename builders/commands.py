"""What the ``builders`` commands do once their options are read: the bodies behind :mod:`builders.cli`.

This module imports the build driver, the readers, DuckDB and pyarrow at the top; :mod:`builders.cli` imports
it only when a command runs, so ``builders --help`` and a bad option load none of them. Options arrive checked,
their defaults (data root, output root, build folder) resolved.
"""

from __future__ import annotations

import contextlib
import csv
import json
import sys
from pathlib import Path
from typing import Optional

import pyarrow.parquet as pq
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from slotmim_core.atomic import atomic_path, write_error
from slotmim_core.catalogs import BadCatalog, BuildInfo
from slotmim_core.errors import UserError

from . import build as driver
from .output import console, fail, out_console, reporter
from .query import QueryError, python_rows, run
from .recipes import all_recipes
from .sample_data import SAMPLE_IMAGES, write_sample_tree
from .sources import get_source, source_names
from .stats import catalog_stats
from .verify import verify as run_verify


def list_recipes(data_root: Path) -> None:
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


def sample_data(directory: Path) -> None:
    try:
        with reporter() as rep:
            rep.phase(f"writing the sample tree to {directory}", total=SAMPLE_IMAGES)
            counts = write_sample_tree(directory, on_image=rep.advance)
            rep.done()
    except FileExistsError as exc:
        fail(str(exc))
    console.print(f"wrote {sum(counts.values())} images to {directory}: "
                  + ", ".join(f"{k} {v}" for k, v in counts.items()))


def build(recipe: str, data_root: Path, out: Path, workers: int, seed: int, size: Optional[int], max_side: int,
          shard_size_mb: Optional[float], quality: int, decode_check: bool, name: Optional[str], check_leakage: bool,
          decontaminate: bool, near_dups: Optional[str], near_dup_distance: Optional[int], engine: str,
          ray_address: Optional[str]) -> None:
    opts = driver.BuildOptions(recipe=recipe, data_root=data_root, out=out,
                               workers=workers, seed=seed, size=size, max_side=max_side,
                               shard_size_mb=shard_size_mb, quality=quality, decode_check=decode_check, name=name,
                               check_leakage=check_leakage, decontaminate=decontaminate, near_duplicates=near_dups,
                               near_max_distance=near_dup_distance, engine=engine, ray_address=ray_address)
    try:
        with reporter() as rep:
            info = driver.build(opts, rep)  # looked up per call (a test replaces it)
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


def query(sql: str, out: Path, format: str, output: Optional[Path], max_rows: int, timeout: float) -> None:
    try:
        tbl = run(sql, out, timeout_s=timeout or None,
                  on_warning=lambda m: console.print(f"[yellow]warning:[/] {escape(m)}", highlight=False,
                                                     soft_wrap=True))
    except QueryError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        fail("interrupted: the query was stopped", code=130)
    try:
        _write_result(tbl, format, output, max_rows)
    except KeyboardInterrupt:
        fail("interrupted: nothing was written" if output else "interrupted", code=130)
    except OSError as exc:
        message = write_error(exc, output or "standard output")
        if message is None and output is not None:
            message = f"cannot write {output} ({exc.strerror or exc})"
        if message is None:
            raise
        fail(f"{message}; nothing was written" if output else message)


def _write_result(tbl, format: str, output: Path | None, max_rows: int) -> None:
    """The result on stdout, or written to `output` atomically (a temporary renamed once complete: a full disk or
    Ctrl-C leaves the old file or none, never a truncated one)."""
    if format == "parquet":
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


def stats(d: Path, as_json: bool) -> None:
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


def verify(d: Path) -> None:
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
