"""The `builders` command line: list, sample-data, build, query, stats, verify (`serve` is added on top by
`viewer.cli`, the console script's entry point, so the builder never imports the viewer).

This module is the commands' front: their options, help text and option checks. Each command's body is a
function in :mod:`builders.commands`, which loads the build driver, DuckDB and pyarrow: it is imported when a
command runs, so `builders --help` stays fast. The output goes through :mod:`builders.output`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal, Optional

import typer

from slotmim_core.catalogs import catalogs_root, data_root, inside, resolve_catalog
from slotmim_core.cli import App

from .output import fail

app = App(no_args_is_help=True,
          help="Build, query and check pre-training datasets (Parquet catalogs + webdataset shards).")


def default_data_root() -> Path:
    return data_root()


def default_out() -> Path:
    return catalogs_root()


def commands():
    """:mod:`builders.commands`, the commands' bodies (each command below calls its function of the same name)."""
    from builders import commands  # start-up time: it loads the build driver, DuckDB and pyarrow

    return commands


def build_dir_for(name: str, out: Path) -> Path:
    """The build folder ``name`` names (a folder, its catalog.parquet, or a build name under ``out``), by the core's
    one rule (a finished build has its build.json); whether that build.json parses is for the command to say."""
    return resolve_catalog(name, out)


@app.command("list")
def list_cmd(data_root: Path = typer.Option(None, help="Raw-data root [env SLOTMIM_DATA, default ./datasets]")):
    """The recipes and sources that exist, their sizes and where each expects its raw data."""
    commands().list_recipes(data_root or default_data_root())


@app.command("sample-data")
def sample_data_cmd(directory: Path = typer.Argument(..., help="Folder to create (must be new or empty)")):
    """Write the embedded sample raw tree (ImageNet, COCO and VOC layouts), generated procedurally."""
    commands().sample_data(directory)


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
    if name is not None:
        inside(out or default_out(), name)  # a safe folder name that stays inside --out, before anything is written
    if shard_size_mb is not None and not (math.isfinite(shard_size_mb) and shard_size_mb > 0):
        fail(f"--shard-size-mb {shard_size_mb}: expected a positive number of megabytes")
    commands().build(recipe, data_root or default_data_root(), out or default_out(), workers, seed, size, max_side,
                     shard_size_mb, quality, decode_check, name, check_leakage, decontaminate, near_dups,
                     near_dup_distance, engine, ray_address)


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
    if format == "parquet" and output is None:
        fail("--format parquet needs --output FILE.parquet")
    if output is not None:
        _check_output_file(output)
    commands().query(sql, out or default_out(), format, output, max_rows, timeout)


def _check_output_file(output: Path) -> None:
    """`-o FILE`: its folder must exist, and FILE must not be a folder (refused before the query runs)."""
    try:
        output.lstat()
    except FileNotFoundError:
        pass
    except OSError as exc:  # a name too long, a component that is a file, a folder that cannot be searched
        fail(f"--output {output}: {exc.strerror or exc}; pick another path")
    if output.is_dir():
        fail(f"--output {output} is a folder; give a file name inside it (e.g. {output / 'result.csv'})")
    parent = output.parent
    if not parent.is_dir():
        fail(f"--output {output}: the folder {parent} does not exist; create it or pick another path")
    if output.exists() and not output.is_file():
        fail(f"--output {output} exists and is not a regular file; pick another path")


@app.command()
def stats(
    name: str = typer.Argument(..., help="A built recipe (folder under --out) or a build folder"),
    out: Optional[Path] = typer.Option(None, help="Output root [env SLOTMIM_CATALOGS]"),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables"),
):
    """The paper's Table 1 columns (#Image, #Obj/Img, #Class, Type, Video) and size summaries."""
    commands().stats(build_dir_for(name, out or default_out()), as_json)


@app.command()
def verify(
    name: str = typer.Argument(..., help="A built recipe (folder under --out) or a build folder"),
    out: Optional[Path] = typer.Option(None, help="Output root [env SLOTMIM_CATALOGS]"),
):
    """Re-read every shard: each row's member at its offset, sha256 of its bytes, counts vs build.json."""
    commands().verify(build_dir_for(name, out or default_out()))


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    app()
