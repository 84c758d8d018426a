"""`builders serve` (issue 16): the pages and their guarantees over HTTP (Starlette's test client, no browser),
the CLI's one-line errors, and the bounded thumbnail cache. The real-browser tests are in test_serve_browser.py."""

from __future__ import annotations

import hashlib
import html
import io
import json
import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from urllib.parse import unquote

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image
from starlette.testclient import TestClient

from tests.helpers import BIN, REPO, run_cli
from tests.helpers.serve_data import HOSTILE, make_results, make_serve_root, write_catalog
from viewer.app import create_app
from viewer.store import LRUBytes


@pytest.fixture(scope="module")
def serve_root(demo_build, tmp_path_factory):
    return make_serve_root(demo_build, tmp_path_factory.mktemp("serve"))


@pytest.fixture(scope="module")
def client(serve_root):
    return TestClient(create_app(serve_root, allowed_hosts=["testserver", "127.0.0.1", "localhost"]))


def _rows(build: Path) -> dict:
    return {r["id"]: r for r in pq.read_table(build / "catalog.parquet").to_pylist()}


def test_index_and_catalog_pages(client, serve_root):
    r = client.get("/")
    assert r.status_code == 200
    assert "script-src 'none'" in r.headers["content-security-policy"]
    for name in ("demo", "hostile"):
        assert f'href="/catalog/{name}"' in r.text
    page = client.get("/catalog/demo").text
    for part in ("#Obj/Img", "Per source", "Rejects by reason", "removed as duplicate of", "evaluation set",
                 "imagenet", "train2017"):
        assert part in page, part
    assert len(re.findall(r'<img src="/thumb/demo\?id=', page)) == 24


def test_sql_grid_thumbnails_and_full_image(client, serve_root):
    rows = _rows(serve_root / "demo")
    r = client.get("/sql", params={"q": "SELECT id, label FROM demo ORDER BY id", "per": "50"})
    assert r.status_code == 200
    thumbs = re.findall(r'<img src="(/thumb/demo\?id=[^"]+)"', r.text)
    assert len(thumbs) == 50 and 'id="next"' in r.text
    for url in thumbs[:10]:
        t = client.get(html.unescape(url))
        assert t.status_code == 200 and t.headers["content-type"] == "image/jpeg"
        im = Image.open(io.BytesIO(t.content))
        im.load()
        assert max(im.size) <= 160
    page2 = client.get("/sql", params={"q": "SELECT id, label FROM demo ORDER BY id", "per": "50", "page": "7"})
    assert len(re.findall(r'<img src="/thumb/demo\?id=', page2.text)) == 10 and 'id="next"' not in page2.text
    id_ = min(rows)
    full = client.get(f"/img/demo/{id_}")
    assert hashlib.sha256(full.content).hexdigest() == rows[id_]["sha256"]
    page = client.get(f"/image/demo/{id_}").text
    assert rows[id_]["sha256"] in page and rows[id_]["source_path"] in page


def test_catalog_values_are_escaped(client, serve_root):
    rows = _rows(serve_root / "hostile")
    id_ = min(rows)
    assert rows[id_]["label"] == HOSTILE
    page = client.get(f"/image/hostile/{id_}").text
    assert "<script>window" not in page and "onerror=" not in page.replace("onerror=&#34;", "")
    assert "&lt;script&gt;window.__pwned = 1&lt;/script&gt;" in page
    sql = client.get("/sql", params={"q": "SELECT id, label FROM hostile ORDER BY id LIMIT 5"}).text
    assert "<script>" not in sql and "&lt;script&gt;" in sql


def test_video_frames_on_a_time_line(client, serve_root):
    rows = sorted(_rows(serve_root / "hostile").values(), key=lambda r: r["id"])
    frame = rows[3]
    page = client.get(f"/image/hostile/{frame['id']}").text
    assert 'id="timeline"' in page
    assert page.count('<circle cx=') == 8 and page.count('class="current"') >= 1
    assert "vid-&lt;b&gt;1&lt;/b&gt;" in page and "15.000 s" in page


def test_pairs_side_by_side(client, serve_root):
    page = client.get("/catalog/hostile/pairs", params={"kind": "near_duplicates"}).text
    assert page.count('class="pair"') == 4
    assert len(re.findall(r'<img src="/thumb/hostile\?id=', page)) == 8
    assert client.get("/catalog/hostile/pairs", params={"kind": "../catalog"}).status_code == 404
    dup = client.get("/catalog/demo/pairs", params={"kind": "duplicates"})
    assert dup.status_code == 200 and "No rows" in dup.text


