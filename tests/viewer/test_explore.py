"""`builders serve` as an explorer (issue 25): facets and filters without SQL, charts for a catalog and for an SQL
result, class names from ImageNet's synset mapping file, COCO boxes, first images across sources, report tables
as SQL views (page and `builders query`), the small fixes, and "images like this one" with a real encoder.
Pages over HTTP (Starlette's test client); the chromium tests with screenshots are in test_serve_browser.py."""

from __future__ import annotations

import html
import json
import re
import shutil
import time
from urllib.parse import quote

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from starlette.testclient import TestClient

from tests.helpers import run_cli
from tests.helpers.serve_data import SYNSETS, make_serve_root, write_catalog
from viewer.app import create_app


@pytest.fixture(scope="module")
def named(named_build):
    return named_build


@pytest.fixture(scope="module")
def client(named):
    return TestClient(create_app(named.parent))


def _facet(page: str, key: str) -> dict[str, int]:
    sec = re.search(rf'<section class="facet" id="facet-{key}">(.*?)</section>', page, re.S).group(1)
    return {html.unescape(v): int(n.replace(",", "")) for v, n in
            re.findall(r'data-value="([^"]*)".*?<span class="n">([0-9,]+)</span>', sec, re.S)}


def _total(page: str) -> int:
    return int(re.search(r'<b id="total">([0-9,]+)</b>', page).group(1).replace(",", ""))


def test_facets_filter_and_count_like_sql(client, named):
    con = duckdb.connect()
    cat = f"read_parquet('{named / 'catalog.parquet'}')"

    def count(where: str = "TRUE") -> int:
        return con.execute(f"SELECT count(*) FROM {cat} WHERE {where}").fetchone()[0]
    page = client.get("/catalog/demo/explore").text
    assert _total(page) == count() == 360
    assert _facet(page, "source") == {"imagenet": count("source = 'imagenet'"), "coco": count("source = 'coco'")}
    assert sum(_facet(page, "objects").values()) == 360 and _facet(page, "objects")["not recorded"] == \
        count("num_objects IS NULL")
    assert 'class="name">tench, Tinca tinca</span>' in page  # the label facet names its classes

    coco = client.get("/catalog/demo/explore", params={"source": "coco"}).text
    assert _total(coco) == count("source = 'coco'")
    assert _facet(coco, "source")["imagenet"] == count("source = 'imagenet'")  # a facet ignores its own filter
    assert _facet(coco, "split") == {s: count(f"source = 'coco' AND source_split = '{s}'")
                                     for s in ("train2017", "unlabeled2017")}
    five = client.get("/catalog/demo/explore", params=[("source", "coco"), ("objects", "5–9"), ("per", "24")]).text
    n = count("source = 'coco' AND num_objects BETWEEN 5 AND 9")
    assert 0 < _total(five) == n and f"page 1 of {-(-n // 24)}" in five
    assert len(re.findall(r'<a class="tile"', five)) == min(24, n)
    two = client.get("/catalog/demo/explore", params=[("label", "n01440764"), ("label", "n04254680")]).text
    assert _total(two) == count("label IN ('n01440764', 'n04254680')")
    assert two.count("tench, Tinca tinca") >= 2  # facet and tile captions
    size = client.get("/catalog/demo/explore", params={"size": "512–1023"}).text
    assert _total(size) == count("greatest(orig_width, orig_height) BETWEEN 512 AND 1023")
    status = _facet(page, "status")
    assert status == {"clean": 360}
    last = client.get("/catalog/demo/explore", params={"page": "999"}).text  # past the end: the last page
    assert "page 8 of 8" in last and len(re.findall(r'<a class="tile"', last)) == 360 - 7 * 48
    links = re.findall(r'<nav class="pages" id="pages">(.*?)</nav>', page, re.S)[0]
    assert [html.unescape(x) for x in re.findall(r">(\d+|…)<", links)] == ["1", "2", "3", "…", "8"]


def test_status_facet_and_report_views(demo_build, tmp_path):
    """The duplicate/leakage status facet and the report tables as views, on the page and in builders query."""
    root = make_serve_root(demo_build, tmp_path)  # `hostile` has a near-duplicates report of 4 pairs
    c = TestClient(create_app(root))
    page = c.get("/catalog/hostile/explore").text
    assert _facet(page, "status") == {"near-duplicate pair": 8, "clean": 352}
    near = c.get("/catalog/hostile/explore", params={"status": "near-duplicate pair"}).text
    assert _total(near) == 8
    sql = c.get("/sql", params={"q": "SELECT count(*) AS n, sum(distance) AS d FROM hostile__near_duplicates"}).text
    assert "<td>4</td><td>6</td>" in sql
    assert "hostile__near_duplicates" in c.get("/catalog/hostile").text
    proc = run_cli("query", "--out", str(root), "-f", "json",
                   "SELECT n.id, c.source FROM hostile__near_duplicates n JOIN hostile c USING (id) ORDER BY n.id")
    got = json.loads(proc.stdout)
    assert len(got) == 4 and {r["source"] for r in got} == {"coco"}  # the catalog row's own source
    proc = run_cli("query", "--out", str(root), "-f", "json", "SELECT count(*) AS n FROM demo__rejects")
    assert json.loads(proc.stdout) == [{"n": 0}]
    proc = run_cli("query", "--out", str(root), "-f", "csv",
                   f"SELECT * FROM read_text('{root / 'demo' / 'build.json'}')", check=False)
    assert proc.returncode != 0  # the build's other files stay out of reach


