"""The Starlette application of `builders serve`: read-only pages over the catalogs under --out.

Every page is rendered by Jinja2 with autoescaping (catalog values are user data), and served with a
Content-Security-Policy that forbids scripts altogether, so a value that slipped through could not run.
Only GET exists. Image bytes are reached through (catalog, id) -> catalog row -> shards/<shard>[offset:+size].
Ids travel in URLs as a percent-encoded query parameter (`/image/demo?id=...`), so every id round-trips
(`.`, `..`, newlines, `?`, `#`, `%`), and the catalog as one percent-encoded path segment. Requests that
another site makes through the visitor's browser (`Sec-Fetch-Site: cross-site|same-site`, or a foreign
`Origin`) are refused (403) except top-level navigations, and every response says
`Cross-Origin-Resource-Policy: same-origin`.
"""

from __future__ import annotations

import io
import json
import logging
import math
import re
import time
from pathlib import Path
from urllib.parse import quote, urlencode

import pyarrow as pa
from jinja2 import Environment, FileSystemLoader, select_autoescape
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import HTMLResponse, PlainTextResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from builders.query import REPORT_TABLES, QueryError, quote_ident, quote_literal
from builders.stats import catalog_stats

from . import explore
from . import results as res
from .labels import Labels
from .similar import Similarity
from .store import MAX_OFFSET, BadRow, NotFound, Store, TooLarge

log = logging.getLogger(__name__)
HERE = Path(__file__).resolve().parent
PAGE_SIZES = (25, 50, 100, 200)
CSP = ("default-src 'none'; img-src 'self'; style-src 'self'; form-action 'self'; base-uri 'none'; "
       "frame-ancestors 'none'; script-src 'none'; object-src 'none'")
SECURITY_HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff",
                    "Referrer-Policy": "no-referrer", "X-Frame-Options": "DENY",
                    "Cross-Origin-Resource-Policy": "same-origin"}
MAX_CELL = 300  # characters of one table cell shown in result tables
MAX_PAGE = 10**9  # page numbers beyond this are refused (400), whatever the page size
EXPLORE_SIZES = (24, 48, 96, 192)


def _u(text) -> str:
    """One URL path segment, every reserved character percent-encoded (a catalog name)."""
    return quote(_text(text), safe="")


def _q(text) -> str:
    """A query-string value, every reserved character percent-encoded (an id: `.`, `..`, `a\nb` round-trip)."""
    return quote(_text(text), safe="")


def _text(value) -> str:
    """Text that can be encoded as UTF-8: lone surrogates (from non-UTF-8 file names) as \\x.. escapes."""
    text = str(value)
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        pass
    try:
        return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:
        return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _page_number(raw: str | None) -> int:
    """A 0-based page number from the request; ValueError for anything but 0..MAX_PAGE."""
    raw = (raw or "0").strip()
    if not re.fullmatch(r"[0-9]{1,10}", raw) or int(raw) > MAX_PAGE:
        raise ValueError(f"page must be a whole number from 0 to {MAX_PAGE:,}, got {raw[:40]!r}")
    return int(raw)


def _pylist(col) -> list:
    """A result column as Python values; values Python cannot hold (dates past year 9999, infinity dates,
    nanosecond times) as Arrow's own text for them, or a marker."""
    try:
        return col.to_pylist()
    except (ArithmeticError, ValueError, TypeError):
        pass
    try:
        return col.cast(pa.string()).to_pylist()
    except (pa.ArrowException, ArithmeticError, ValueError, TypeError):
        pass
    out = []
    for v in col:
        try:
            out.append(v.as_py())
        except (ArithmeticError, ValueError, TypeError):
            out.append(f"<{v.type} value not shown>")
    return out


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    text = value if isinstance(value, str) else json.dumps(value, default=str) if isinstance(value, (dict, list)) \
        else str(value)
    text = _text(text)
    return text if len(text) <= MAX_CELL else text[:MAX_CELL] + "…"


def _num(value) -> str:
    if value is None:
        return "--"
    if isinstance(value, bool):
        return "✓" if value else "✗"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        return f"{value:,.1f}"
    return str(value)