def test_sql_box_is_the_sandboxed_connection(client, serve_root, tmp_path):
    target = serve_root / "demo" / "catalog.parquet"
    before = hashlib.sha256(target.read_bytes()).hexdigest()
    for q, words in ((f"EXPLAIN ANALYZE COPY (SELECT 1 AS x) TO '{target}' (FORMAT parquet)", "EXPLAIN ANALYZE"),
                     (f"COPY (SELECT 1 AS x) TO '{tmp_path}/x.csv'", "only read"),
                     ("SELECT * FROM read_text('/etc/hostname')", "disabled by configuration"),
                     ("SELECT * FROM glob('/root/*')", "disabled by configuration"),
                     ("SELECT 1; SELECT 2", "one statement")):
        r = client.get("/sql", params={"q": q})
        assert r.status_code == 400 and words in r.text, q
    assert hashlib.sha256(target.read_bytes()).hexdigest() == before and not (tmp_path / "x.csv").exists()


def test_paths_come_from_the_catalog_only(client, serve_root, tmp_path):
    for url in ("/img/demo/../../../etc/hostname", "/img/demo/%2e%2e/%2e%2e/etc/hostname", "/img/nope/x",
                "/thumb/demo/etc/hostname", "/image/demo/no-such-id", "/results/file/0"):
        r = client.get(url)
        assert r.status_code == 404, url
    assert client.get("/", headers={"Host": "evil.example"}).status_code == 400  # DNS rebinding


def test_shard_paths_are_confined(demo_build, tmp_path):
    """A catalog row whose shard points outside its build's shards/ folder is refused, whatever the trick."""
    out = tmp_path / "cats"
    build = out / "evil"
    shutil.copytree(demo_build, build)
    secret = tmp_path / "secret.bin"
    secret.write_bytes(b"SECRET" * 1000)
    (build / "shards" / "link.tar").symlink_to(secret)
    tbl = pq.read_table(build / "catalog.parquet").sort_by("id")
    ids = tbl.column("id").to_pylist()
    shards = tbl.column("shard").to_pylist()
    tricks = [str(secret), "../../secret.bin", "link.tar", "", "../" + shards[4]]
    shards[:len(tricks)] = tricks
    offsets = tbl.column("offset").to_pylist()
    offsets[5] = 10 ** 12  # past the end of a real shard
    tbl = tbl.set_column(tbl.schema.get_field_index("shard"), "shard", pa.array(shards, pa.string()))
    tbl = tbl.set_column(tbl.schema.get_field_index("offset"), "offset", pa.array(offsets, pa.int64()))
    write_catalog(build, tbl)
    c = TestClient(create_app(out))
    for i in range(6):
        for kind in ("img", "thumb"):
            r = c.get(f"/{kind}/evil/{ids[i]}")
            assert r.status_code == 422 and b"SECRET" not in r.content, (i, kind, r.text)
    assert c.get(f"/img/evil/{ids[6]}").status_code == 200


def test_results_page(tmp_path, demo_build):
    res = make_results(tmp_path / "results")
    out = tmp_path / "cats"
    shutil.copytree(demo_build, out / "demo")
    c = TestClient(create_app(out, res))
    page = c.get("/results").text
    assert "objectness: voc2012-val — jaccard" in page and "41.0" in page
    assert "Pearson r = 1.000" in page and page.count('class="dot"') == 3
    assert "&lt;i&gt;x&lt;/i&gt;" in page and "<i>x</i>" not in page
    assert 'src="/results/file/0"' in page and "pictures/maps.png" in page
    png = c.get("/results/file/0")
    assert png.status_code == 200 and Image.open(io.BytesIO(png.content)).size == (40, 30)
    assert c.get("/results/file/1").status_code == 404


def test_thumbnail_cache_is_bounded():
    cache = LRUBytes(1000)
    for i in range(50):
        cache.put(i, bytes(100))
    assert cache.bytes <= 1000 and len(cache) == 10 and cache.get(49) is not None and cache.get(0) is None
    cache.put("big", bytes(5000))  # larger than the whole cache: not kept
    assert cache.get("big") is None and cache.bytes <= 1000


