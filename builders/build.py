"""The build driver: recipe -> readers -> plan -> content checks -> shards + catalog parts -> catalog.

The stages live in their own modules (`sources/` read, `plan.py` samples and lays out, `content.py`
removes duplicates and evaluation images, `runner.py` runs the shard tasks that `images.py` and
`shards.py` carry out, `schemas.py` writes the tables); this file only wires them and owns the build
folder. The plan (which record goes to which shard, under which key) is fixed before any image is
decoded. Each worker writes whole shards; a shard counts as done when its catalog part exists and its
tar has the recorded size, so a rerun after a crash or Ctrl-C skips finished shards, redoes the rest
and ends with exactly the catalog an uninterrupted build writes. Nothing here changes the options it
is given.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import platform
import shutil
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

from slotmim_core.atomic import fsync_dir, write_atomic, write_error
from slotmim_core.catalogs import BUILD_FILE, BuildInfo, ShardInfo, inside, is_finished

from . import __version__, content, runner, schemas, shard_task
from . import plan as planning
from .recipes import UNION_VIEW, Recipe, get_recipe, view_name
from .records import BuildError, LayoutError
from .sample_data import SAMPLE_IMAGES, write_sample_tree
from .shard_task import ShardTask, shard_name
from .sources import get_source

__all__ = ["BuildError", "BuildOptions", "Reporter", "build", "open_readers", "resolve_data_root"]

STATE_DIR = ".build"
MAX_SHARD_SIZE_MB = 1_000_000  # 1 TB: past it the shard plan's arithmetic overflows (1e308 MB -> inf -> nan)


@dataclass(frozen=True)
class BuildOptions:
    recipe: str | Recipe  # a recipe name, a .toml path, or a Recipe object (never written out to be parsed back)
    data_root: Path
    out: Path
    workers: int = 0  # 0 = all cores
    seed: int = 0
    size: int | None = None
    max_side: int = 512
    shard_size_mb: float | None = None  # None: the recipe's default, else 1000
    quality: int = 90
    decode_check: bool = False  # fully decode pass-through JPEGs too (slower; see images.py)
    name: str | None = None  # output folder name; default: the recipe's name
    # Between sampling and the shard plan (content.py):
    check_leakage: bool = True  # hash the plan against the evaluation sets found under the data root
    decontaminate: bool = False  # drop the images that equal an evaluation image
    near_duplicates: str | None = None  # None: the recipe's [dedup] table; "off", "report" or "remove"
    near_max_distance: int | None = None  # None: the recipe's (default 3 bits of 64)
    engine: str = "auto"  # runner engine for the shard tasks: auto (= local), serial, processes, ray
    ray_address: str | None = None  # --engine ray: the cluster (None: RAY_ADDRESS, else a local instance)


class Reporter:
    """Progress hooks; the CLI supplies a rich implementation, tests use this silent one."""

    def phase(self, name: str, total: int | None = None) -> None: ...
    def advance(self, n: int) -> None: ...
    def done(self) -> None: ...
    def message(self, text: str) -> None: ...


# ------------------------------------------------------------------------------------------ readers

def resolve_data_root(recipe: Recipe, data_root: Path, rep: Reporter | None = None) -> Path:
    _check_folder_arg("--data-root", Path(data_root), "the folder holding the raw datasets")
    root = Path(data_root) / recipe.data_subdir if recipe.data_subdir else Path(data_root)
    if recipe.name == "demo" and not root.exists():
        # Under a lock beside it: two first `build demo`s on one data root would both generate it, and the
        # second rename would fail. The second waits, then finds the tree.
        with _flock(root.with_name(f".{root.name}.lock"), blocking=True, what="the data root"):
            if not root.exists():
                rep = rep or Reporter()
                rep.phase(f"writing the sample raw tree to {root}", total=SAMPLE_IMAGES)
                write_sample_tree(root, on_image=rep.advance)
                rep.done()
    if not root.is_dir() and not _simulated_only(recipe):
        raise BuildError(f"data root {root} does not exist; pass --data-root DIR or set SLOTMIM_DATA "
                         "(see datasets/README.md for the layouts)")
    return root


def _dedup_params(cfg: content.DedupConfig) -> dict:
    """The [dedup] settings in the plan digest; `exact_within_source` only when set, so that the digest of
    a build made before the option existed (and of any build that leaves it off) stays the same."""
    params = asdict(cfg)
    if not cfg.exact_within_source:
        params.pop("exact_within_source")
    return params


def _simulated_only(recipe: Recipe) -> bool:
    """Recipes whose sources generate their data (e.g. metaworld renders) build without a data root."""
    try:
        return all(not get_source(c.source).needs_raw_data for c in recipe.components)
    except LayoutError:
        return False


def open_readers(recipe: Recipe, root: Path, seed: int, index_out: Path | None = None) -> list:
    """(component, reader, splits) per recipe component, each reader's layout checked (LayoutError
    propagates: one line, exit 2). Readers get what they need when they are made: a copy of the options, the
    seed (simulated sources draw their episodes from --seed) and, with ``index_out`` (the builds' folder),
    their index folder (`source_index_dir`)."""
    out = []
    for comp in recipe.components:
        index_dir = source_index_dir(index_out, comp.source, root) if index_out is not None else None
        try:
            src = get_source(comp.source, comp.options, seed=seed, index_dir=index_dir)
        except LayoutError as exc:
            raise BuildError(f"recipe {recipe.name}: {exc}") from None
        src.check_options()  # one rule for every reader: an option it does not read is an error
        splits = comp.splits or src.default_splits
        bad = [s for s in splits if s not in src.splits]
        if bad:
            raise BuildError(f"recipe {recipe.name}: source {src.name} has no split {bad[0]!r} "
                             f"(splits: {', '.join(src.splits)})")
        src.check(root / src.dirname, splits)
        out.append((comp, src, splits))
    return out


# ------------------------------------------------------------------------------------------- driver

def build(opts: BuildOptions, reporter: Reporter | None = None) -> dict:
    rep = reporter or Reporter()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    # A Recipe object as it is (a demo catalog's restricted recipe), else a recipe name or .toml path (a broken
    # file's RecipeError or ConfigError passes through: one line, exit 2).
    recipe = opts.recipe if isinstance(opts.recipe, Recipe) else get_recipe(opts.recipe)
    if opts.size is not None and opts.size <= 0:
        raise BuildError(f"--size must be a positive number of images, got {opts.size}")
    shard_size_mb = opts.shard_size_mb
    if shard_size_mb is None:
        shard_size_mb = float(recipe.defaults.get("shard_size_mb", 1000.0))
    if not 0 < shard_size_mb <= MAX_SHARD_SIZE_MB:  # nan fails too
        raise BuildError(f"--shard-size-mb must be positive and at most {MAX_SHARD_SIZE_MB:,} (1 TB), "
                         f"got {shard_size_mb}")
    try:
        dedup_cfg = content.DedupConfig.from_recipe(recipe.dedup, opts.near_duplicates, opts.near_max_distance)
    except content.DedupError as exc:
        raise BuildError(f"recipe {recipe.name}: {exc}") from None
    workers = opts.workers or os.cpu_count() or 1
    name = opts.name or recipe.name
    final_dir = inside(opts.out, name)  # a safe folder name, inside --out (recipe names are checked too)
    _check_folder_arg("--out", Path(opts.out), "a folder for the builds (it is created if missing)")
    _check_queryable(final_dir)
    if opts.engine not in ("auto", "local", *runner.ENGINES):
        raise BuildError(f"--engine {opts.engine!r}: expected local or ray")
    if opts.ray_address and opts.engine != "ray":
        raise BuildError(f"--ray-address {opts.ray_address} needs --engine ray")
    root = resolve_data_root(recipe, opts.data_root, rep)

    # Plan: enumerate + sample + same-file merge + --size cut.
    rep.phase("listing records")
    # cc12m: derived tar indexes kept next to the catalogs; a LayoutError (a BuildError) passes through
    readers = open_readers(recipe, root, opts.seed, index_out=Path(opts.out))
    plan = planning.sample(recipe.name, readers, root, opts.seed, opts.size,
                           same_file=dedup_cfg.same_file, on_listed=rep.advance)
    rep.done()
    timings["plan_s"] = time.perf_counter() - t0
    if not plan.records:
        raise BuildError(f"recipe {recipe.name}: no images found under {root}")

    # From here on the build writes: one build per folder at a time (the lock is the OS's, so it goes with
    # any death of this process), and a finished build is replaced only by a finished build.
    with folder_lock(final_dir), _writing_errors(final_dir):
        return _build_locked(opts, recipe, plan, root, final_dir, workers, shard_size_mb, dedup_cfg, rep, timings, t0)


def _build_locked(opts: BuildOptions, recipe: Recipe, plan: planning.Plan, root: Path, final_dir: Path,
                  workers: int, shard_size_mb: float, dedup_cfg, rep: Reporter, timings: dict, t0: float) -> dict:
    recover_swap(final_dir)
    # A finished build stays where it is (queryable) until its replacement is complete: a build of other
    # parameters or data is made in a staging folder beside it and swapped in at the end.
    out_dir = staging_dir(final_dir) if (final_dir / BUILD_FILE).exists() else final_dir

    # Content checks: exact / near duplicates, evaluation leakage.
    t_dedup = time.perf_counter()
    phases = []

    def on_phase(name: str, total: int | None):
        rep.phase(name, total=total)
        phases.append(name)
        return rep.advance

    checked = content.check(plan, dedup_cfg, out_dir=out_dir, eval_cache=Path(opts.out) / ".eval-hashes.parquet",
                            check_leakage=opts.check_leakage, decontaminate=opts.decontaminate, workers=workers,
                            on_phase=on_phase)
    if phases:
        rep.done()
    timings["dedup_s"] = time.perf_counter() - t_dedup
    if not plan.records:
        raise BuildError(f"recipe {recipe.name}: every image was removed as a duplicate or evaluation image")

    # Shard plan and its digest.
    plan.lay_out(opts.max_side, shard_size_mb)
    plan.seal({"recipe": recipe.name, "recipe_file": Path(recipe.path).name, "seed": opts.seed,
               "size": opts.size, "max_side": opts.max_side, "quality": opts.quality,
               "decode_check": opts.decode_check, "shard_size_mb": shard_size_mb, "data_root": str(root.resolve()),
               "builders_version": __version__, "dedup": _dedup_params(dedup_cfg),
               "check_leakage": opts.check_leakage, "decontaminate": opts.decontaminate,
               # shards whose JSON members carry every key (nulls too): shards of older builds are not reused
               "sidecar": "all-keys"})

    stats: dict = {}
    inputs = [shard_task.inputs_digest(root, shard, stats) for shard in plan.shards]
    # The finished build is this very plan: a rerun whose every shard is still complete (same input files)
    # changes no shard and refreshes its catalog and build.json in place, one atomic rename each. Any shard to
    # redo (an input file changed) is written in the staging folder, the unchanged shards linked into it,
    # and the whole is swapped in at the end: the live build is never partly rewritten.
    adopt_from = None
    if out_dir != final_dir and _plan_digest(final_dir) == plan.digest:
        if all(_completed(final_dir, i, inputs[i]) for i in range(len(plan.shards))):
            shutil.rmtree(out_dir, ignore_errors=True)
            out_dir = final_dir
        else:
            adopt_from = final_dir

    # Shards: skip those an earlier run finished from the same input files, write the rest.
    shard_dir, parts_dir = prepare_out_dir(out_dir, plan, rep)
    tasks, results = [], []
    readers = {name: src.fresh() for name, src in plan.readers.items()}
    for index, (shard, first_key) in enumerate(zip(plan.shards, plan.first_keys())):
        name = shard_name(index)
        done = shard_task.completed_shard(parts_dir, shard_dir, index, name, inputs=inputs[index])
        if not done and adopt_from is not None and _completed(adopt_from, index, inputs[index]):
            _link_shard(adopt_from, out_dir, index)
            done = shard_task.completed_shard(parts_dir, shard_dir, index, name, inputs=inputs[index])
        if done:
            results.append(done)
        else:
            tasks.append(ShardTask(index, name, first_key, shard, readers, str(root), opts.max_side, opts.quality,
                                   opts.decode_check, str(shard_dir), str(parts_dir), shuffle=plan.grouped))
    todo_images = sum(len(t.records) for t in tasks)
    skipped_images = sum(len(plan.shards[r.index]) for r in results)
    if results:
        rep.message(f"resuming: {len(results)} of {len(plan.shards)} shards already complete")
    how = "as Ray tasks" if opts.engine == "ray" else f"with {min(workers, max(len(tasks), 1))} workers"
    rep.phase(f"writing {len(plan.shards)} shards {how}", total=todo_images + skipped_images)
    rep.advance(skipped_images)
    t1 = time.perf_counter()
    engine_options = {"address": opts.ray_address} if opts.engine == "ray" else {}
    # shard_task.run_shard looked up at call time (a test wraps it to kill a Ray worker once).
    results += runner.run(shard_task.run_shard, tasks, workers=workers, engine=opts.engine, on_progress=rep.advance,
                          **engine_options)
    rep.done()
    timings["write_s"] = time.perf_counter() - t1

    # Catalog: merge the parts in shard order; completeness markers last.
    results.sort(key=lambda r: r.index)
    t2 = time.perf_counter()
    nrows = schemas.merge([shard_task.part_path(parts_dir, r.index) for r in results], schemas.CATALOG,
                          out_dir / "catalog.parquet.new")
    schemas.merge([shard_task.part_path(parts_dir, r.index, "rejects") for r in results], schemas.REJECTS,
                  out_dir / "rejects.parquet")
    timings["merge_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t0

    rejects: Counter[str] = Counter()
    for r in results:
        rejects.update(r.rejects)
    info = BuildInfo(
        recipe=recipe.name,
        recipe_description=recipe.description,
        recipe_type=recipe.type,
        provenance=recipe.provenance,
        params=plan.params,
        plan_digest=plan.digest,
        versions=versions(),
        images=nrows,
        sources=plan.source_counts(results),
        rejects=dict(sorted(rejects.items())),
        duplicates_removed=checked["duplicates_removed"],
        dedup=checked["dedup"],
        leakage=checked["leakage"],
        warnings=checked["warnings"],
        passthrough=sum(r.passthrough for r in results),
        estimated_bytes_per_image=round(plan.est_bytes),
        shard_layout="grouped" if plan.grouped else "rank order",
        workers=workers,
        engine="ray" if opts.engine == "ray" else "local",
        timings={k: round(v, 3) for k, v in timings.items()},
        images_per_s=round(todo_images / timings["write_s"], 1) if todo_images and timings["write_s"] else None,
        resumed_shards=sum(r.skipped for r in results),
        shards=tuple(ShardInfo(r.name, r.count, r.bytes, r.sha256) for r in results),
    )
    os.replace(out_dir / "catalog.parquet.new", out_dir / "catalog.parquet")
    info.write(out_dir)  # last: build.json is what makes the build finished
    if out_dir != final_dir:
        swap_in(out_dir, final_dir)
    return info.to_dict()


# ----------------------------------------------------------------------------- the build folder

def _completed(build_dir: Path, index: int, inputs: str) -> shard_task.ShardResult | None:
    return shard_task.completed_shard(build_dir / STATE_DIR / "parts", build_dir / "shards", index, shard_name(index),
                                  inputs=inputs)


def _link_shard(src_dir: Path, dst_dir: Path, index: int) -> None:
    """Shard `index` of the finished build `src_dir` (its tar and catalog parts) into the staging folder `dst_dir`
    as hard links: finished shard files are only ever replaced by a rename, never written in place, so sharing
    them is safe. A copy where links are not possible. The tar goes last: it is what makes the shard count."""
    files = [(shard_task.part_path(src_dir / STATE_DIR / "parts", index, kind),
              shard_task.part_path(dst_dir / STATE_DIR / "parts", index, kind)) for kind in ("rejects", "")]
    files.append((src_dir / "shards" / shard_name(index), dst_dir / "shards" / shard_name(index)))
    for src, dst in files:
        tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
        tmp.unlink(missing_ok=True)
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)


def staging_dir(final_dir: Path) -> Path:
    return final_dir.with_name(f".{final_dir.name}.staging")


def _old_dirs(final_dir: Path) -> list[Path]:
    return sorted(final_dir.parent.glob(f".{final_dir.name}.old-*"))


def swap_in(staging: Path, final_dir: Path) -> None:
    """Replace the finished build in `final_dir` by the finished one in `staging`: two renames (the old build
    is moved aside first), then the old one is deleted. A crash between the renames is repaired by
    `recover_swap` on the next run."""
    old = final_dir.with_name(f".{final_dir.name}.old-{os.getpid()}")
    os.rename(final_dir, old)
    os.rename(staging, final_dir)
    fsync_dir(final_dir.parent)
    shutil.rmtree(old, ignore_errors=True)


def recover_swap(final_dir: Path) -> None:
    """Finish or undo a swap that a crash interrupted, and delete old builds left behind."""
    olds = _old_dirs(final_dir)
    if not final_dir.exists() and olds:
        staging = staging_dir(final_dir)
        if (staging / BUILD_FILE).exists():
            os.rename(staging, final_dir)  # the new build was complete: finish the swap
        else:
            os.rename(olds[-1], final_dir)  # put the previous build back
    for old in _old_dirs(final_dir):
        shutil.rmtree(old, ignore_errors=True)


def _plan_digest(build_dir: Path) -> str | None:
    """The plan digest recorded in a build folder, or None when there is none or it cannot be read (a
    crash while it was written, from an older version): then the folder is rebuilt, never trusted."""
    try:
        return json.loads((build_dir / STATE_DIR / "plan.json").read_text()).get("digest")
    except (OSError, ValueError, AttributeError):
        return None


def _check_queryable(final_dir: Path) -> None:
    """A build must be reachable by `builders query`: its SQL view name (`a.b` -> `a_b`) may be neither the union
    view's nor that of another build under the same --out (`a-b`), or one of the two is never queryable."""
    name, view = final_dir.name, view_name(final_dir.name)
    if view == UNION_VIEW:
        raise BuildError(f"build name {name!r} cannot be queried: its SQL view would be {view!r}, the union of all "
                         "catalogs; pick another name (--name)")
    try:
        siblings = [d.name for d in final_dir.parent.iterdir() if not d.name.startswith(".") and d.name != name]
    except OSError:
        return
    for other in sorted(siblings):
        if view_name(other) == view and is_finished(final_dir.parent / other):
            raise BuildError(f"build name {name!r} cannot be queried beside {final_dir.parent / other}: both would "
                             f"be the SQL view {view!r}; pick another name (--name) or remove the other build")


def _check_folder_arg(flag: str, path: Path, what: str) -> None:
    """`--out`/`--data-root` must be a folder or not exist yet, and must not lie under a file."""
    for p in (path, *path.parents):  # pragma: no branch - the walk ends at "/" or ".", which exist
        if p.exists() or p.is_symlink():
            if not p.is_dir():
                where = "is" if p == path else f"lies under {p}, which is"
                raise BuildError(f"{flag} {path} {where} a file, not a folder; pass {what}")
            return


def _flock(path: Path, blocking: bool, what: str):
    """An exclusive `flock` on `path` (created, with its folder): a context manager yielding the open fd. The
    OS releases it when the process dies however it dies. Not writable there: a one-line BuildError."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
    except OSError as exc:
        message = write_error(exc, path) or f"cannot create {path} ({exc.strerror or exc})"
        raise BuildError(f"{message}; {what} must be a folder this user can write") from None
    return _held(fd, blocking)


class _Busy(Exception):
    """The lock is held by another process; its first line (the holder's PID) is the argument."""


@contextlib.contextmanager
def _held(fd: int, blocking: bool):
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            raise _Busy(os.pread(fd, 32, 0).decode(errors="replace").strip() or "another process") from None
        yield fd
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def folder_lock(final_dir: Path):
    """An exclusive `flock` on `--out/.NAME.lock` for the whole build. The OS releases it when the process
    dies however it dies, so a stale lock cannot block a rerun; a second build of the same folder gets a
    one-line BuildError naming the process that holds it."""
    _check_folder_arg("--out", final_dir.parent, "a folder for the builds (it is created if missing)")
    path = final_dir.with_name(f".{final_dir.name}.lock")
    try:
        with _flock(path, blocking=False, what="--out") as fd:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            yield
    except _Busy as busy:
        raise BuildError(f"{final_dir} is being built by process {busy.args[0]} (lock {path}); wait for it to "
                         "finish, or stop it, then rerun") from None


@contextlib.contextmanager
def _writing_errors(target: Path):
    """A full disk, a file-size limit or a read-only output folder is one line naming what was written (the
    build folder `target` when the error names no file), not a traceback; finished shards are kept."""
    try:
        yield
    except OSError as exc:
        message = write_error(exc, target)
        if message is None:
            raise
        if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            raise BuildError(f"{message}; pass a writable --out") from None
        raise BuildError(f"{message}; free space (or raise the limit) and rerun: finished shards are kept") from None


def source_index_dir(out: Path, source: str, root: Path) -> Path:
    """Where a reader caches what it derives from the raw files under `root` (e.g. cc12m's tar
    indexes): `<out>/.source-index/<source>-<digest of the data root's path>/`, shared by every build
    under `out` that reads the same tree."""
    import hashlib

    digest = hashlib.sha256(str(Path(root).resolve()).encode()).hexdigest()[:12]
    return Path(out) / ".source-index" / f"{source}-{digest}"


def prepare_out_dir(out_dir: Path, plan: planning.Plan, rep: Reporter) -> tuple[Path, Path]:
    """The shard and parts folders of a build of this plan: an earlier build of another plan is
    removed first; temporaries a killed run left are swept. Writes `.build/plan.json`."""
    state = out_dir / STATE_DIR
    shard_dir, parts_dir = out_dir / "shards", state / "parts"
    previous = state / "plan.json"
    if (previous.exists() or (out_dir / "shards").exists()) and _plan_digest(out_dir) != plan.digest:
        rep.message(f"{out_dir}: earlier build had other parameters or data; starting over")
        for marker in (BUILD_FILE, "catalog.parquet", "rejects.parquet"):
            (out_dir / marker).unlink(missing_ok=True)
        shutil.rmtree(state, ignore_errors=True)
        shutil.rmtree(shard_dir, ignore_errors=True)
    parts_dir.mkdir(parents=True, exist_ok=True)
    shard_dir.mkdir(parents=True, exist_ok=True)
    for folder in (shard_dir, parts_dir, out_dir):
        # Left by a killed run. We hold the lock, so every temporary here is stale: a PID check would keep
        # those of a killed run's worker that is still a zombie, or whose PID a live process reuses.
        for stale in folder.glob(".*.tmp-*"):
            stale.unlink(missing_ok=True)
    write_atomic(state / "plan.json", json.dumps({"digest": plan.digest, "params": plan.params,
                                                  "shards": len(plan.shards)}, indent=1))
    return shard_dir, parts_dir


def versions() -> dict[str, str]:
    import duckdb
    import PIL
    import pyarrow
    from PIL import features
    return {"builders": __version__, "python": platform.python_version(), "pillow": PIL.__version__,
            "pyarrow": pyarrow.__version__, "duckdb": duckdb.__version__,
            "libjpeg_turbo": str(features.version("libjpeg_turbo"))}