class App:
    def __init__(self, out: Path, results: Path | None = None, *, thumb_cache_mb: float = 64, on_warning=None,
                 encoders: list[str] | None = None):
        self.store = Store(out, thumb_cache_mb=thumb_cache_mb, on_warning=on_warning)
        self.results = Path(results) if results else None
        self.env = Environment(loader=FileSystemLoader(HERE / "templates"),
                               autoescape=select_autoescape(default=True, default_for_string=True))
        self.env.filters.update(u=_u, q=_q, cell=_cell, num=_num, text=_text)
        self.env.globals.update(page_sizes=PAGE_SIZES)
        self._stats: dict[tuple, dict] = {}  # (catalog, build identity) -> builders stats
        self._report_cols: dict[str, tuple[str, dict]] = {}  # catalog -> (build identity, report columns)
        self._result_files: list[Path] | None = None
        self.labels = Labels()
        self.similar = Similarity(encoders or [])
        self.favicon = _favicon()

    # -- helpers ----------------------------------------------------------------------------------------
    def page(self, template: str, status: int = 200, **ctx) -> HTMLResponse:
        ctx.setdefault("nav_results", self.results is not None)
        ctx.setdefault("view_names", list(self.store.cats.views.values()))
        html = self.env.get_template(template).render(**ctx)
        body = html.encode("utf-8", "backslashreplace")  # a lone surrogate left anywhere cannot make a 500
        return HTMLResponse(body, status_code=status, headers=SECURITY_HEADERS)

    def error(self, status: int, message: str) -> HTMLResponse:
        return self.page("error.html", status=status, message=_text(message))

    def stats(self, catalog: str) -> dict:
        key = (catalog, self.store.ident(catalog))
        hit = self._stats.get(key)
        if hit is not None:
            return hit
        st = catalog_stats(self.store.build_dir(catalog))
        self._stats = {k: v for k, v in self._stats.items() if k[0] != catalog}
        self._stats[key] = st
        return st

    def data_root(self, catalog: str) -> Path | None:
        root = self.store.build_info(catalog).params.get("data_root")
        return Path(root) if isinstance(root, str) and root else None

    def label_names(self, catalog: str) -> dict[str, str]:
        return self.labels.names(self.data_root(catalog))

    def tiles(self, ids: list, catalogs: list | None = None, captions: list | None = None) -> list[dict]:
        """Grid tiles for result rows: where each id is stored, resolved through the catalogs in one query each."""
        found = self.store.locate_many(ids, catalogs)
        self.store.prefetch([found[i] for i in sorted(found)])
        tiles = []
        for i, id_ in enumerate(ids):
            loc = found.get(i)
            tiles.append({"id": _cell(id_), "catalog": loc.catalog if loc else None,
                          "raw_id": loc.id if loc else None, "g": loc.ident[-12:] if loc else None,
                          "caption": captions[i] if captions else None})
        return tiles

    def report_columns(self, catalog: str) -> dict[str, set[str]]:
        ident = self.store.ident(catalog)
        hit = self._report_cols.get(catalog)
        if hit is not None and hit[0] == ident:
            return hit[1]
        cols = {}
        for table, view in self.store.cats.reports.get(catalog, {}).items():
            try:
                cols[table] = {r["column_name"] for r in self.store.select(f"DESCRIBE {quote_ident(view)}")}
            except Exception:  # noqa: BLE001 - a report that does not describe gives no status facet arm
                cols[table] = set()
        self._report_cols[catalog] = (ident, cols)
        return cols

    # -- pages ------------------------------------------------------------------------------------------
    def index(self, request: Request):
        rows = []
        for name in self.store.names:
            entry = {"name": name, "view": self.store.view(name)}
            try:
                st = self.stats(name)
                info = self.store.build_info(name)
                entry.update(table1=st["table1"], shards=len(info.shards), bytes=st["bytes"]["total"],
                             recipe=info.recipe or None)
            except Exception as exc:  # one catalog's broken stats must not hide the others  # noqa: BLE001
                entry["error"] = f"{type(exc).__name__}: {exc}"
            rows.append(entry)
        return self.page("index.html", catalogs=rows, warnings=[_text(w) for w in self.store.warnings],
                         out=_text(self.store.out))

    def catalog(self, request: Request):
        name = request.path_params["name"]
        try:
            st = self.stats(name)
        except NotFound as exc:
            return self.error(404, str(exc))
        except Exception as exc:  # noqa: BLE001
            return self.error(500, f"{name}: stats do not compute ({type(exc).__name__}: {exc})")
        info = self.store.build_info(name)
        view = quote_ident(self.store.view(name))
        # First images: round-robin over sources (each source in a stable pseudo-random order), not the first
        # rows, which are all one source.
        sample = [r["id"] for r in self.store.select(
            f"SELECT id FROM (SELECT id, source, row_number() OVER (PARTITION BY source ORDER BY hash(id), id) AS r "
            f"FROM {view}) ORDER BY r, source LIMIT 24")]
        reports = {k: k in self.store.cats.reports.get(name, {}) for k in REPORT_TABLES}
        names = self.label_names(name)
        charts = self._catalog_charts(name, names)
        return self.page("catalog.html", name=name, decon=_decontaminated(st), view=self.store.view(name), st=st,
                         info=info,
                         tiles=self.tiles(sample, [name] * len(sample)), reports=reports, charts=charts,
                         report_views=self.store.cats.reports.get(name, {}),
                         query=f"SELECT * FROM {self.store.view(name)} LIMIT 100")

    def _catalog_charts(self, name: str, names: dict) -> list[dict]:
        view = quote_ident(self.store.view(name))
        facets = [f for f in explore.facets_for(None) if f.key in ("source", "label", "size", "objects")]
        keyed = ", ".join(f"({f.expr}) AS {quote_ident('f_' + f.key)}" for f in facets)
        sets = ", ".join(f"({quote_ident('f_' + f.key)})" for f in facets)
        rows = self.store.select(f"SELECT *, count(*) AS n FROM (SELECT {keyed} FROM {view}) "
                                 f"GROUP BY GROUPING SETS ({sets})")
        out = []
        for r in rows:
            for f in facets:
                if r["f_" + f.key] is not None and all(r["f_" + o.key] is None for o in facets if o is not f):
                    out.append((f.key, r["f_" + f.key], r["n"]))
        return self._charts(out, names)

    @staticmethod
    def _charts(rows: list[tuple], names: dict) -> list[dict]:
        """The four distributions from (facet key, value, count) rows; images without a label (or source) are
        left out of the per-class (per-source) chart."""
        def pick(key):
            return [(k, n) for fk, k, n in rows if fk == key and k != explore.NONE]
        charts = [explore.bars("images per source", pick("source"), chart_id="chart-source"),
                  explore.bars("images per class (top 20)", pick("label"), names, chart_id="chart-class"),
                  explore.bars("original size, longer side (px)", pick("size"), order=explore.SIZE_BUCKETS,
                               chart_id="chart-size"),
                  explore.bars("objects per image", pick("objects"), order=explore.OBJECT_BUCKETS,
                               chart_id="chart-objects")]
        return [c for c in charts if c]

    def explore(self, request: Request):
        name = request.path_params["name"]
        try:
            view = quote_ident(self.store.view(name))
            page = _page_number(request.query_params.get("page"))
        except NotFound as exc:
            return self.error(404, str(exc))
        except ValueError as exc:
            return self.error(400, str(exc))
        per = request.query_params.get("per", "48")
        per = int(per) if per.isdigit() and int(per) in EXPLORE_SIZES else 48
        order = request.query_params.get("order", "mixed")
        order = order if order in ("mixed", "id") else "mixed"
        reports = self.store.cats.reports.get(name, {})
        facets = explore.facets_for(explore.status_expr(reports, self.report_columns(name)))
        chosen = explore.selected(request.query_params, facets)
        base = f"/catalog/{_u(name)}/explore"
        extra = {"per": str(per) if per != 48 else None, "order": order if order != "mixed" else None}
        names = self.label_names(name)
        try:
            w_all, p_all = explore.where(facets, chosen)
            # One grouped scan under all filters gives the charts and the counts of every facet nobody chose;
            # a chosen facet's counts need its own scan without its own filter.
            keyed = ", ".join(f"({f.expr}) AS {quote_ident('f_' + f.key)}" for f in facets)
            sets = ", ".join(f"({quote_ident('f_' + f.key)})" for f in facets)
            grouped = self.store.select(f"SELECT *, count(*) AS n FROM (SELECT {keyed} FROM {view}{w_all}) "
                                        f"GROUP BY GROUPING SETS ({sets})", p_all)
            by_facet: dict[str, list[tuple]] = {f.key: [] for f in facets}
            for r in grouped:
                for f in facets:
                    if r["f_" + f.key] is not None and all(r["f_" + o.key] is None for o in facets if o is not f):
                        by_facet[f.key].append((r["f_" + f.key], r["n"]))
            total = sum(n for _, n in by_facet["source"])
            n_pages = max(1, -(-total // per))
            page = min(page, n_pages - 1)
            sort = "hash(id), id" if order == "mixed" else "id"
            got = self.store.select(f"SELECT id, label FROM {view}{w_all} ORDER BY {sort} LIMIT ? OFFSET ?",
                                    [*p_all, per, page * per])
            ids = [r["id"] for r in got]
            facet_views = []
            for f in facets:
                if f.key in chosen:
                    w, p = explore.where(facets, chosen, skip=f.key)
                    counts = [(r["k"], r["n"]) for r in self.store.select(
                        f"SELECT ({f.expr}) AS k, count(*) AS n FROM {view}{w} GROUP BY k", p)]
                else:
                    counts = by_facet[f.key]
                counts = sorted(counts, key=lambda kn: (-kn[1], kn[0]))
                more = len(counts) > explore.MAX_VALUES
                vals = explore.ordered(counts[:explore.MAX_VALUES], f.order)
                on = chosen.get(f.key, [])
                shown = {v for v, _ in vals}
                vals += [(v, 0) for v in on if v not in shown]  # a chosen value with no rows left stays clickable
                facet_views.append({"key": f.key, "title": f.title, "more": more,
                                    "clear": explore.toggle_url(base, {k: v for k, v in chosen.items()
                                                                       if k != f.key}, extra, None, None)
                                    if on else None,
                                    "values": [{"value": v, "n": n, "on": v in on,
                                                "name": names.get(v) if f.key == "label" else None,
                                                "url": explore.toggle_url(base, chosen, extra, f.key, v)}
                                               for v, n in vals]})
            chart_rows = [(f.key, k, n) for f in facets for k, n in
                          (by_facet[f.key] if f.key in ("source", "label", "size", "objects") else [])]
        except Exception as exc:  # noqa: BLE001 - a catalog without the columns: one line, not a 500
            return self.error(422, f"{name}: cannot be explored ({type(exc).__name__}: {str(exc).splitlines()[0]})")
        charts = self._charts(chart_rows, names)
        captions = []
        for r in got:
            lab = r["label"]
            captions.append(names.get(lab, lab) if lab else None)
        sql_where = " AND ".join(f"{f.expr} IN ({', '.join(_sql_lit(v) for v in chosen[f.key])})"
                                 for f in facets if f.key in chosen and f.key != "status")
        query = f"SELECT * FROM {self.store.view(name)}" + (f" WHERE {sql_where}" if sql_where else "") + " LIMIT 100"
        return self.page("explore.html", name=name, facets=facet_views, total=total, page=page, per=per,
                         n_pages=n_pages, charts=charts, tiles=self.tiles(ids, [name] * len(ids), captions),
                         chosen=chosen, order=order, query=query,
                         order_urls={o: explore.toggle_url(base, chosen, {**extra, "order": _or_none(o)},
                                                           None, None) for o in ("mixed", "id")},
                         page_links=explore.pages(page, n_pages, lambda p: explore.toggle_url(
                             base, chosen, {**extra, "page": str(p) if p else None}, None, None)),
                         clear_all=base if chosen else None)

    def sql(self, request: Request):
        q = request.query_params.get("q", "").strip()
        try:
            per = int(request.query_params.get("per", "100")) if request.query_params.get("per", "100").isdigit() \
                else 100
            page = _page_number(request.query_params.get("page"))
        except ValueError as exc:
            return self.error(400, str(exc))
        if per not in PAGE_SIZES:
            per = 100
        ctx = {"q": q, "per": per, "page": page, "error": None, "columns": [], "rows": [], "tiles": [],
               "has_more": False, "elapsed_ms": None, "charts": [], "total": None}
        if not q:
            first = self.store.names[0] if self.store.names else None
            ctx["q"] = f"SELECT * FROM {self.store.view(first)} LIMIT 100" if first else "SELECT 1"
            return self.page("sql.html", **ctx)
        if page * per > MAX_OFFSET:
            ctx["error"] = f"page out of range: at most {MAX_OFFSET:,} rows can be skipped"
            return self.page("sql.html", status=400, **ctx)
        t0 = time.perf_counter()
        try:
            tbl, has_more = self.store.sql(q, limit=per, offset=page * per)
            names = tbl.column_names
            cols = [_pylist(col) for col in tbl.columns]  # by position: result names may repeat
            if has_more or page or request.query_params.get("charts") != "0":
                ctx["total"], charts = self._sql_result_stats(q, names)
                ctx["charts"] = charts if request.query_params.get("charts") != "0" else []
            else:
                ctx["total"] = len(cols[0]) if cols else 0
        except QueryError as exc:
            ctx["error"] = _text(exc)
            return self.page("sql.html", status=400, **ctx)
        ctx["elapsed_ms"] = (time.perf_counter() - t0) * 1000
        ctx["columns"] = names
        ctx["rows"] = [list(r) for r in zip(*cols)] if cols else []
        if "id" in names:
            cats = cols[names.index("catalog")] if "catalog" in names else None
            ctx["tiles"] = self.tiles(cols[names.index("id")], cats)
        ctx["has_more"] = has_more
        base = {"q": q, "per": per}
        ctx["prev_url"] = "/sql?" + urlencode({**base, "page": page - 1}) if page > 0 else None
        ctx["next_url"] = "/sql?" + urlencode({**base, "page": page + 1}) if has_more else None
        n_pages = max(1, -(-ctx["total"] // per)) if ctx["total"] is not None else page + 1
        ctx["n_pages"] = n_pages
        ctx["page_links"] = explore.pages(page, n_pages, lambda p: "/sql?" + urlencode({**base, "page": p}))
        return self.page("sql.html", **ctx)

    def _sql_result_stats(self, q: str, names: list[str]) -> tuple[int, list[dict]]:
        """The whole result's row count and the distributions of the columns it has (not just the page's)."""
        cols = {n for n in names if names.count(n) == 1}  # a repeated column name cannot be grouped by name
        exprs = {}
        if "source" in cols:
            exprs["source"] = quote_ident("source")
        if "label" in cols:
            exprs["label"] = quote_ident("label")
        if {"orig_width", "orig_height"} <= cols:
            exprs["size"] = explore.size_expr('"orig_width"', '"orig_height"')
        if "num_objects" in cols:
            exprs["objects"] = explore.objects_expr('"num_objects"')
        try:
            total, groups = self.store.grouped(q, exprs)
        except QueryError:  # e.g. a column of another type under a known name: no charts, the count alone
            try:
                total, groups = self.store.grouped(q, {})
            except QueryError:  # a result that cannot be scanned again (EXPLAIN): no count, no charts
                return None, []
        label_names: dict = {}
        if "label" in groups:
            for cat in self.store.names:
                label_names.update(self.label_names(cat))
        rows = [(key, v, n) for key, vals in groups.items() for v, n in vals if v is not None]
        return total, self._charts(rows, label_names)

    def image(self, request: Request):
        catalog, id_ = request.path_params["catalog"], _id_of(request)
        if id_ is None:
            return self.error(400, "which image? pass ?id=...")
        try:
            row = self.store.row(catalog, id_)
        except NotFound as exc:
            return self.error(404, str(exc))
        view = self.store.view(catalog)
        meta, meta_obj = None, None
        if row.get("meta"):
            try:
                meta_obj = json.loads(row["meta"])
                meta = json.dumps(meta_obj, indent=1, sort_keys=True)
            except (TypeError, ValueError):
                meta = row["meta"]
        timeline = None
        if row.get("video_uid") is not None:
            frames = self.store.select(
                f"SELECT id, frame_time_s, frame_index FROM {quote_ident(view)} WHERE video_uid = ? "
                "ORDER BY frame_time_s, id LIMIT 2000", [row["video_uid"]])
            timeline = _timeline(frames, row["id"])
        related = self._related(catalog, row["id"])
        root = self.data_root(catalog)
        label_name = self.labels.names(root).get(row.get("label")) if row.get("label") else None
        boxes, box_file = self.labels.boxes(root, row, meta_obj if isinstance(meta_obj, dict) else None)
        overlay = _overlay(row, boxes) if boxes else None
        return self.page("image.html", catalog=catalog, row=row, meta=meta, timeline=timeline, related=related,
                         bad=self._check_location(catalog, row), label_name=label_name, overlay=overlay,
                         box_file=box_file, encoders=self.similar.specs,
                         g=self.store.ident(catalog)[-12:])

    def similar_page(self, request: Request):
        catalog, id_ = request.path_params["catalog"], _id_of(request)
        spec = request.query_params.get("encoder") or (self.similar.specs[0] if self.similar.specs else None)
        if not self.similar.specs:
            return self.error(404, "no encoder: start builders serve with --encoder SPEC "
                                   "(e.g. timm:vit_small_patch16_224)")
        if spec not in self.similar.specs:
            return self.error(400, f"encoder {spec!r} was not given at start-up; this server has: "
                                   f"{', '.join(self.similar.specs)}")
        if id_ is None:
            return self.error(400, "which image? pass ?id=...")
        try:
            row = self.store.row(catalog, id_)
            ident = self.store.ident(catalog)
        except NotFound as exc:
            return self.error(404, str(exc))
        state = self.similar.state(catalog, ident, self.store.build_dir(catalog), spec)
        tiles = []
        if state["ready"]:
            found = self.similar.neighbours(catalog, ident, spec, row["id"])
            tiles = self.tiles([i for i, _ in found], [catalog] * len(found), [f"cos {s:.3f}" for _, s in found])
        return self.page("similar.html", catalog=catalog, row=row, spec=spec, specs=self.similar.specs, state=state,
                         tiles=tiles, g=ident[-12:], status=200)

    def _check_location(self, catalog: str, row: dict) -> str | None:
        try:
            self.store.shard_path(catalog, row.get("shard"))
        except BadRow as exc:
            return str(exc)
        return None

    def _related(self, catalog: str, id_: str) -> dict:
        """Rows of this build's duplicate / leakage reports that name this image."""
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        out = {}
        d = self.store.build_dir(catalog)
        for name, cols in (("duplicates", ("duplicate_of",)), ("near_duplicates", ("id", "other_id")),
                           ("leakage", ("id",))):
            path = d / f"{name}.parquet"
            if not path.is_file():
                continue
            try:
                tbl = pq.read_table(path)
                mask = None
                for c in cols:
                    m = pc.equal(tbl.column(c), id_)
                    mask = m if mask is None else pc.or_(mask, m)
                rows = tbl.filter(mask).slice(0, 50).to_pylist()
            except Exception as exc:  # noqa: BLE001
                rows = [{"error": f"{path.name} does not read ({type(exc).__name__})"}]
                log.warning("%s: %s", path, exc)
            if rows:
                out[name] = rows
        return out

    def pairs(self, request: Request):
        name = request.path_params["name"]
        kind = request.query_params.get("kind", "duplicates")
        try:
            page = _page_number(request.query_params.get("page"))
        except ValueError as exc:
            return self.error(400, str(exc))
        per = 50
        try:
            self.store.view(name)
            rows, total = self.store.report_table(name, kind, limit=per, offset=min(page * per, MAX_OFFSET))
        except NotFound:
            return self.error(404, f"{name}: no report {kind!r} (duplicates, near_duplicates, leakage, rejects)")
        except BadRow as exc:
            return self.error(422, str(exc))
        need = {"duplicates": ("id", "duplicate_of"), "near_duplicates": ("id", "other_id"),
                "leakage": ("id",), "rejects": ("id",)}[kind]
        pairs = []
        if rows:
            missing = [c for c in need if c not in rows[0]]
            if missing:
                path = self.store.build_dir(name) / f"{kind}.parquet"
                return self.error(422, f"{_text(path)}: has no column {', '.join(missing)} (columns: "
                                       f"{', '.join(rows[0])}); it was not written by builders build: rebuild")
            if kind == "duplicates":
                left = [r["duplicate_of"] for r in rows]
                right = [r["id"] for r in rows]
            elif kind == "near_duplicates":
                left, right = [r["id"] for r in rows], [r["other_id"] for r in rows]
            else:
                left, right = [r["id"] for r in rows], None
            lt = self.tiles(left, [name] * len(left))
            if kind == "leakage":  # the evaluation file, by its path only (never read)
                rt = [{"id": _cell(f"{r.get('eval_set') or ''}: {r.get('eval_path') or ''}"), "catalog": None}
                      for r in rows]
            else:
                rt = self.tiles(right, [name] * len(right)) if right is not None else [None] * len(rows)
            pairs = [{"row": r, "left": a, "right": b} for r, a, b in zip(rows, lt, rt)]
        nav = {"prev": page - 1 if page > 0 else None, "next": page + 1 if (page + 1) * per < total else None}
        n_pages = max(1, -(-total // per))
        links = explore.pages(min(page, n_pages - 1), n_pages, lambda p: f"/catalog/{_u(name)}/pairs?" +
                              urlencode({"kind": kind, "page": p}))
        return self.page("pairs.html", name=name, kind=kind, pairs=pairs, total=total, page=page, per=per, nav=nav,
                         n_pages=n_pages, page_links=links,
                         view=self.store.cats.reports.get(name, {}).get(kind))

    def results_page(self, request: Request):
        if self.results is None:
            return self.error(404, "no results folder: start builders serve with --results DIR")
        data = res.load(self.results)
        self._result_files = data["files"]
        return self.page("results.html", data=data, root=str(self.results))

    def result_file(self, request: Request):
        if self.results is None:
            return self.error(404, "no results folder")
        if self._result_files is None:
            self._result_files = res.pictures(self.results)
        n = request.path_params["n"]
        if not 0 <= n < len(self._result_files):
            return self.error(404, f"no result picture #{n}")
        path = self._result_files[n]
        try:
            data = path.read_bytes()
        except OSError as exc:
            return self.error(404, f"{path.name}: {exc.strerror}")
        return Response(data, media_type="image/png", headers=SECURITY_HEADERS)

    def favicon_ico(self, request: Request):
        return Response(self.favicon, media_type="image/x-icon",
                        headers={**SECURITY_HEADERS, "Cache-Control": "public, max-age=86400"})

    # -- bytes ------------------------------------------------------------------------------------------
    def _located(self, request: Request):
        id_ = _id_of(request)
        if id_ is None:
            raise NotFound("which image? pass ?id=...")
        return self.store.locate(request.path_params["catalog"], id_)

    def full(self, request: Request):
        try:
            loc = self._located(request)
            if _not_modified(request, loc):
                return Response(status_code=304, headers={**SECURITY_HEADERS, **_cache_headers(loc, request)})
            data = self.store.image_bytes(loc)
        except NotFound as exc:
            return PlainTextResponse(_text(exc), status_code=404, headers=SECURITY_HEADERS)
        except BadRow as exc:
            return PlainTextResponse(_text(exc), status_code=422, headers=SECURITY_HEADERS)
        return Response(data, media_type="image/jpeg", headers={**SECURITY_HEADERS, **_cache_headers(loc, request)})

    async def thumb(self, request: Request):
        id_ = _id_of(request)
        hit = self.store.cached_thumbnail(request.path_params["catalog"], id_) if id_ is not None else None
        if hit is not None:  # answered on the event loop: no thread hop for a cached thumbnail
            return Response(hit[1], media_type="image/jpeg",
                            headers={**SECURITY_HEADERS, **_cache_headers(hit[0], request)})
        return await run_in_threadpool(self._thumb, request)

    def _thumb(self, request: Request):
        loc = None
        try:
            loc = self._located(request)
            if _not_modified(request, loc):
                return Response(status_code=304, headers={**SECURITY_HEADERS, **_cache_headers(loc, request)})
            data = self.store.thumbnail(loc)
        except NotFound as exc:
            return PlainTextResponse(_text(exc), status_code=404, headers=SECURITY_HEADERS)
        except TooLarge as exc:
            return PlainTextResponse(f"{_text(loc.id)}: {exc}", status_code=422, headers=SECURITY_HEADERS)
        except BadRow as exc:
            return PlainTextResponse(_text(exc), status_code=422, headers=SECURITY_HEADERS)
        except Exception as exc:  # bytes that do not decode: the tile shows as broken, the server goes on  # noqa: BLE001
            return PlainTextResponse(f"{_text(loc.id if loc else '?')}: not a decodable image ({type(exc).__name__})",
                                     status_code=422, headers=SECURITY_HEADERS)
        return Response(data, media_type="image/jpeg", headers={**SECURITY_HEADERS, **_cache_headers(loc, request)})


def _decontaminated(st: dict) -> dict | None:
    """Images removed per source because they equal an evaluation image; None when the build did not remove
    them (built without --decontaminate)."""
    leak = st.get("leakage") or {}
    if not leak.get("decontaminated"):
        return None
    out: dict[str, int] = {}
    for e in (leak.get("eval_sets") or {}).values():
        for src, n in ((e or {}).get("by_source") or {}).items():
            if isinstance(n, int):
                out[src] = out.get(src, 0) + n
    return out


def _or_none(order: str) -> str | None:
    return None if order == "mixed" else order


def _sql_lit(value: str) -> str:
    try:
        return quote_literal(value)
    except ValueError:
        return "NULL"


def _id_of(request: Request) -> str | None:
    """The image id of a request: `?id=` (how the pages link, every id round-trips), else the rest of the path
    (`/image/demo/imagenet/train/x`, for links typed by hand)."""
    if "id" in request.query_params:
        return request.query_params["id"]
    return request.path_params.get("id")


def _etag(loc) -> str | None:
    return f'"{loc.sha256}"' if isinstance(loc.sha256, str) and re.fullmatch(r"[0-9a-f]{64}", loc.sha256) else None


def _not_modified(request: Request, loc) -> bool:
    tag = _etag(loc)
    return tag is not None and tag in {t.strip() for t in request.headers.get("if-none-match", "").split(",")}


def _cache_headers(loc, request: Request | None = None) -> dict:
    """ETag: the row's sha256 (of the stored bytes). Cached for an hour only under a URL that names the build
    generation the bytes came from (`&g=`, as the pages link); otherwise revalidated on every use, so a
    rebuild swapped in under the same URL is never shown from a stale cache."""
    fresh = request is not None and request.query_params.get("g") == loc.ident[-12:]
    h = {"Cache-Control": "private, max-age=3600" if fresh else "private, no-cache"}
    tag = _etag(loc)
    if tag:
        h["ETag"] = tag
    return h


def _overlay(row: dict, boxes: list) -> dict:
    """SVG coordinates of the boxes (annotation pixels of the original image) over the stored image."""
    w, h = row.get("width") or 0, row.get("height") or 0
    ow, oh = row.get("orig_width") or w, row.get("orig_height") or h
    sx, sy = (w / ow if ow else 1.0), (h / oh if oh else 1.0)
    palette = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45")
    cats = sorted({b[0] for b in boxes})
    colour = {c: palette[i % len(palette)] for i, c in enumerate(cats)}
    rects = [{"x": x * sx, "y": y * sy, "w": bw * sx, "h": bh * sy, "name": c, "colour": colour[c]}
             for c, x, y, bw, bh in boxes]
    return {"w": w, "h": h, "rects": rects, "legend": [{"name": c, "colour": colour[c],
                                                         "n": sum(1 for b in boxes if b[0] == c)} for c in cats]}


def _favicon() -> bytes:
    from PIL import Image, ImageDraw

    im = Image.new("RGBA", (32, 32), (32, 48, 63, 255))
    d = ImageDraw.Draw(im)
    for i, (x, y) in enumerate(((4, 4), (18, 4), (4, 18), (18, 18))):
        d.rectangle((x, y, x + 9, y + 9), fill=((232, 238, 243, 255) if i != 3 else (217, 72, 15, 255)))
    buf = io.BytesIO()
    im.save(buf, "ICO", sizes=[(16, 16), (32, 32)])
    return buf.getvalue()


def _timeline(frames: list[dict], current: str) -> dict:
    """SVG coordinates of a video's kept frames along its time axis."""
    times = [f["frame_time_s"] or 0.0 for f in frames]
    t_max = max(times) if times else 0.0
    width, pad = 1000, 20
    span = max(t_max, 1e-9)
    ticks = []
    for f, t in zip(frames, times):
        ticks.append({"id": f["id"], "t": t, "index": f["frame_index"], "current": f["id"] == current,
                      "x": pad + (width - 2 * pad) * (t / span if t_max > 0 else 0.5)})
    labels = [{"x": pad + (width - 2 * pad) * k / 4, "text": f"{t_max * k / 4:.3f} s"} for k in range(5)]
    return {"frames": ticks, "width": width, "labels": labels, "t_max": t_max}


class HostCheck:
    """Refuses (400) a request whose Host header names another host: a page elsewhere that rebinds its DNS
    name to 127.0.0.1 cannot read the catalogs through the visitor's browser. Handles `[::1]:port`."""

    def __init__(self, app, allowed_hosts: list[str]):
        self.app = app
        self.allowed = {h.lower() for h in allowed_hosts}

    @staticmethod
    def host_of(header: str) -> str:
        header = header.strip().lower()
        if header.startswith("["):
            return header[:header.find("]") + 1] if "]" in header else header
        return header.rsplit(":", 1)[0] if header.count(":") == 1 else header

    async def __call__(self, scope, receive, send):
        if scope["type"] in ("http", "websocket"):
            raw = dict(scope.get("headers") or []).get(b"host", b"").decode("latin-1")
            if self.host_of(raw) not in self.allowed:
                await PlainTextResponse("Invalid host header", status_code=400)(scope, receive, send)
                return
        await self.app(scope, receive, send)


class SiteGuard:
    """Refuses (403) what another site asks of the server through the visitor's browser: a request whose
    `Sec-Fetch-Site` is `cross-site` or `same-site` (another port or subdomain), or whose `Origin` is not
    this server's, unless it is a top-level navigation (the user followed a link: the page is shown, and
    its own sub-requests are same-origin). Adds `Cross-Origin-Resource-Policy: same-origin` to every
    response (static files included), and looks at --out again before every request but static ones."""

    def __init__(self, app, store: Store):
        self.app = app
        self.store = store

    @staticmethod
    def refusal(headers: dict[bytes, bytes]) -> str | None:
        site = headers.get(b"sec-fetch-site", b"").decode("latin-1").lower()
        navigate = headers.get(b"sec-fetch-mode", b"").decode("latin-1").lower() == "navigate" and \
            headers.get(b"sec-fetch-dest", b"document").decode("latin-1").lower() == "document"
        if navigate:
            return None
        if site in ("cross-site", "same-site"):
            return f"refused: a {site} request (only this server's own pages may ask for this)"
        origin = headers.get(b"origin")
        if origin is not None:
            host = headers.get(b"host", b"").decode("latin-1").lower()
            o = origin.decode("latin-1").lower()
            if o == "null" or re.sub(r"^https?://", "", o).rstrip("/") != host:
                return "refused: a request from another origin"
        return None

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        why = self.refusal(dict(scope.get("headers") or []))
        if why is not None:
            await PlainTextResponse(why, status_code=403, headers=SECURITY_HEADERS)(scope, receive, send)
            return
        if not scope.get("path", "").startswith("/static/"):
            self.store.refresh()

        async def send_corp(message):
            if message["type"] == "http.response.start":
                hdrs = list(message.get("headers") or [])
                if not any(k.lower() == b"cross-origin-resource-policy" for k, _ in hdrs):
                    hdrs.append((b"cross-origin-resource-policy", b"same-origin"))
                message = {**message, "headers": hdrs}
            await send(message)
        await self.app(scope, receive, send_corp)


def create_app(out: Path, results: Path | None = None, *, allowed_hosts: list[str] | None = None,
               thumb_cache_mb: float = 64, on_warning=None, encoders: list[str] | None = None) -> Starlette:
    app_ = App(out, results, thumb_cache_mb=thumb_cache_mb, on_warning=on_warning, encoders=encoders)
    routes = [
        Route("/", app_.index),
        Route("/favicon.ico", app_.favicon_ico),
        Route("/catalog/{name}", app_.catalog),
        Route("/catalog/{name}/explore", app_.explore),
        Route("/catalog/{name}/pairs", app_.pairs),
        Route("/sql", app_.sql),
        Route("/image/{catalog}", app_.image),
        Route("/image/{catalog}/{id:path}", app_.image),
        Route("/similar/{catalog}", app_.similar_page),
        Route("/img/{catalog}", app_.full),
        Route("/img/{catalog}/{id:path}", app_.full),
        Route("/thumb/{catalog}", app_.thumb),
        Route("/thumb/{catalog}/{id:path}", app_.thumb),
        Route("/results", app_.results_page),
        Route("/results/file/{n:int}", app_.result_file),
        Mount("/static", StaticFiles(directory=HERE / "static"), name="static"),
    ]
    middleware = [Middleware(HostCheck, allowed_hosts=allowed_hosts)] if allowed_hosts else []
    middleware.append(Middleware(SiteGuard, store=app_.store))
    star = Starlette(routes=routes, middleware=middleware)
    star.state.app = app_
    return star