def test_catalog_page_charts_first_images_and_small_fixes(client, named):
    page = client.get("/catalog/demo").text
    for cid in ("chart-source", "chart-class", "chart-size", "chart-objects"):
        assert f'id="{cid}"' in page, cid
    src = re.search(r'id="chart-source">(.*?)</figure>', page, re.S).group(1)
    assert "<title>imagenet: 200</title>" in src and "<title>coco: 160</title>" in src
    assert "n02085620 · Chihuahua" in page
    tiles = re.findall(r'<a class="tile" href="/image/demo\?id=([^"]+)"', page)
    sources = [t.split("%2F")[0] for t in tiles]
    assert len(tiles) == 24 and sources.count("imagenet") == 12 and sources.count("coco") == 12
    sources_table = re.search(r'<table class="data" id="sources">(.*?)</table>', page, re.S).group(1)
    assert sources_table.count('<td class="num">off</td>') == 2  # not decontaminated: said so, not blank
    ico = client.get("/favicon.ico")
    assert ico.status_code == 200 and ico.headers["content-type"] == "image/x-icon" and ico.content[:4] == \
        b"\x00\x00\x01\x00"


def test_sql_result_charts_and_totals(client):
    r = client.get("/sql", params={"q": "SELECT id, source, label, orig_width, orig_height, num_objects FROM demo "
                                        "WHERE source = 'coco' OR label = 'n02085620'", "per": "25"})
    assert r.status_code == 200
    assert 'of <b id="sql-total">180</b>' in r.text and "page 1 of 8" in r.text
    src = re.search(r'id="chart-source">(.*?)</figure>', r.text, re.S).group(1)
    assert "<title>coco: 160</title>" in src and "<title>imagenet: 20</title>" in src  # all rows, not the page
    assert 'id="chart-objects"' in r.text and 'id="chart-size"' in r.text


def test_image_page_names_boxes_and_frame_times(client, named, demo_build, tmp_path):
    rows = {r["id"]: r for r in pq.read_table(named / "catalog.parquet").to_pylist()}
    page = client.get("/image/demo", params={"id": "imagenet/train/n02085620_1"}).text
    assert '<b id="label-name">Chihuahua</b>' in page
    coco_id = "coco/train2017/000000000479"
    ann = json.loads((named.parent.parent / "data/sample/coco/annotations/instances_train2017.json").read_text())
    names = {c["id"]: c["name"] for c in ann["categories"]}
    boxes = [a for a in ann["annotations"] if a["image_id"] == 479]
    page = client.get("/image/demo", params={"id": coco_id}).text
    rects = re.findall(r'<rect x="([\d.]+)" y="([\d.]+)" width="([\d.]+)" height="([\d.]+)" stroke', page)
    row = rows[coco_id]
    sx = row["width"] / row["orig_width"]
    assert len(rects) == len(boxes) > 0
    want = sorted((round(a["bbox"][0] * sx, 1), names[a["category_id"]]) for a in boxes)
    got = sorted((float(x), n) for (x, *_), n in zip(rects, re.findall(r'class="boxlabel">([^<]+)<', page)))
    assert got == want
    assert 'id="show-boxes"' in page and f"boxes ({len(boxes)})" in page
    assert client.get("/image/demo", params={"id": "coco/unlabeled2017/000000002935"}).text.count("<rect") == 0

    # frames 0.025 s apart: captions to the millisecond
    out = tmp_path / "cats"
    build = out / "video"
    shutil.copytree(demo_build, build)
    tbl = pq.read_table(build / "catalog.parquet").sort_by("id")
    n = tbl.num_rows
    for name, values, typ in (("video_uid", ["v"] * 4 + [None] * (n - 4), pa.string()),
                              ("frame_time_s", [0.025 * i for i in range(4)] + [None] * (n - 4), pa.float64()),
                              ("frame_index", list(range(4)) + [None] * (n - 4), pa.int64())):
        tbl = tbl.set_column(tbl.schema.get_field_index(name), name, pa.array(values, typ))
    write_catalog(build, tbl)
    c = TestClient(create_app(out))
    page = c.get("/image/video", params={"id": tbl.column("id")[1].as_py()}).text
    assert all(f"<span>{t} s</span>" in page for t in ("0.000", "0.025", "0.050", "0.075"))