def test_cli_errors_are_one_line(tmp_path, demo_build):
    proc = run_cli("serve", "--out", str(tmp_path / "nope"), check=False)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "not a folder" in proc.stderr
    proc = run_cli("serve", "--out", str(tmp_path), "--encoder", "vit_small", check=False)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "expected KIND:REST" in proc.stderr
    out = tmp_path / "cats"
    shutil.copytree(demo_build, out / "demo")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = run_cli("serve", "--out", str(out), "--port", str(port), check=False)
    assert proc.returncode == 2 and "cannot listen" in proc.stderr and proc.stderr.count("\n") == 1
    # Without the serve extra: one line naming it (uvicorn hidden from this interpreter).
    code = "import sys; sys.modules['uvicorn'] = None; from viewer.cli import app; app()"
    proc = subprocess.run([sys.executable, "-c", code, "serve", "--out", str(out)], capture_output=True, text=True,
                          check=False, env={**os.environ, "COLUMNS": "200", "PYTHONPATH": str(REPO)}, cwd=tmp_path)
    assert proc.returncode == 2 and "serve extra" in proc.stderr and "slotmim-data[serve]" in proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert (BIN / "builders").exists()


def test_bad_catalog_folder_is_skipped(tmp_path, demo_build):
    out = tmp_path / "cats"
    shutil.copytree(demo_build, out / "demo")
    shutil.copytree(demo_build, out / "catalogs")
    (out / "broken").mkdir()
    (out / "broken" / "build.json").write_text(json.dumps({"recipe": "x"}))
    (out / "broken" / "catalog.parquet").write_bytes(b"not parquet")
    c = TestClient(create_app(out))
    page = c.get("/").text
    assert 'href="/catalog/demo"' in page and page.count('class="warning"') == 2
    assert c.get("/catalog/broken").status_code == 404


def test_a_runaway_query_is_stopped(serve_root):
    app = create_app(serve_root)
    app.state.app.store.sql_timeout_s = 0.5
    c = TestClient(app)
    r = c.get("/sql", params={"q": "SELECT count(*) FROM range(1000000000000) a, range(1000) b"})
    assert r.status_code == 400 and "longer than 0.5 s" in r.text
    assert "360" in c.get("/sql", params={"q": "SELECT count(*) AS n FROM demo"}).text  # the server goes on


def test_app_page_size_results_without_folder_and_hosts(tmp_path, demo_build):
    from starlette.testclient import TestClient

    from viewer.app import HostCheck, _cache_headers, create_app

    c = TestClient(create_app(demo_build.parent))
    page = c.get("/sql", params={"q": "SELECT * FROM range(150) t(id)", "per": "7"})
    assert page.status_code == 200 and "per=100" in page.text and "page=1" in page.text  # 7 is no page size
    got = c.get("/results")
    assert got.status_code == 404 and "--results DIR" in got.text
    Image.new("RGB", (4, 3), (0, 200, 0)).save(tmp_path / "fig.png")
    c = TestClient(create_app(demo_build.parent, tmp_path))
    png = c.get("/results/file/0")  # before the results page listed the pictures
    assert png.status_code == 200 and Image.open(io.BytesIO(png.content)).size == (4, 3)
    assert _cache_headers(SimpleNamespace(sha256=None, ident="x")) == {"Cache-Control": "private, no-cache"}
    assert _cache_headers(SimpleNamespace(sha256="ab", ident="x")) == {"Cache-Control": "private, no-cache"}
    assert _cache_headers(SimpleNamespace(sha256="ab" * 32, ident="x"))["ETag"] == f'"{"ab" * 32}"'
    assert HostCheck.host_of("[::1]:8000") == "[::1]" and HostCheck.host_of("[::1") == "[::1"
    assert HostCheck.host_of("Example.org:80") == "example.org"


@pytest.fixture(scope="module")
def odd_root(demo_build, tmp_path_factory):
    """An output root: `demo`; `odd`, a copy whose first rows are broken in one way each (meta that is not
    JSON, a shard file that is gone, a shard path that leaves shards/, a byte range that is no image) and whose
    duplicates report lacks the column the image page looks for; `nosplit`, a copy without `source_split`."""
    out = tmp_path_factory.mktemp("odd") / "cats"
    shutil.copytree(demo_build, out / "demo")
    shutil.copytree(demo_build, out / "odd")
    tbl = pq.read_table(out / "odd" / "catalog.parquet").sort_by("id")
    cols = {c: tbl.column(c).to_pylist() for c in ("meta", "shard", "offset", "size")}
    cols["meta"][0] = "{not json"
    cols["shard"][1] = "gone.tar"
    cols["shard"][2] = "../escape.tar"
    cols["offset"][3], cols["size"][3] = 0, 512  # the shard's first tar header: bytes, but no image
    for name, typ in (("meta", pa.string()), ("shard", pa.string()), ("offset", pa.int64()), ("size", pa.int64())):
        tbl = tbl.set_column(tbl.schema.get_field_index(name), name, pa.array(cols[name], typ))
    write_catalog(out / "odd", tbl)
    ids = tbl.column("id").to_pylist()
    pq.write_table(pa.table({"id": [ids[0]], "kept": [ids[5]]}), out / "odd" / "duplicates.parquet")
    shutil.copytree(demo_build, out / "nosplit")
    plain = pq.read_table(out / "nosplit" / "catalog.parquet")
    write_catalog(out / "nosplit", plain.drop_columns(["source_split"]))
    return out, ids


