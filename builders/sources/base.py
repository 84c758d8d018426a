"""What a source reader is: it lists records cheaply and hands back their payloads.

A reader knows its raw layout and nothing about tars, catalogs or resizing. Two calls matter:

* ``records(root, splits)`` enumerates every candidate image without decoding anything (a directory
  walk, an annotation file, a tar index, a video's duration). The planner ranks and samples these.
* ``load(root, records)`` yields ``(record, payload)`` for the records one worker must store, where the
  payload is the encoded bytes of a file, a decoded ``PIL.Image`` (video frames, renders), or a
  ``Reject`` saying why it could not be read. A reader may reorder reads for locality (e.g. by video);
  the writer stores records in the order they are yielded, which must be deterministic.

``root`` is always the source's own folder under the data root (``<data-root>/<source.dirname>``);
``Record.source_path`` is relative to the data root, so provenance survives moving the tree.

The rest of the protocol is declared here, with defaults, and read by the planner and the content
checks as plain attributes (``payload_kind``, ``needs_raw_data``, ``seeded_by_build``, ``reads_dirs``,
``details``).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from slotmim_core.registry import Registry

from ..records import LayoutError, Payload, Record, Reject, read_file

__all__ = ["SOURCES", "LayoutError", "Payload", "Record", "Reject", "Source", "read_file", "register"]


@dataclass
class Source:
    """Base class of source readers; subclasses set the class attributes and implement records()."""

    name: ClassVar[str]
    dirname: ClassVar[str]  # folder under the data root
    splits: ClassVar[tuple[str, ...]]  # splits that exist
    default_splits: ClassVar[tuple[str, ...]]
    layout: ClassVar[str]  # the expected layout, one line, shown by `builders list` and in errors
    kind: ClassVar[str] = ""  # Object / Scene / Web / Ego / Robot (paper Table 1 "Type")
    # What load() yields: "bytes" (file bytes: the exact dedup and the leakage check hash them) or
    # "image" (decoded frames, renders: not hashed). The default load() yields bytes; a reader that
    # overrides load() yields images unless its class says "bytes" (see __init_subclass__).
    payload_kind: ClassVar[str] = "bytes"
    # False: the reader generates its data (simulated renders), so a build runs without a data root.
    needs_raw_data: ClassVar[bool] = True
    # True: the build's --seed is handed to the reader as its `seed` (simulated episodes).
    seeded_by_build: ClassVar[bool] = False
    # Top folders under the data root whose files this reader's records point at (default: its own
    # dirname). Two sources sharing one are checked for records reading the same file (LVIS -> coco).
    reads_dirs: ClassVar[tuple[str, ...]] = ()
    # The recipe options this reader reads (`options = {...}` of its component). Any other key is a one-line
    # error before a build starts (check_options), for every reader alike: a typo is never silently ignored.
    known_options: ClassVar[tuple[str, ...]] = ()
    options: dict[str, Any] = field(default_factory=dict)  # per-recipe reader options
    # Given by the build driver when it constructs the reader (`get_source(..., seed=, index_dir=)`), never set
    # on it afterwards. `seed`: the build's --seed, for seeded readers (None: the recipe option `seed`, else 0).
    seed: int | None = None
    # A folder next to the catalogs where the reader may cache what it derives from its raw files (cc12m: tar
    # member indexes). None: no cache.
    index_dir: Path | None = None
    # Filled by records(): facts about what was read (e.g. objects365's version), copied into
    # build.json's per-source counts.
    details: dict[str, Any] = field(default_factory=dict)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "load" in cls.__dict__ and "payload_kind" not in cls.__dict__:
            cls.payload_kind = "image"

    def fresh(self) -> "Source":
        """A new reader with the same options and none of the state records() built up (what a
        worker process is handed)."""
        return type(self)(options=dict(self.options), seed=self.seed, index_dir=self.index_dir)

    @property
    def top_dirs(self) -> tuple[str, ...]:
        return self.reads_dirs or (self.dirname,)

    def locality(self, record: Record) -> tuple | None:
        """A sort key placing records that are cheaper to read together next to each other in the shard
        layout (Ego4D: frames of one video, in time order), or None: the plan's rank order. Only the
        layout changes (which shard and key a record gets), never which records are selected."""
        return None

    def check_options(self) -> None:
        """LayoutError for a recipe option this reader does not read (`seed` is the build's, for seeded readers)."""
        allowed = set(self.known_options) | ({"seed"} if self.seeded_by_build else set())
        unknown = sorted(set(self.options) - allowed, key=str)
        if unknown:
            known = ", ".join(self.known_options) or "none"
            raise LayoutError(f"source '{self.name}': unknown option {unknown[0]!r} in the recipe; known: {known}")

    def check(self, root: Path, splits: Iterable[str]) -> None:
        """Raise LayoutError (one line: what is missing, where, what to do) before a build starts."""
        if not root.is_dir():
            raise LayoutError(
                f"source '{self.name}': folder {root} does not exist; expected {self.layout}"
            )

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        raise NotImplementedError

    def load(self, root: Path, records: list[Record]) -> Iterator[tuple[Record, Payload]]:
        """Default: each record is a file at data_root/source_path, read as bytes."""
        data_root = root.parent if self.dirname else root
        for rec in records:
            yield rec, read_file(data_root / rec.source_path)


SOURCES: Registry[type[Source]] = Registry("source", error=LayoutError)


def register(cls: type[Source]) -> type[Source]:
    """Class decorator: enter a reader in :data:`SOURCES` under its ``name``, described by its ``layout``."""
    if cls.name in SOURCES:
        if SOURCES.get(cls.name) is cls:  # a module imported twice registers the same class again
            return cls
        raise RuntimeError(f"two source readers are named {cls.name!r}")
    SOURCES.add(cls.name, cls, getattr(cls, "layout", ""))
    return cls
