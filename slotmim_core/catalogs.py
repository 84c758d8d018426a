"""Where catalogs are, by one rule that every command uses (``builders``, ``slotmim-train``, ``slotmim-eval``).

A catalog argument is, in this order:

1. a build folder holding ``catalog.parquet`` (``catalogs/demo``), or that ``catalog.parquet`` file itself;
2. a build name (``demo``, ``inet-241k``; no path separator) found under the catalogs root, which is
   ``--out`` where a command has one, else ``$SLOTMIM_CATALOGS``, else ``./catalogs``.

Anything else is a one-line :class:`CatalogNotFound` that says where it looked and how to build it.

This module owns the catalog, the contract between the three programs; every reader goes through it:

* :data:`CATALOG_COLUMNS` / :func:`catalog_schema`: the catalog's columns (``builders.schemas`` writes them);
* :class:`BuildInfo`: the build record ``build.json``, typed and versioned (:data:`BUILD_FORMAT`), written by the
  builder through :meth:`BuildInfo.write` and read by everyone through :meth:`BuildInfo.read`;
* :meth:`Catalog.open`: the one definition of a finished build (``catalog.parquet`` beside a ``build.json``
  that parses), :func:`finished_builds` for every finished build under a root;
* :func:`shard_path`: the one shard containment rule, :meth:`Catalog.shards` the shard list under it;
* :meth:`Catalog.read_image`: a row's stored JPEG bytes, one ``pread`` at the row's tar offset.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import operator
import os
import re
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from slotmim_core.atomic import write_atomic
from slotmim_core.errors import UserError

CATALOG_FILE = "catalog.parquet"
BUILD_FILE = "build.json"
SHARD_DIR = "shards"
MAX_IMAGE_BYTES = 256 << 20  # no stored image is near this; a larger `size` is a corrupt row
ENV_CATALOGS = "SLOTMIM_CATALOGS"
ENV_DATA = "SLOTMIM_DATA"

# Build and recipe names become folder names and SQL view names: lower-case letters, digits, '.', '_', '-',
# starting with a letter or digit (so never '.', '..', a path, or an option).
NAME_PATTERN = re.compile(r"[a-z0-9][a-z0-9._-]{0,127}")


class CatalogNotFound(UserError):
    pass


class BadName(UserError):
    pass


class BadCatalog(UserError):
    """A build folder whose build.json or shard list cannot be trusted (damaged, edited, or crafted)."""


def catalogs_root(explicit: str | os.PathLike | None = None) -> Path:
    """``explicit`` (a command's ``--out``), else ``$SLOTMIM_CATALOGS``, else ``./catalogs``."""
    if explicit is not None and str(explicit) != "":
        return Path(explicit)
    return Path(os.environ.get(ENV_CATALOGS) or "catalogs")


def data_root(explicit: str | os.PathLike | None = None) -> Path:
    """``explicit`` (``--data-root``), else ``$SLOTMIM_DATA``, else ``./datasets``."""
    if explicit is not None and str(explicit) != "":
        return Path(explicit)
    return Path(os.environ.get(ENV_DATA) or "datasets")


def check_name(name: object, what: str = "build name") -> str:
    """``name`` if it is a safe folder name (see ``NAME_PATTERN``), else a one-line :class:`BadName`."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name) or name in (".", ".."):
        raise BadName(
            f"{what} {name!r} is not allowed: use lower-case letters, digits, '.', '_' and '-', starting with a "
            "letter or digit (it becomes a folder under the output root and an SQL view name)"
        )
    return name


def inside(root: str | os.PathLike, name: str) -> Path:
    """``root / name`` for a checked ``name``, verified to stay inside ``root`` after resolving links."""
    check_name(name)
    root_path = Path(root).resolve()
    target = (root_path / name).resolve()
    if target.parent != root_path:
        raise BadName(f"build name {name!r} resolves to {target}, outside the output root {root_path}")
    return root_path / name


def resolve_catalog(spec: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """The build folder that ``spec`` names (see the module docstring): a folder holding ``catalog.parquet`` and
    ``build.json``, that ``catalog.parquet`` file, or a build name under the catalogs root. Only a finished build
    is found (:func:`is_finished` is the whole rule; :meth:`Catalog.open` also parses its build.json)."""
    text = os.fspath(spec)
    path = Path(text)
    if path.is_dir() and (path / CATALOG_FILE).is_file():
        return _finished(path, text)
    if path.is_file() and path.suffix == ".parquet":
        return _finished(path.parent, text)
    base = catalogs_root(root)
    is_name = text != "" and os.sep not in text and (os.altsep is None or os.altsep not in text)
    if is_name and text not in (".", "..") and (base / text / CATALOG_FILE).is_file():
        return _finished(base / text, text)
    if path.is_dir():
        raise CatalogNotFound(
            f"catalog {text}: the folder has no {CATALOG_FILE}, so it is not a finished build "
            f"(rerun `builders build RECIPE --out {path.parent}` to finish it)"
        )
    looked = f" or {base / text / CATALOG_FILE}" if is_name else ""
    hint = f"build it with `builders build {text} --out {base}`" if is_name else "check the path"
    raise CatalogNotFound(
        f"catalog {text} not found: expected a build folder holding {CATALOG_FILE}, that file, or a build name "
        f"under {base}/ (looked for {text}{looked}); {hint}"
    )


def _finished(folder: Path, text: str) -> Path:
    if not (folder / BUILD_FILE).is_file():
        raise CatalogNotFound(
            f"catalog {text}: {folder / BUILD_FILE} is missing, so it is not a finished build (an interrupted or "
            f"hand-made one); rerun `builders build RECIPE --out {folder.parent}` to finish it"
        )
    return folder


def catalog_file(spec: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """The Parquet file that ``spec`` names (a ``.parquet`` path is taken as it is)."""
    path = Path(os.fspath(spec))
    if path.is_file() and path.suffix == ".parquet":
        return path
    return resolve_catalog(spec, root) / CATALOG_FILE


def shard_path(build_dir: str | os.PathLike, name: object) -> Path:
    """The one shard containment rule (training, the evaluations, ``verify``, the viewer): a catalog's ``shard`` value
    is a file name directly in the build's ``shards/`` folder (no ``/``, ``\\``, ``.``/``..``, NUL), and the file it
    reaches, links resolved, is inside that folder too (a shard symlinked elsewhere is refused like ``../x.tar``).
    Returns the resolved path; a one-line :class:`BadCatalog` otherwise. The file need not exist."""
    build_dir = Path(build_dir)
    if not isinstance(name, str) or not name or "\x00" in name or "\\" in name:
        raise BadCatalog(f"catalog {build_dir}: shard {name!r} is not a file name under {SHARD_DIR}/; "
                         "rebuild it with `builders build`")
    if name.startswith("/") or any(part in ("..", ".") for part in name.split("/")):
        raise BadCatalog(f"catalog {build_dir}: shard path {name!r} leaves the catalog's {SHARD_DIR}/ folder (absolute "
                         f"or '..'); shard paths must be relative to {SHARD_DIR}/: rebuild it with `builders build`")
    if "/" in name:  # the builder writes every shard directly in shards/: a sub-folder is not one of its builds
        raise BadCatalog(f"catalog {build_dir}: shard {name!r} is not a file name directly under {SHARD_DIR}/ (a "
                         "build has no sub-folders there); rebuild it with `builders build`")
    root = (build_dir / SHARD_DIR).resolve()
    try:
        target = (root / name).resolve()
    except (OSError, RuntimeError) as exc:  # a symlink loop
        raise BadCatalog(f"catalog {build_dir}: shard {name!r} cannot be resolved ({exc}); "
                         "rebuild it with `builders build`") from None
    if not target.is_relative_to(root):
        raise BadCatalog(f"catalog {build_dir}: shard {name!r} leaves the catalog's {SHARD_DIR}/ folder: it resolves "
                         f"to {target}, outside {root} (a link out of the build); rebuild it with `builders build`")
    return target


# ---------------------------------------------------------------------------------------------- the columns

# The catalog's columns, in file order: (name, Arrow type). Plain data, so that finding a catalog does not import
# pyarrow (the commands' start-up); :func:`catalog_schema` is the Arrow schema the builder writes.
CATALOG_COLUMNS: tuple[tuple[str, str], ...] = (
    ("id", "string"),  # "<source>/<source key>"
    ("source", "string"),
    ("source_split", "string"),
    ("source_path", "string"),  # relative to the data root
    ("label", "string"),
    ("label_index", "int32"),
    ("video_uid", "string"),
    ("frame_time_s", "float64"),
    ("frame_index", "int64"),
    ("orig_width", "int32"),
    ("orig_height", "int32"),
    ("width", "int32"),
    ("height", "int32"),
    ("num_objects", "int32"),
    ("sha256", "string"),  # of the stored JPEG bytes
    ("shard", "string"),  # file name under shards/
    ("key", "string"),  # webdataset key: <key>.jpg and <key>.json in the shard
    ("offset", "int64"),  # byte offset of the JPEG data inside the tar
    ("size", "int32"),  # byte size of the JPEG data
    ("meta", "string"),  # JSON object of source-specific metadata, or null
)
COLUMNS = tuple(name for name, _ in CATALOG_COLUMNS)
LOCATION_COLUMNS = ("id", "shard", "offset", "size")  # what locates a row's image bytes


@functools.cache
def catalog_schema():
    """The catalog's Arrow schema (``pyarrow.Schema``) of :data:`CATALOG_COLUMNS`."""
    import pyarrow as pa  # third-party, kept off the commands' start-up (finding a catalog needs no pyarrow)

    return pa.schema([(name, getattr(pa, kind)()) for name, kind in CATALOG_COLUMNS])


# ---------------------------------------------------------------------------------------------- build.json

BUILD_FORMAT = 1  # the build.json schema; format 1 (every build so far) writes no key, a later one writes "format"


@dataclass(frozen=True)
class ShardInfo:
    """One entry of build.json's ``shards``: a tar of the build, its row count, byte size and sha256."""

    name: str
    count: int
    bytes: int
    sha256: str


# key -> the JSON types its value may have (bool is excluded from int below); every key is optional on read,
# so builds older than a key open, with the field's default.
_TYPES: dict[str, tuple[type, ...]] = {
    "recipe": (str,), "recipe_description": (str,), "recipe_type": (str,), "provenance": (str,), "params": (dict,),
    "plan_digest": (str, type(None)), "versions": (dict,), "images": (int, type(None)), "sources": (dict,),
    "rejects": (dict,), "duplicates_removed": (int,), "dedup": (dict,), "leakage": (dict,), "warnings": (list,),
    "passthrough": (int,), "estimated_bytes_per_image": (int, float), "shard_layout": (str,), "workers": (int,),
    "engine": (str,), "timings": (dict,), "images_per_s": (int, float, type(None)), "resumed_shards": (int,),
    "shards": (list,),
}


@dataclass(frozen=True)
class BuildInfo:
    """The build record (``build.json``): what was built from what, its counts, reports and shard list. Fields in
    the file's key order; keys this version does not know are kept in ``extra`` (and written back after the
    known ones)."""

    recipe: str = ""
    recipe_description: str = ""
    recipe_type: str = ""  # paper Table 1 "Type"
    provenance: str = ""
    params: dict = field(default_factory=dict)  # the sealed plan parameters (seed, max_side, quality, data_root...)
    plan_digest: str | None = None
    versions: dict = field(default_factory=dict)
    images: int | None = None
    sources: dict = field(default_factory=dict)
    rejects: dict = field(default_factory=dict)
    duplicates_removed: int = 0
    dedup: dict = field(default_factory=dict)
    leakage: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    passthrough: int = 0
    estimated_bytes_per_image: int = 0
    # "grouped": shards hold runs of whole videos (Source.locality), each written in a shuffled order; the
    # trainer's loader then reads several shards at once. Else "rank order".
    shard_layout: str = "rank order"
    workers: int = 0
    engine: str = "local"
    timings: dict = field(default_factory=dict)
    images_per_s: float | None = None
    resumed_shards: int = 0
    shards: tuple[ShardInfo, ...] = ()
    extra: dict = field(default_factory=dict)
    format: int = BUILD_FORMAT

    FILE: ClassVar[str] = BUILD_FILE

    @property
    def grouped(self) -> bool:
        return self.shard_layout == "grouped"

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {} if self.format == 1 else {"format": self.format}
        for f in dataclasses.fields(self):
            if f.name in ("extra", "format"):
                continue
            value = getattr(self, f.name)
            out[f.name] = [dataclasses.asdict(s) for s in value] if f.name == "shards" else value
        out.update(self.extra)
        return out

    @classmethod
    def from_dict(cls, data: object, where: str | os.PathLike = BUILD_FILE) -> BuildInfo:
        """The record ``data`` (build.json parsed); a one-line :class:`BadCatalog` naming ``where`` when it is not a
        JSON object, a known key has the wrong type, or it was written by a newer format."""
        if not isinstance(data, Mapping):
            raise BadCatalog(f"{where}: expected a JSON object (the build record), got a JSON {type(data).__name__}; "
                             "the build is damaged: rerun `builders build`")
        data = dict(data)
        fmt = data.pop("format", 1)
        if not isinstance(fmt, int) or isinstance(fmt, bool) or not 1 <= fmt <= BUILD_FORMAT:
            raise BadCatalog(f"{where}: build record format {fmt!r}, this version reads formats 1 to {BUILD_FORMAT}; "
                             "upgrade slotmim-data, or rebuild with this version's `builders build`")
        known, extra = {}, {}
        for key, value in data.items():
            types = _TYPES.get(key)
            if types is None:
                extra[key] = value
                continue
            if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
                want = " or ".join("null" if t is type(None) else t.__name__ for t in types)
                raise BadCatalog(f"{where}: {key} is {value!r}, expected {want}; the build is damaged: "
                                 "rerun `builders build`")
            known[key] = value
        known["shards"] = tuple(_shard_info(entry, where) for entry in known.get("shards", ()))
        return cls(**known, extra=extra, format=fmt)

    @classmethod
    def read(cls, build_dir: str | os.PathLike) -> BuildInfo:
        """The build record of a build folder; a one-line :class:`BadCatalog` when it is missing, unreadable, not
        JSON, or not a build record."""
        path = Path(build_dir) / BUILD_FILE
        try:
            data = json.loads(path.read_bytes())
        except OSError as exc:
            raise BadCatalog(f"{path}: cannot be read ({exc.strerror or exc}); the build is unfinished or damaged: "
                             "rerun `builders build`") from None
        except ValueError as exc:
            raise BadCatalog(f"{path}: not JSON ({str(exc)[:120]}); the build is damaged: rerun `builders build`") \
                from None
        return cls.from_dict(data, path)

    def write(self, build_dir: str | os.PathLike) -> None:
        """``build_dir/build.json``, atomically: the mark of a finished build, so the builder writes it last."""
        write_atomic(Path(build_dir) / BUILD_FILE, json.dumps(self.to_dict(), indent=1) + "\n")


def _shard_info(entry: object, where: str | os.PathLike) -> ShardInfo:
    def whole(key: str) -> bool:
        return isinstance(entry.get(key), int) and not isinstance(entry.get(key), bool)

    if not isinstance(entry, Mapping) or not isinstance(entry.get("name"), str) or not whole("count") \
            or not whole("bytes") or not isinstance(entry.get("sha256"), str):
        raise BadCatalog(f"{where}: shard entry {entry!r} is not {{name, count, bytes, sha256}}; the build is damaged: "
                         "rerun `builders build`")
    return ShardInfo(entry["name"], entry["count"], entry["bytes"], entry["sha256"])


# ---------------------------------------------------------------------------------------------- finished builds

def is_finished(build_dir: str | os.PathLike) -> bool:
    """The one definition of a finished build: ``catalog.parquet`` beside a ``build.json`` that parses as a build
    record. (A build writes build.json last, so a killed or hand-made folder is never taken for a build.)"""
    folder = Path(build_dir)
    try:
        if not (folder / CATALOG_FILE).is_file():
            return False
        st = os.stat(folder / BUILD_FILE)
    except OSError:  # an unreadable or looping entry is not a build
        return False
    if not stat.S_ISREG(st.st_mode):
        return False
    return _parses(str(folder.resolve()), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=4096)
def _parses(folder: str, dev: int, ino: int, size: int, mtime_ns: int) -> bool:
    """Whether the build.json of this identity parses (cached: the viewer looks at every build on each request)."""
    try:
        BuildInfo.read(folder)
    except BadCatalog:
        return False
    return True


def finished_builds(root: str | os.PathLike) -> dict[str, Path]:
    """name -> build folder of every finished build (:func:`is_finished`) directly under ``root``, by name; hidden
    folders (a build's staging folder, an old build being deleted, caches) are not builds."""
    root = Path(root)
    try:
        entries = sorted(root.iterdir()) if root.is_dir() else []
    except OSError:
        return {}
    return {d.name: d for d in entries if not d.name.startswith(".") and is_finished(d)}


# ---------------------------------------------------------------------------------------------- the catalog

class Catalog:
    """A finished build: its record, its catalog file, the shard list under the one containment rule, and row
    access. Open one with :meth:`Catalog.open`; file descriptors are opened lazily, one per shard and process."""

    def __init__(self, build_dir: Path, info: BuildInfo, path: Path | None = None):
        self.dir = Path(build_dir)
        self.info = info
        self.path = Path(path) if path is not None else self.dir / CATALOG_FILE  # the catalog.parquet
        self._counts: dict[str, int] | None = None
        self._fds: dict[object, tuple[int, int]] = {}  # shard -> (descriptor, file size)
        self._pid = os.getpid()

    @classmethod
    def open(cls, spec: str | os.PathLike, root: str | os.PathLike | None = None) -> Catalog:
        """The finished build ``spec`` names (a build folder, its catalog.parquet, or a build name under the
        catalogs root): a one-line :class:`CatalogNotFound` when there is none, :class:`BadCatalog` when its
        build.json does not parse."""
        folder = resolve_catalog(spec, root)
        return cls(folder, BuildInfo.read(folder), catalog_file(spec, root))

    def __repr__(self) -> str:
        return f"Catalog({str(self.dir)!r})"

    # -- where things are
    @property
    def name(self) -> str:
        return self.dir.name

    @property
    def shard_dir(self) -> Path:
        return self.dir / SHARD_DIR

    # -- what the record says
    @property
    def grouped(self) -> bool:
        """True when the builder laid the shards out by locality (Ego4D: each shard a run of whole videos)."""
        return self.info.grouped

    @property
    def recipe(self) -> str:
        """The recipe the catalog was built from, else the folder name."""
        return self.info.recipe or self.name

    @property
    def digest(self) -> str | None:
        """The build's plan digest: the same rows and parameters give the same digest, so a rebuilt or moved copy
        of a catalog is recognised as the same catalog."""
        return self.info.plan_digest or None

    # -- rows
    def schema(self):
        """The catalog file's ``pyarrow.Schema``."""
        import pyarrow.parquet as pq  # third-party, kept off the commands' start-up

        try:
            return pq.read_schema(self.path)
        except Exception as exc:  # noqa: BLE001 - pyarrow raises its own types for every kind of damage
            raise self._unreadable(exc) from None

    def _unreadable(self, exc: Exception) -> BadCatalog:
        first = str(exc).splitlines()[0] if str(exc) else ""  # pyarrow's messages can run over several lines
        return BadCatalog(f"catalog {self.path} could not be read as Parquet ({type(exc).__name__}: {first}); "
                          "rerun `builders build`")

    def read_table(self, columns: list[str] | tuple[str, ...] | None = None):
        """The catalog's rows (these columns) as a ``pyarrow.Table``; a one-line :class:`BadCatalog` when the file
        does not read or lacks one of them."""
        import pyarrow.parquet as pq  # third-party, kept off the commands' start-up

        if columns is not None:
            missing = [c for c in columns if c not in self.schema().names]
            if missing:
                raise BadCatalog(f"catalog {self.path} lacks columns {', '.join(missing)}; rebuild it with "
                                 "`builders build`")
        try:
            return pq.read_table(self.path, columns=list(columns) if columns is not None else None)
        except Exception as exc:  # noqa: BLE001 - as in schema()
            raise self._unreadable(exc) from None

    @property
    def num_rows(self) -> int:
        return sum(self.shard_counts().values())

    # -- shards
    def shard_path(self, name: object) -> Path:
        """:func:`shard_path` of this build."""
        return shard_path(self.dir, name)

    def shard_counts(self) -> dict[str, int]:
        """shard name -> rows in it, names sorted, every name checked by the containment rule; a one-line
        :class:`BadCatalog` for a row without a shard or a shard name that leaves ``shards/``."""
        if self._counts is None:
            column = self.read_table(["shard"]).column("shard")
            counts: dict[str, int] = {}
            for name in column.to_pylist():
                if name is None:
                    raise BadCatalog(f"catalog {self.path} has rows without a shard; rebuild it with `builders build`")
                if name not in counts:
                    shard_path(self.dir, name)
                    counts[name] = 0
                counts[name] += 1
            self._counts = dict(sorted(counts.items()))
        return self._counts

    @functools.cached_property
    def shards(self) -> list[tuple[str, int]]:
        """(shard path, rows in it) per shard, sorted by name; a one-line :class:`BadCatalog` when a shard file is
        missing."""
        counts = self.shard_counts()
        missing = [n for n in counts if not self.shard_path(n).is_file()]
        if missing:
            raise BadCatalog(f"catalog {self.path}: {len(missing)} of {len(counts)} shards missing under "
                             f"{self.shard_dir} (first: {missing[0]}); rebuild or copy the shards folder")
        return [(str(self.shard_dir / n), c) for n, c in counts.items()]

    # -- bytes
    def read_image(self, row: Mapping[str, Any]) -> bytes:
        """The stored JPEG bytes of a catalog row (its ``shard``, ``offset`` and ``size``), by :meth:`read_bytes`."""
        return self.read_bytes(row["shard"], row["offset"], row["size"], item=f"image {row.get('id', '?')}")

    def read_bytes(self, shard: object, offset: object, size: object, *, max_bytes: int = MAX_IMAGE_BYTES,
                   item: str = "a row") -> bytes:
        """``size`` bytes at ``offset`` of the shard ``shard``: one ``pread`` at a tar member's data offset, the one
        reader of stored image bytes (training's evaluations, the viewer). Each step is checked, and each failure
        is a one-line :class:`BadCatalog` naming ``item`` (`builders verify` finds every such row): the shard name
        passes the containment rule; the range is whole numbers, ``offset >= 0`` and ``0 < size <= max_bytes``
        (a larger ``size`` is a corrupt row, never an allocation); the shard is opened without following a
        link and without blocking (a FIFO never hangs a reader) and is a regular file; the range lies inside it.
        The shard stays open for the next read (one descriptor per shard and process)."""
        try:
            start, count = operator.index(offset), operator.index(size)  # ints, numpy ints; not "3", 3.0, None
        except TypeError:
            start = count = -1
        if start < 0 or not 0 < count <= max_bytes:
            raise BadCatalog(f"catalog {self.dir}: {item}: byte range {offset!r}+{size!r} is not valid (at most "
                             f"{max_bytes} bytes from an offset of 0 or more); run `builders verify`")
        offset, size = start, count
        fd, length = self._open_shard(shard)
        if offset + size > length:
            raise BadCatalog(f"shard {self.shard_dir / shard} is truncated at {item}")
        data = os.pread(fd, size, offset)
        if len(data) != size:
            raise BadCatalog(f"shard {self.shard_dir / shard} is truncated at {item}")
        return data

    def _open_shard(self, shard: object) -> tuple[int, int]:
        """(descriptor, file size) of a shard, opened once per process (a forked worker opens its own)."""
        if os.getpid() != self._pid:
            self._fds, self._pid = {}, os.getpid()
        got = self._fds.get(shard) if isinstance(shard, str) else None  # not a str: shard_path says why
        if got is not None:
            return got
        path = self.shard_path(shard)
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
        except OSError as exc:
            raise BadCatalog(f"catalog {self.dir}: shard {shard} cannot be opened ({exc.strerror or exc}); "
                             "rebuild or copy the shards folder") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            os.close(fd)
            raise BadCatalog(f"catalog {self.dir}: shard {shard} is not a regular file; rebuild or copy the "
                             "shards folder")
        kept = self._fds.setdefault(shard, (fd, st.st_size))  # two threads opening the same shard: one fd stays
        if kept[0] != fd:
            os.close(fd)
        return kept

    def close(self) -> None:
        for fd, _ in self._fds.values():
            try:
                os.close(fd)
            except OSError:
                pass
        self._fds = {}

    def __del__(self) -> None:
        self.close()