@pytest.fixture(scope="module")
def odd(odd_root):
    out, ids = odd_root
    return TestClient(create_app(out, encoders=["timm:vit_tiny_patch16_224"])), ids


def _error(page: str) -> str:
    return html.unescape(re.search(r'<p class="error"[^>]*>(.*?)</p>', page, re.S).group(1))


def test_image_pages_of_broken_rows_say_what_is_wrong(odd):
    c, ids = odd
    page = c.get("/image/odd", params={"id": ids[0]})
    assert page.status_code == 200 and '<pre id="meta">{not json</pre>' in page.text  # shown as it is
    assert "duplicates.parquet does not read (KeyError)" in page.text  # the report that lacks duplicate_of
    escape = c.get("/image/odd", params={"id": ids[2]})
    assert escape.status_code == 200 and "'../escape.tar' leaves the catalog's shards/ folder" in _error(escape.text)
    gone = c.get("/img/odd", params={"id": ids[1]})
    assert gone.status_code == 422 and "gone.tar" in gone.text
    junk = c.get("/thumb/odd", params={"id": ids[3]})
    assert junk.status_code == 422 and junk.text == f"{ids[3]}: not a decodable image (UnidentifiedImageError)"
    assert c.get("/image/odd").status_code == 400 and "which image?" in c.get("/image/odd").text
    for url in ("/img/odd", "/thumb/odd"):
        r = c.get(url)
        assert r.status_code == 404 and r.text == "which image? pass ?id=..."


def test_a_thumbnail_the_browser_has_is_not_sent_again(odd):
    c, ids = odd
    row = _rows(c.app.state.app.store.build_dir("demo"))[ids[40]]
    r = c.get("/thumb/demo", params={"id": ids[40]}, headers={"If-None-Match": f'"{row["sha256"]}"'})
    assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == f'"{row["sha256"]}"'
    fresh = c.get("/thumb/demo", params={"id": ids[40]}, headers={"If-None-Match": '"other"'})
    assert fresh.status_code == 200 and fresh.content[:2] == b"\xff\xd8"


def test_a_catalog_without_a_column_is_one_line_per_page(odd):
    c, _ = odd
    index = c.get("/").text
    assert re.search(r"BadCatalog: [^<]*nosplit[^<]*no column source_split", html.unescape(index))
    assert 'href="/catalog/demo"' in index  # the other catalogs are listed as usual
    page = c.get("/catalog/nosplit")
    assert page.status_code == 500 and _error(page.text).startswith("nosplit: stats do not compute (BadCatalog: ")
    explore = c.get("/catalog/nosplit/explore")
    why = _error(explore.text)
    assert explore.status_code == 422 and why.startswith("nosplit: cannot be explored (BinderException") and \
        "source_split" in why
    bad_page = c.get("/catalog/demo/explore", params={"page": "-1"})
    assert bad_page.status_code == 400 and "page must be a whole number" in _error(bad_page.text)
    nope = c.get("/catalog/nope/explore")
    assert nope.status_code == 404 and _error(nope.text) == "no catalog named 'nope'"


def test_similar_page_refusals_before_any_encoder_is_loaded(odd):
    c, ids = odd
    r = c.get("/similar/demo")
    assert r.status_code == 400 and "which image? pass ?id=..." in r.text
    r = c.get("/similar/nope", params={"id": ids[0]})
    assert r.status_code == 404 and "no catalog named" in _error(r.text)
    assert c.app.state.app.similar._encoders == {}  # nothing was loaded for a refusal


def test_sql_page_counts_without_charts_and_when_the_result_cannot_be_grouped(odd):
    c, _ = odd
    r = c.get("/sql", params={"q": "SELECT 1 AS x", "charts": "0"})
    assert r.status_code == 200 and 'of <b id="sql-total">1</b>' in r.text and 'id="chart-' not in r.text
    # A chart column of another type: the grouping fails, the count is made without charts.
    r = c.get("/sql", params={"q": "SELECT [1, 2] AS num_objects, 'x' AS id"})
    assert r.status_code == 200 and 'of <b id="sql-total">1</b>' in r.text and 'id="chart-objects"' not in r.text
    for q, words in (("SELECT * FROM nope", "does not exist! (views: demo, "),
                     ("SELECT CAST('x' AS INT) AS v", "Conversion Error: Could not convert string 'x' to INT32")):
        r = c.get("/sql", params={"q": q})
        assert r.status_code == 400 and words in _error(r.text), q


