"""What the web app reads: the sandboxed catalog connection, rows by id, image bytes through the catalog
(shard, offset, size), thumbnails made from those bytes (cached, bounded), and a build's report files.

Image bytes are found only through a catalog row: a request names a catalog and an id, never a path. The
row's shard must be a plain file name under that build's `shards/` (no `..`, no absolute path, no symlink
out of it), and the byte range must lie inside the file.

The builds under --out are looked at again on every request (one directory listing and two `stat`s per
build): a build that appears, disappears or is swapped for a rebuild gives a new *generation* (a fresh
sandboxed connection over what is there now), and every cache (row locations, thumbnails, stats) is keyed
on the build's identity (inode, size and mtime of its build.json and catalog.parquet), so bytes located
in one build are never served for another."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import duckdb
from PIL import Image

from builders.query import UNION_VIEW, Catalogs, QueryError, built_catalogs, check_read_only, open_catalogs, quote_ident
from slotmim_core.catalogs import BUILD_FILE, CATALOG_FILE, MAX_IMAGE_BYTES, BadCatalog, BuildInfo, Catalog, shard_path

log = logging.getLogger(__name__)

LOCATION_COLUMNS = ("id", "shard", "offset", "size", "sha256")
PREFETCH_MAX = 200  # thumbnails started per page
MAX_OFFSET = 1 << 40  # rows skipped by paging; DuckDB's LIMIT/OFFSET are 64-bit, a larger page is refused


class NotFound(Exception):
    pass


# A row the viewer cannot serve: the core's one-line BadCatalog as it is (a shard outside the build, a byte range
# outside its file: Catalog.read_bytes), and the viewer's own refusals (a report that does not read, TooLarge).
BadRow = BadCatalog


class TooLarge(BadRow):
    """Stored bytes whose decoded image would exceed the pixel budget (a decompression bomb)."""


def build_identity(build_dir: Path) -> str | None:
    """A short string that changes whenever the build is rewritten or swapped: inode, size and mtime of its
    build.json and catalog.parquet. None if either is missing."""
    parts = []
    for name in (BUILD_FILE, CATALOG_FILE):
        try:
            st = os.stat(build_dir / name)
        except OSError:  # pragma: no cover - a build removed between the listing and this stat (a race)
            return None
        parts.append(f"{st.st_dev}.{st.st_ino}.{st.st_size}.{st.st_mtime_ns}")
    return "-".join(parts)


class Generation:
    """One look at --out: the sandboxed connection over the builds found, their identities, this
    generation's per-thread cursors and its builds' shard readers."""

    def __init__(self, out: Path, idents: dict[str, str], on_warning=None):
        self.idents = idents
        self.cats: Catalogs = open_catalogs(out, on_warning=on_warning)
        self.catalogs: dict[str, Catalog] = {}  # name -> the core's Catalog (image bytes), opened on first read
        self.local = threading.local()
        self.lock = threading.Lock()

    def cursor(self) -> duckdb.DuckDBPyConnection:
        cur = getattr(self.local, "cur", None)
        if cur is None:
            with self.lock:  # cursors are made one at a time; each is then used by its own thread only
                cur = self.local.cur = self.cats.cursor()
        return cur


@dataclass(frozen=True)
class Location:
    catalog: str
    id: str
    shard: str
    offset: int
    size: int
    sha256: str | None
    ident: str = ""  # the build's identity when the row was read


class LRUBytes:
    """A thread-safe LRU cache of byte strings, bounded by their total size."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.bytes = 0
        self.hits = self.misses = 0
        self._d: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            val = self._d.get(key)
            if val is None:
                self.misses += 1
                return None
            self._d.move_to_end(key)
            self.hits += 1
            return val

    def put(self, key, val: bytes) -> None:
        if len(val) > self.max_bytes:
            return
        with self._lock:
            old = self._d.pop(key, None)
            if old is not None:
                self.bytes -= len(old)
            self._d[key] = val
            self.bytes += len(val)
            while self.bytes > self.max_bytes:
                _, v = self._d.popitem(last=False)
                self.bytes -= len(v)

    def __len__(self):
        return len(self._d)


