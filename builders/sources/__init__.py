"""The source readers, one :data:`SOURCES` registry (``slotmim_core.registry.Registry``) of them: every module in
this package defines a ``Source`` subclass and enters it with the ``@register`` class decorator (``base.py``);
this package imports them all below, so adding a source is adding its file and its name to that import line.
Heavy imports (PyAV, MuJoCo) belong inside the readers' methods."""

from __future__ import annotations

from pathlib import Path

from ..records import LayoutError, Payload, Record, Reject, read_file
from . import cc12m, coco, ego4d, imagenet, kitchen, lvis, metaworld, objects365, openimages  # noqa: F401 (register)
from .base import SOURCES, Source, register


def source_names() -> list[str]:
    return sorted(SOURCES.names())


def get_source(name: str, options: dict | None = None, *, seed: int | None = None,
               index_dir: Path | None = None) -> Source:
    """A new reader of source ``name`` (LayoutError, one line, for an unknown name) with a copy of ``options``;
    ``seed`` (the build's) reaches only readers that are ``seeded_by_build``; ``index_dir``: where it may cache
    what it derives from its raw files."""
    cls = SOURCES.get(name)
    return cls(options=dict(options or {}), seed=seed if cls.seeded_by_build else None, index_dir=index_dir)


__all__ = [
    "SOURCES", "LayoutError", "Payload", "Record", "Reject", "Source", "get_source", "read_file", "register",
    "source_names",
]