def test_pairs_pages_show_one_placeholder_per_reject(demo_build, tmp_path):
    out = tmp_path / "cats"
    build = out / "demo"
    shutil.copytree(demo_build, build)
    pq.write_table(pa.table({"id": ["imagenet/train/gone_1", "coco/train2017/broken"], "source": ["imagenet", "coco"],
                             "source_path": ["a.JPEG", "b.jpg"], "reason": ["not an image", "truncated image"],
                             "detail": [None, "x"]}), build / "rejects.parquet")
    page = TestClient(create_app(out)).get("/catalog/demo/pairs", params={"kind": "rejects"}).text
    assert page.count('class="pair"') == 2 and page.count('class="tile missing"') == 2


def test_images_like_this_one(demo_build, tmp_path):
    """Similarity with a real encoder from the evals' registry: features computed once, cached next to the
    catalog, reused by a new server; an exact copy of an image is its nearest neighbour (cosine 1)."""
    out = tmp_path / "cats"
    build = out / "small"
    shutil.copytree(demo_build, build)
    tbl = pq.read_table(build / "catalog.parquet").sort_by("id")
    tbl = pa.concat_tables([tbl.slice(0, 20), tbl.slice(tbl.num_rows - 20, 20)])  # 20 coco, 20 imagenet
    ids = tbl.column("id").to_pylist()
    copy = tbl.slice(25, 1).set_column(0, "id", pa.array(["copy-of-25"], pa.string()))
    write_catalog(build, pa.concat_tables([tbl, copy]))
    spec = "timm:vit_tiny_patch16_224"
    c = TestClient(create_app(out, encoders=[spec]))
    url = f"/similar/small?id={quote(ids[25], safe='')}"
    deadline = time.time() + 600
    page = c.get(url).text
    assert 'http-equiv="refresh"' in page and "computing features" in page
    while "computing features" in page and time.time() < deadline:
        time.sleep(1)
        page = c.get(url).text
    assert 'id="similar-status"' in page, page[-2000:]
    got = re.findall(r'<a class="tile" href="/image/small\?id=([^"]+)"[^>]*>.*?<span class="sub">cos ([\d.]+)</span>',
                     page, re.S)
    assert len(got) == 24 and got[0][0] == "copy-of-25" and float(got[0][1]) > 0.999
    assert quote(ids[25], safe="") not in [g[0] for g in got]  # the image itself is left out
    assert [float(s) for _, s in got] == sorted((float(s) for _, s in got), reverse=True)
    cached = list((build / ".cache" / "serve-embeddings").glob("*.npz"))
    assert len(cached) == 1
    again = TestClient(create_app(out, encoders=[spec])).get(url).text  # a new server: from the cache at once
    assert 'id="similar-status"' in again
    assert TestClient(create_app(out)).get(url).status_code == 404  # no --encoder: said so
    assert c.get(url + "&encoder=timm:other").status_code == 400  # only encoders given at start-up


def test_any_facet_combination_answers(client):
    """Every explorer page answers 200 for any combination of facet values, including unknown ones."""
    for params in ([("source", "nope")], [("label", "(none)"), ("source", "coco")], [("status", "clean")],
                   [("objects", "not recorded"), ("size", "≥ 2048")], [("order", "id"), ("per", "96")]):
        r = client.get("/catalog/demo/explore", params=params)
        assert r.status_code == 200, params
    assert _total(client.get("/catalog/demo/explore", params={"source": "nope"}).text) == 0
    assert SYNSETS["n01440764"] in client.get("/catalog/demo/explore").text


def test_status_arms_only_for_reports_with_their_columns():
    from viewer.explore import status_expr

    reports = {"leakage": "d__leakage", "duplicates": "d__duplicates", "near_duplicates": "d__near_duplicates"}
    assert status_expr(reports, {}) is None  # no report: no status facet at all
    assert status_expr(reports, {"leakage": {"eval_path"}, "duplicates": {"id"}, "near_duplicates": {"id"}}) is None
    only_near = status_expr(reports, {"leakage": set(), "near_duplicates": {"id", "other_id"}})
    assert only_near == ('CASE WHEN id IN (SELECT id FROM "d__near_duplicates" UNION ALL SELECT other_id FROM '
                         '"d__near_duplicates") THEN \'near-duplicate pair\' ELSE \'clean\' END')
    con = duckdb.connect()
    con.execute("CREATE VIEW d__near_duplicates AS SELECT 'b' AS id, 'c' AS other_id")
    got = con.execute(f"SELECT id, {only_near} AS s FROM (VALUES ('a'), ('b'), ('c')) t(id) ORDER BY id").fetchall()
    assert got == [("a", "clean"), ("b", "near-duplicate pair"), ("c", "near-duplicate pair")]


def test_toggle_only_and_page_links_of_no_pages():
    from viewer.explore import pages, toggle_url

    chosen = {"source": ["coco", "imagenet"], "label": ["n1"]}
    assert toggle_url("/x", chosen, {"per": "24"}, "source", "lvis", only=True) == \
        "/x?source=lvis&label=n1&per=24"  # one value instead of the facet's others
    assert chosen["source"] == ["coco", "imagenet"]  # the request's own selection is left as it was
    assert toggle_url("/x", {}, {}, "label", "n1") == "/x?label=n1"
    assert pages(0, 0, str) == [{"n": 1, "url": "0", "current": True}]  # never a link to page -1
