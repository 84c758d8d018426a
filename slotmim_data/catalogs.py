"""Where catalogs are, by one rule that every command uses (``builders``, ``slotmim-train``, ``slotmim-eval``).

A catalog argument is, in this order:

1. a build folder holding ``catalog.parquet`` (``catalogs/demo``), or that ``catalog.parquet`` file itself;
2. a build name (``demo``, ``inet-241k``; no path separator) found under the catalogs root, which is
   ``--out`` where a command has one, else ``$SLOTMIM_CATALOGS``, else ``./catalogs``.

Anything else is a one-line :class:`CatalogNotFound` that says where it looked and how to build it.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path, PurePosixPath

from slotmim_data.errors import UserError

CATALOG_FILE = "catalog.parquet"
BUILD_FILE = "build.json"
SHARD_DIR = "shards"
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
    """The build folder (holding ``catalog.parquet``) that ``spec`` names; see the module docstring."""
    text = os.fspath(spec)
    path = Path(text)
    if path.is_dir() and (path / CATALOG_FILE).is_file():
        return path
    if path.is_file() and path.suffix == ".parquet":
        return path.parent
    base = catalogs_root(root)
    is_name = text != "" and os.sep not in text and (os.altsep is None or os.altsep not in text)
    if is_name and text not in (".", "..") and (base / text / CATALOG_FILE).is_file():
        return base / text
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


def catalog_file(spec: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """The Parquet file that ``spec`` names (a ``.parquet`` path is taken as it is)."""
    path = Path(os.fspath(spec))
    if path.is_file() and path.suffix == ".parquet":
        return path
    return resolve_catalog(spec, root) / CATALOG_FILE


def read_build_info(build_dir: str | os.PathLike) -> dict:
    """The build record (``build.json``) of a build folder as a dict; a one-line :class:`BadCatalog` when it is
    missing, not JSON, or not a JSON object (a list, a number)."""
    path = Path(build_dir) / BUILD_FILE
    try:
        info = json.loads(path.read_bytes())
    except OSError as exc:
        raise BadCatalog(f"{path}: cannot be read ({exc.strerror or exc}); the build is unfinished or damaged: "
                         "rerun `builders build`") from None
    except ValueError as exc:
        raise BadCatalog(f"{path}: not JSON ({str(exc)[:120]}); the build is damaged: rerun `builders build`") from None
    if not isinstance(info, dict):
        raise BadCatalog(f"{path}: expected a JSON object (the build record), got a JSON {type(info).__name__}; "
                         "the build is damaged: rerun `builders build`")
    return info


def shard_path(build_dir: str | os.PathLike, name: object) -> Path:
    """The one shard containment rule (training, ``verify``, the viewer): a catalog's ``shard`` value names a file
    under the build's ``shards/`` folder, as a relative path without ``.``/``..`` parts, and the file it reaches,
    links resolved, is inside that folder too (a shard symlinked elsewhere is refused like ``../x.tar``). Returns
    the resolved path; a one-line :class:`BadCatalog` otherwise. The file need not exist."""
    build_dir = Path(build_dir)
    if not isinstance(name, str) or not name or "\x00" in name or "\\" in name:
        raise BadCatalog(f"catalog {build_dir}: shard {name!r} is not a file name under {SHARD_DIR}/; "
                         "rebuild it with `builders build`")
    parts = PurePosixPath(name).parts
    if name.startswith("/") or name.endswith("/") or any(part in ("..", ".") for part in parts):
        raise BadCatalog(f"catalog {build_dir}: shard path {name!r} leaves the catalog's {SHARD_DIR}/ folder (absolute "
                         f"or '..'); shard paths must be relative to {SHARD_DIR}/: rebuild it with `builders build`")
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
