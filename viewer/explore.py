"""The explorer: facets and filters over one catalog without writing SQL, and distributions as charts.

A facet is an SQL expression over the catalog's view (ours, never the request's): source, split, label,
original size (longer side, in buckets), objects per image (in buckets) and duplicate/leakage status (from
the build's report views). A request selects values per facet (`?source=coco&label=n01440764`); values of
one facet are ORed, facets are ANDed, and every value reaches SQL bound as a parameter. Each facet's counts
are computed under the other facets' filters (so they say what a click would give), the charts under all.
Charts are plain SVG bars drawn by the template (the pages allow no script).
"""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import urlencode

from builders.query import quote_ident

SIZE_BUCKETS = ("< 256", "256–511", "512–1023", "1024–2047", "≥ 2048", "not recorded")
OBJECT_BUCKETS = ("0", "1", "2–4", "5–9", "10–19", "20+", "not recorded")
STATUS_ORDER = ("evaluation overlap", "kept; duplicates removed", "near-duplicate pair", "clean")
NONE = "(none)"
MAX_VALUES = 60  # values listed per facet (the most frequent)
MAX_SELECTED = 200  # values selected per facet in one request


def size_expr(w: str = "orig_width", h: str = "orig_height") -> str:
    side = f"greatest({w}, {h})"
    return (f"CASE WHEN {side} IS NULL THEN 'not recorded' WHEN {side} < 256 THEN '< 256' "
            f"WHEN {side} < 512 THEN '256–511' WHEN {side} < 1024 THEN '512–1023' "
            f"WHEN {side} < 2048 THEN '1024–2047' ELSE '≥ 2048' END")


def objects_expr(col: str = "num_objects") -> str:
    return (f"CASE WHEN {col} IS NULL THEN 'not recorded' WHEN {col} <= 0 THEN '0' WHEN {col} = 1 THEN '1' "
            f"WHEN {col} < 5 THEN '2–4' WHEN {col} < 10 THEN '5–9' WHEN {col} < 20 THEN '10–19' ELSE '20+' END")


@dataclass(frozen=True)
class Facet:
    key: str  # the query parameter
    title: str
    expr: str  # SQL over the base relation, VARCHAR
    order: tuple[str, ...] | None = None  # fixed bucket order, else by count


def facets_for(status_expr: str | None) -> list[Facet]:
    out = [Facet("source", "source", f"coalesce(source, '{NONE}')"),
           Facet("split", "split", f"coalesce(source_split, '{NONE}')"),
           Facet("label", "label", f"coalesce(label, '{NONE}')"),
           Facet("size", "original size (longer side, px)", size_expr(), SIZE_BUCKETS),
           Facet("objects", "objects per image", objects_expr(), OBJECT_BUCKETS)]
    if status_expr:
        out.append(Facet("status", "duplicate / leakage status", status_expr, STATUS_ORDER))
    return out


def status_expr(reports: dict[str, str], columns: dict[str, set[str]]) -> str | None:
    """CASE over the build's report views (only those that have the columns needed): the first that names
    the row wins, in STATUS_ORDER."""
    arms = []
    if "id" in columns.get("leakage", set()):
        arms.append(f"WHEN id IN (SELECT id FROM {quote_ident(reports['leakage'])}) THEN 'evaluation overlap'")
    if "duplicate_of" in columns.get("duplicates", set()):
        arms.append(f"WHEN id IN (SELECT duplicate_of FROM {quote_ident(reports['duplicates'])}) "
                    "THEN 'kept; duplicates removed'")
    if {"id", "other_id"} <= columns.get("near_duplicates", set()):
        near = quote_ident(reports["near_duplicates"])
        arms.append(f"WHEN id IN (SELECT id FROM {near} UNION ALL SELECT other_id FROM {near}) "
                    "THEN 'near-duplicate pair'")
    if not arms:
        return None
    return "CASE " + " ".join(arms) + " ELSE 'clean' END"


def selected(params, facets: list[Facet]) -> dict[str, list[str]]:
    """facet key -> chosen values, from a Starlette QueryParams (repeated keys)."""
    out = {}
    for f in facets:
        vals = [v for v in params.getlist(f.key) if isinstance(v, str)][:MAX_SELECTED]
        if vals:
            out[f.key] = list(dict.fromkeys(vals))
    return out


def where(facets: list[Facet], chosen: dict[str, list[str]], skip: str | None = None) -> tuple[str, list]:
    parts, params = [], []
    for f in facets:
        if f.key == skip or f.key not in chosen:
            continue
        parts.append(f"({f.expr}) IN (SELECT unnest(?::VARCHAR[]))")
        params.append(chosen[f.key])
    return (" WHERE " + " AND ".join(parts)) if parts else "", params


def toggle_url(base: str, chosen: dict[str, list[str]], extra: dict, key: str | None, value: str | None,
               only: bool = False) -> str:
    """The explorer URL with `value` of facet `key` switched on or off (page back to 1)."""
    nxt = {k: list(v) for k, v in chosen.items()}
    if key is not None:
        cur = nxt.setdefault(key, [])
        if only:
            nxt[key] = [value]
        elif value in cur:
            cur.remove(value)
        else:
            cur.append(value)
        if not nxt[key]:
            del nxt[key]
    pairs = [(k, v) for k, vs in nxt.items() for v in vs] + [(k, v) for k, v in extra.items() if v is not None]
    return base + ("?" + urlencode(pairs) if pairs else "")


def ordered(rows: list[tuple], order: tuple[str, ...] | None) -> list[tuple]:
    if order is None:
        return rows
    rank = {k: i for i, k in enumerate(order)}
    return sorted(rows, key=lambda r: (rank.get(r[0], len(rank)), str(r[0])))


def bars(title: str, rows: list[tuple], names: dict | None = None, order: tuple[str, ...] | None = None,
         max_bars: int = 20, chart_id: str = "") -> dict | None:
    """An SVG horizontal bar chart's coordinates: one bar per (key, count), longest first unless `order`."""
    rows = [(NONE if k is None else str(k), int(n)) for k, n in rows if n]
    if not rows:
        return None
    rows = ordered(rows, order) if order else sorted(rows, key=lambda r: (-r[1], r[0]))
    rest = rows[max_bars:]
    rows = rows[:max_bars]
    top = max(n for _, n in rows)
    label_w, bar_w, row_h = 330, 340, 20
    out = []
    for i, (k, n) in enumerate(rows):
        name = (names or {}).get(k)
        text = f"{k} · {name}" if name else k
        out.append({"y": i * row_h, "w": max(1.0, bar_w * n / top), "n": n, "key": k,
                    "text": text if len(text) <= 40 else text[:39] + "…", "title": f"{text}: {n:,}"})
    return {"title": title, "bars": out, "label_w": label_w, "bar_w": bar_w, "row_h": row_h,
            "h": len(out) * row_h + 4, "w": label_w + bar_w + 80, "rest": len(rest),
            "rest_n": sum(n for _, n in rest), "total": sum(n for _, n in rows) + sum(n for _, n in rest),
            "id": chart_id}


def pages(page: int, n_pages: int, url_of) -> list[dict]:
    """Page links: the first, the last and two either side of the current one; None marks a gap."""
    want = sorted({0, n_pages - 1, *range(max(0, page - 2), min(n_pages, page + 3))})
    out, last = [], -1
    for p in want:
        if p < 0:
            continue
        if p > last + 1:
            out.append(None)
        out.append({"n": p + 1, "url": url_of(p), "current": p == page})
        last = p
    return out