def test_sql_page_of_a_result_too_large_to_count_in_time(serve_root):
    """The first rows come back at once; counting all of them runs past the time limit: the page shows the rows
    with no total and no charts, and does not fail."""
    app = create_app(serve_root)
    app.state.app.store.sql_timeout_s = 0.5
    r = TestClient(app).get("/sql", params={"q": "SELECT range AS id FROM range(1000000000000)", "per": "25"})
    assert r.status_code == 200 and 'id="sql-total"' not in r.text and 'id="chart-' not in r.text
    assert r.text.count("<tr><td>") == 25 and 'id="next"' in r.text


def test_report_that_breaks_after_start_up(demo_build, tmp_path):
    """A report file rewritten with garbage while the server runs (the build's identity covers build.json and
    catalog.parquet only): the explorer goes on without its status arm, its pairs page is one line (422)."""
    out = tmp_path / "cats"
    shutil.copytree(demo_build, out / "demo")
    pq.write_table(pa.table({"id": ["a"], "other_id": ["b"]}), out / "demo" / "near_duplicates.parquet")
    c = TestClient(create_app(out))
    (out / "demo" / "near_duplicates.parquet").write_bytes(b"garbage")
    page = c.get("/catalog/demo/explore")
    assert page.status_code == 200 and 'id="facet-status"' in page.text and "near-duplicate" not in page.text
    pairs = c.get("/catalog/demo/pairs", params={"kind": "near_duplicates"})
    assert pairs.status_code == 422 and "near_duplicates.parquet: does not read (ArrowInvalid: " in _error(pairs.text)


def test_a_result_picture_removed_after_the_listing(tmp_path, demo_build):
    res = make_results(tmp_path / "results")
    c = TestClient(create_app(demo_build.parent, res))
    assert 'src="/results/file/0"' in c.get("/results").text
    (res / "pictures" / "maps.png").unlink()
    r = c.get("/results/file/0")
    assert r.status_code == 404 and _error(r.text) == "maps.png: No such file or directory"


def test_text_cells_decontamination_counts_and_sql_literals():
    from viewer.app import _decontaminated, _sql_lit, _text

    assert _text("a\udcffb") == "a\\xffb"  # a non-UTF-8 file name's byte
    assert _text("a\ud800b") == "a\\ud800b"  # a surrogate no byte gives
    assert _decontaminated({"leakage": {"checked": True}}) is None
    st = {"leakage": {"decontaminated": True, "eval_sets": {
        "voc": {"by_source": {"coco": 2, "imagenet": 1}}, "cub": {"by_source": {"coco": 3, "odd": "n/a"}},
        "empty": None}}}
    assert _decontaminated(st) == {"coco": 5, "imagenet": 1}
    assert _sql_lit("it's") == "'it''s'" and _sql_lit("a\x00b") == "NULL"


def test_explorer_sql_of_a_chosen_value_with_a_nul(odd):
    c, _ = odd
    r = c.get("/catalog/demo/explore", params={"source": "co\x00co"})
    link = html.unescape(re.search(r'href="/sql\?q=([^"]*)" id="as-sql"', r.text).group(1))
    assert r.status_code == 200
    assert unquote(link) == "SELECT * FROM demo WHERE coalesce(source, '(none)') IN (NULL) LIMIT 100"


def test_a_page_of_broken_tiles_prefetches_quietly(odd, caplog):
    """The thumbnails a page is about to ask for are made in the background; one that fails is left for the
    browser's own request to report (a debug line, nothing raised)."""
    import time

    c, ids = odd
    with caplog.at_level("DEBUG", logger="viewer.store"):
        r = c.get("/sql", params={"q": f"SELECT id, 'odd' AS catalog FROM odd WHERE id IN ('{ids[1]}', '{ids[3]}')"})
        assert r.status_code == 200 and r.text.count('<img src="/thumb/odd?id=') == 2
        deadline = time.time() + 60
        while time.time() < deadline and len([m for m in caplog.messages if m.startswith("prefetch of odd/")]) < 2:
            time.sleep(0.05)
    got = sorted(m for m in caplog.messages if m.startswith("prefetch of odd/"))
    assert len(got) == 2 and got[0].startswith(f"prefetch of odd/{ids[1]}: ") and "gone.tar" in got[0]
    assert got[1].startswith(f"prefetch of odd/{ids[3]}: ")