class Store:
    def __init__(self, out: Path, *, thumb_cache_mb: float = 64, thumb_side: int = 160,
                 location_cache: int = 100_000, on_warning=None, sql_timeout_s: float = 60,
                 decode_slots: int | None = None):
        self.out = Path(out)
        self.sql_timeout_s = sql_timeout_s
        self.thumb_side = thumb_side
        self.thumbs = LRUBytes(int(thumb_cache_mb * (1 << 20)))
        self.on_warning = on_warning
        self._locations: OrderedDict = OrderedDict()
        self._location_cap = location_cache
        self._lock = threading.Lock()
        self._reopen = threading.Lock()
        self._inflight: dict = {}
        cores = os.cpu_count() or 2
        self._pool = ThreadPoolExecutor(max(2, cores), thread_name_prefix="thumbs")
        # Decodes at once, whatever asks for them (prefetch pool, request threads): each may hold up to the
        # pixel budget in memory (89.5 Mpx x 3 bytes), so this bounds the server's peak.
        self._decodes = threading.BoundedSemaphore(decode_slots or min(4, max(2, cores)))
        self._warned: set[str] = set()
        self.gen = self._open(self._scan())
        self._warm()

    def _scan(self) -> dict[str, str]:
        idents = {}
        for name, path in built_catalogs(self.out).items():
            ident = build_identity(path.parent)
            if ident is not None:  # pragma: no branch - None only in the race above
                idents[name] = ident
        return idents

    def _open(self, idents: dict[str, str]) -> Generation:
        def warn(message: str) -> None:  # a warning is said once per server, not on every reopening
            if message not in self._warned:
                self._warned.add(message)
                if self.on_warning is not None:
                    self.on_warning(message)
                else:
                    log.warning("%s", message)
        return Generation(self.out, idents, on_warning=warn)

    def _warm(self) -> None:
        for view in list(self.gen.cats.views.values())[:20]:  # the first page should not pay DuckDB's first scan
            try:
                self.select(f"SELECT id FROM {quote_ident(view)} LIMIT 1")
            except duckdb.Error as exc:  # its pages say so when asked; the server still starts
                log.warning("view %s does not read: %s", view, str(exc).splitlines()[0])
        res = self.cursor().sql("SELECT 1 AS x").arrow()  # nor the first Arrow export (~0.5 s of imports)
        if hasattr(res, "read_all"):  # pragma: no branch - a duckdb whose arrow() gives a Table
            res.read_all()

    def refresh(self) -> Generation:
        """The current generation: the builds under --out looked at again (cheap: a listing and two stats per
        build); reopened when one appeared, went away or was swapped for another."""
        idents = self._scan()
        if idents != self.gen.idents:
            with self._reopen:
                if idents != self.gen.idents:  # pragma: no branch - false when another request reopened first
                    self.gen = self._open(idents)
                    log.info("builds under %s changed: %d catalogs now", self.out, len(self.gen.cats.views))
        return self.gen

    @property
    def cats(self) -> Catalogs:
        return self.gen.cats

    def ident(self, catalog: str) -> str:
        ident = self.gen.idents.get(catalog)
        if ident is None or catalog not in self.gen.cats.views:
            raise NotFound(f"no catalog named {catalog!r}")
        return ident

    @property
    def names(self) -> list[str]:
        return list(self.cats.views)

    @property
    def warnings(self) -> list[str]:
        return self.cats.warnings

    def build_dir(self, catalog: str) -> Path:
        if catalog not in self.cats.paths:
            raise NotFound(f"no catalog named {catalog!r}")
        return self.cats.paths[catalog].parent

    def view(self, catalog: str) -> str:
        if catalog not in self.cats.views:
            raise NotFound(f"no catalog named {catalog!r}")
        return self.cats.views[catalog]

    def cursor(self) -> duckdb.DuckDBPyConnection:
        """This thread's cursor on the current generation's sandboxed connection."""
        return self.gen.cursor()

    def build_info(self, catalog: str) -> BuildInfo:
        """The build's record (the core's BuildInfo); an empty one, with a warning, when it no longer reads."""
        try:
            return BuildInfo.read(self.build_dir(catalog))
        except BadCatalog as exc:
            log.warning("%s", exc)
            return BuildInfo()

    def sql(self, sql: str, limit: int | None = None, offset: int = 0):
        """The user's SQL on the sandboxed connection: (pyarrow Table, has_more). QueryError on refusal or
        error. With a limit, the statement only ever runs with LIMIT limit+1 OFFSET offset applied."""
        queries = check_read_only(sql)
        if len(queries) != 1:
            raise QueryError("the SQL box runs one statement at a time")
        if limit is not None and not (0 < limit <= 10_000 and 0 <= offset <= MAX_OFFSET):
            raise QueryError(f"page out of range: at most {MAX_OFFSET:,} rows can be skipped")
        with self._timed() as cur:
            rel = self._relation(cur, queries[0])
            if limit is not None:
                rel = rel.limit(limit + 1, offset)
            tbl = self._arrow(rel)
        if limit is not None and tbl.num_rows > limit:
            return tbl.slice(0, limit), True
        return tbl, False

    def _relation(self, cur, query: str):
        try:
            return cur.sql(query)  # a SELECT or EXPLAIN SELECT (checked): always a relation
        except duckdb.InterruptException:  # pragma: no cover - binding runs nothing: the timer cannot stop it here
            raise
        except duckdb.Error as exc:
            raise self.sql_error(exc) from None

    def _arrow(self, rel):
        try:
            tbl = rel.arrow()
            return tbl.read_all() if hasattr(tbl, "read_all") else tbl
        except duckdb.InterruptException:
            raise
        except duckdb.Error as exc:
            raise self.sql_error(exc) from None
        except (ArithmeticError, ValueError, TypeError) as exc:  # pragma: no cover - a value Arrow cannot hold (none
            # found: duckdb 1.4 exports every type, or raises its own Error)
            raise QueryError(f"the result holds a value that cannot be shown ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''}); cast it to VARCHAR") from None

    def sql_error(self, exc: duckdb.Error) -> QueryError:
        """The one-line message `builders query` gives for the same error."""
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "does not exist" in msg:
            msg += f" (views: {', '.join(self.cats.views.values()) or 'none'}, plus {UNION_VIEW!r})"
        elif "disabled by configuration" in msg or "Permission Error" in msg:
            msg += " (queries read the catalogs' views only: no other files, URLs or extensions)"
        return QueryError(msg)

    @contextlib.contextmanager
    def _timed(self):
        """This thread's cursor, interrupted if the statement runs past the time limit (a runaway query must
        not hold a thread); the interruption is one QueryError."""
        cur = self.cursor()
        timer = threading.Timer(self.sql_timeout_s, cur.interrupt)
        timer.start()
        try:
            yield cur
        except duckdb.InterruptException:
            raise QueryError(f"the query ran longer than {self.sql_timeout_s:g} s and was stopped; "
                             "narrow it (WHERE, LIMIT) or use builders query") from None
        finally:
            timer.cancel()

    def grouped(self, sql: str, exprs: dict[str, str]) -> tuple[int, dict[str, list[tuple]]]:
        """(row count, name -> [(value, count)]) over the full result of the user's statement `sql`: one scan,
        GROUPING SETS of our own expressions `exprs` over the result's columns, within the page's time limit."""
        queries = check_read_only(sql)
        if len(queries) != 1:
            raise QueryError("the SQL box runs one statement at a time")
        names = list(exprs)
        keyed = "".join([f"({exprs[n]}) AS {quote_ident('g_' + n)}, " for n in names] +
                         [f"grouping({quote_ident('g_' + n)}) AS {quote_ident('x_' + n)}, " for n in names])
        sets = ", ".join([f"({quote_ident('g_' + n)})" for n in names] + ["()"])
        with self._timed() as cur:
            rel = self._relation(cur, queries[0])
            try:
                rows = rel.query("result_rows", f"SELECT {keyed}count(*) AS n FROM result_rows "
                                                f"GROUP BY GROUPING SETS ({sets})").fetchall()
            except duckdb.InterruptException:
                raise
            except duckdb.Error as exc:
                raise self.sql_error(exc) from None
        k = len(names)
        total, out = 0, {n: [] for n in names}
        for r in rows:
            values, flags, n = r[:k], r[k:2 * k], r[-1]
            ungrouped = [i for i, f in enumerate(flags) if f == 0]
            if not ungrouped:
                total = n
            else:  # grouping sets of one expression each: exactly one is not rolled up
                out[names[ungrouped[0]]].append((values[ungrouped[0]], n))
        return total, out

    def select(self, sql: str, params: list | None = None) -> list[dict]:
        """Our own parameterised SQL on the sandboxed connection (views only; values bound, never pasted)."""
        cur = self.cursor()
        res = cur.execute(sql, params or [])
        cols = [d[0] for d in res.description]
        return [dict(zip(cols, r)) for r in res.fetchall()]

    def row(self, catalog: str, id_: str) -> dict:
        rows = self.select(f"SELECT * FROM {quote_ident(self.view(catalog))} WHERE id = ? LIMIT 1", [id_])
        if not rows:
            raise NotFound(f"{catalog}: no image with id {id_!r}")
        return rows[0]

    # -- locations --------------------------------------------------------------------------------------
    def _remember(self, loc: Location) -> None:
        with self._lock:
            self._locations[(loc.catalog, loc.ident, loc.id)] = loc
            self._locations.move_to_end((loc.catalog, loc.ident, loc.id))
            while len(self._locations) > self._location_cap:
                self._locations.popitem(last=False)

    def locate_many(self, ids: list[str], catalogs: list[str | None] | None = None) -> dict[int, Location]:
        """Index in `ids` -> Location, resolving each id in its given catalog or, where none is given, in the
        first catalog that has it. One query per catalog involved."""
        found: dict[int, Location] = {}
        want: dict[str, dict[str, list[int]]] = {}
        for i, id_ in enumerate(ids):
            if not isinstance(id_, str):
                continue
            cat = catalogs[i] if catalogs else None
            for name in ([cat] if cat in self.cats.views else self.names):
                want.setdefault(name, {}).setdefault(id_, []).append(i)
        for name, by_id in want.items():
            ident = self.ident(name)
            cols = ", ".join(quote_ident(c) for c in LOCATION_COLUMNS)
            rows = self.select(f"SELECT {cols} FROM {quote_ident(self.cats.views[name])} "
                               "WHERE id IN (SELECT unnest(?::VARCHAR[]))", [list(by_id)])
            for r in rows:
                loc = Location(name, r["id"], r["shard"], r["offset"], r["size"], r["sha256"], ident)
                self._remember(loc)
                for i in by_id.get(r["id"], []):
                    found.setdefault(i, loc)
        return found

    def locate(self, catalog: str, id_: str) -> Location:
        ident = self.ident(catalog)
        with self._lock:
            loc = self._locations.get((catalog, ident, id_))
        if loc is not None:
            return loc
        got = self.locate_many([id_], [catalog])
        if 0 not in got:
            raise NotFound(f"{catalog}: no image with id {id_!r}")
        return got[0]

    # -- bytes ------------------------------------------------------------------------------------------
    def catalog(self, name: str) -> Catalog:
        """The core's :class:`Catalog` of build ``name`` as this generation sees it (a rebuilt build is a new
        generation, so a new object); its shards are opened on first read and stay open with it."""
        gen = self.gen
        found = gen.catalogs.get(name)
        if found is None:
            found = gen.catalogs.setdefault(name, Catalog(self.build_dir(name), self.build_info(name)))
        return found

    def shard_path(self, catalog: str, shard: str) -> Path:
        """The shard file of a catalog row, by the core's one containment rule (inside the build's shards/
        folder, links resolved); a row that breaks it is the core's one-line BadCatalog (the page says why)."""
        return shard_path(self.build_dir(catalog), shard)

    def image_bytes(self, loc: Location) -> bytes:
        """The stored bytes of a located image, by the core's one reader (:meth:`Catalog.read_bytes`: the
        containment rule, no link followed, a regular file, the byte range inside it and at most
        MAX_IMAGE_BYTES)."""
        return self.catalog(loc.catalog).read_bytes(loc.shard, loc.offset, loc.size, max_bytes=MAX_IMAGE_BYTES,
                                                    item=f"image {loc.id}")

    def cached_thumbnail(self, catalog: str, id_: str) -> tuple[Location, bytes] | None:
        """A thumbnail already made for the build as it is now, without touching DuckDB (None if none)."""
        ident = self.gen.idents.get(catalog)
        with self._lock:
            loc = self._locations.get((catalog, ident, id_))
        if loc is None:
            return None
        hit = self.thumbs.get(self._thumb_key(loc))
        return None if hit is None else (loc, hit)

    def thumbnail(self, loc: Location) -> bytes:
        """The thumbnail of a located image: from the cache, from a prefetch already making it, or made now."""
        key = self._thumb_key(loc)
        hit = self.thumbs.get(key)
        if hit is not None:
            return hit
        with self._lock:
            fut = self._inflight.get(key)
            owner = fut is None
            if owner:
                fut = self._inflight[key] = Future()
        if not owner:
            return fut.result()
        try:
            raw = self.image_bytes(loc)
            with self._decodes:
                data = make_thumbnail(raw, self.thumb_side)
            self.thumbs.put(key, data)
            fut.set_result(data)
            return data
        except BaseException as exc:
            fut.set_exception(exc)
            raise
        finally:
            with self._lock:
                self._inflight.pop(key, None)

    def _thumb_key(self, loc: Location) -> tuple:
        return (loc.catalog, loc.ident, loc.id, loc.sha256, loc.shard, loc.offset, loc.size, self.thumb_side)

    def prefetch(self, locs: list[Location]) -> None:
        """Start making the thumbnails a page is about to ask for (in page order), on all cores, while the
        page itself travels to the browser. Failures are left for the thumbnail request to report."""
        for loc in locs[:PREFETCH_MAX]:
            key = self._thumb_key(loc)
            if self.thumbs.get(key) is None and key not in self._inflight:
                self._pool.submit(self._quiet_thumbnail, loc)

    def _quiet_thumbnail(self, loc: Location) -> None:
        try:
            self.thumbnail(loc)
        except Exception as exc:  # noqa: BLE001 - the browser's own request reports it
            log.debug("prefetch of %s/%s: %s", loc.catalog, loc.id, exc)

    # -- a build's report files ------------------------------------------------------------------------
    def report_table(self, catalog: str, name: str, limit: int = 200, offset: int = 0):
        """Rows of duplicates/near_duplicates/leakage/rejects.parquet of a build (fixed names only)."""
        if name not in REPORT_FILES:
            raise NotFound(name)
        path = self.build_dir(catalog) / f"{name}.parquet"
        if not path.is_file():
            return None, 0
        import pyarrow.parquet as pq
        try:
            pf = pq.ParquetFile(path)
            n = pf.metadata.num_rows
            tbl = pf.read().slice(offset, limit)
        except Exception as exc:  # a corrupt report must not take the page down  # noqa: BLE001
            raise BadRow(f"{path}: does not read ({type(exc).__name__}: {exc})") from None
        return tbl.to_pylist(), n


REPORT_FILES = ("duplicates", "near_duplicates", "leakage", "rejects")


def make_thumbnail(data: bytes, side: int) -> bytes:
    """A JPEG at most `side` pixels on its longer side, decoded with libjpeg's DCT scaling where it can.
    TooLarge, before any pixel is decoded, for an image over the builder's pixel budget."""
    with Image.open(io.BytesIO(data)) as im:
        w, h = im.size
        budget = Image.MAX_IMAGE_PIXELS  # the builder's rule: over this, a file is a "decompression bomb"
        if budget and w * h > budget:
            raise TooLarge(f"{w}x{h} = {w * h:,} pixels is over the decode budget of {budget:,} "
                           "(a decompression bomb; the builder rejects such files)")
        scale = min(1.0, side / max(w, h, 1))
        target = (max(1, round(w * scale)), max(1, round(h * scale)))
        im.draft("RGB", target)  # the smallest DCT scale that still covers the thumbnail's own size
        im = im.convert("RGB")
        if im.size != target:
            im = im.resize(target, Image.Resampling.BILINEAR, reducing_gap=None)
        buf = io.BytesIO()
        im.save(buf, "JPEG", quality=80)
    return buf.getvalue()
