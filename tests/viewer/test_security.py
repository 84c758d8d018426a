"""`builders serve` under attack and under change (issue 26: items 3, 6, 7, 8, the page parts of 11, and 12's
ids): each test runs against a real `builders serve` process over real builds (the demo build, rebuilt and
swapped in, copies with crafted rows), talking HTTP to it with httpx."""

from __future__ import annotations

import hashlib
import html
import io
import os
import re
import shutil
import subprocess
import threading
import time
import warnings
import zlib
from pathlib import Path
from urllib.parse import quote

import httpx
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from tests.helpers import BIN, run_cli
from tests.helpers.serve_data import write_catalog
from viewer.store import make_thumbnail


class Server:
    def __init__(self, out: Path, *args: str):
        self.proc = subprocess.Popen([str(BIN / "builders"), "serve", "--out", str(out), "--port", "0", *args],
                                     stderr=subprocess.PIPE, text=True)
        self.url, seen, deadline = None, [], time.time() + 90
        while self.url is None and time.time() < deadline:
            line = self.proc.stderr.readline()
            if not line:
                break
            seen.append(line)
            m = re.search(r"at (http://\S+/)", line)
            self.url = m.group(1) if m else None
        if self.url is None:
            self.proc.kill()
            raise AssertionError("builders serve did not start: " + "".join(seen))
        self.lines = seen
        threading.Thread(target=self._drain, daemon=True).start()
        self.http = httpx.Client(base_url=self.url, timeout=60)

    def _drain(self):
        for line in self.proc.stderr:
            self.lines.append(line)

    def get(self, url: str, **kw) -> httpx.Response:
        return self.http.get(url, **kw)

    def peak_rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
        raise AssertionError("no VmHWM")

    def close(self):
        self.http.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture()
def server_of():
    started = []

    def start(out: Path, *args: str) -> Server:
        s = Server(out, *args)
        started.append(s)
        return s
    yield start
    for s in started:
        s.close()


def _rows(build: Path) -> dict:
    return {r["id"]: r for r in pq.read_table(build / "catalog.parquet").to_pylist()}


def _q(id_: str) -> str:
    return quote(id_, safe="")


def test_a_rebuild_swapped_in_is_served_with_its_own_bytes(demo_build, sample_root, server_of, tmp_path):
    """Item 3: after a staged rebuild is swapped in under a running server, /img and /thumb serve the new
    build's bytes at its offsets, with the new row's sha256 as ETag; a catalog built after start-up appears."""
    out = tmp_path / "cats"
    shutil.copytree(demo_build, out / "demo")
    srv = server_of(out)
    old = _rows(out / "demo")
    id_ = "coco/train2017/000000000479"
    r = srv.get(f"/img/demo?id={_q(id_)}")
    assert hashlib.sha256(r.content).hexdigest() == old[id_]["sha256"] == r.headers["etag"].strip('"')
    assert srv.get(f"/thumb/demo?id={_q(id_)}").status_code == 200  # cached now, with its location

    other = tmp_path / "other"  # the same recipe rebuilt with other parameters: other bytes, other offsets
    run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(other), "--max-side", "300",
            "--workers", "2")
    new = _rows(other / "demo")
    assert new[id_]["sha256"] != old[id_]["sha256"] and new[id_]["offset"] != old[id_]["offset"]
    os.rename(out / "demo", out / ".demo.old")  # the builder's swap: two renames
    os.rename(other / "demo", out / "demo")
    shutil.rmtree(out / ".demo.old")

    r = srv.get(f"/img/demo?id={_q(id_)}", headers={"If-None-Match": f'"{old[id_]["sha256"]}"'})
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert hashlib.sha256(r.content).hexdigest() == new[id_]["sha256"] == r.headers["etag"].strip('"')
    t = srv.get(f"/thumb/demo?id={_q(id_)}")
    assert t.status_code == 200 and t.content == make_thumbnail(r.content, 160)
    assert "no-cache" in t.headers["cache-control"]  # no generation in the URL: revalidated on every use
    page = srv.get(f"/image/demo?id={_q(id_)}").text
    g = re.search(r'src="/img/demo\?id=[^"&]+&amp;g=([0-9a-z.]+)"', page).group(1)
    fresh = srv.get(f"/img/demo?id={_q(id_)}&g={g}")
    assert "max-age=3600" in fresh.headers["cache-control"] and fresh.content == r.content
    assert srv.get(f"/img/demo?id={_q(id_)}", headers={"If-None-Match": fresh.headers["etag"]}).status_code == 304

    shutil.copytree(out / "demo", out / "late")  # built after start-up: no restart needed
    assert srv.get("/catalog/late").status_code == 200 and 'href="/catalog/late"' in srv.get("/").text
    assert "360" in srv.get("/sql", params={"q": "SELECT count(*) FROM late"}).text
    shutil.rmtree(out / "late")
    assert srv.get("/catalog/late").status_code == 404


def test_paging_is_bounded_and_cross_site_requests_are_refused(demo_build, server_of, tmp_path):
    """Item 7: a page number past 64 bits (or past the limit) is a 400, never a statement without its LIMIT;
    requests another site fires through the browser are 403 except top-level navigations; CORP same-origin."""
    out = tmp_path / "cats"
    shutil.copytree(demo_build, out / "demo")
    srv = server_of(out)
    before = srv.peak_rss_mb()
    q = "SELECT * FROM range(1000000)"
    for page in ("99999999999999999999", "-1", "1e3", "1000000001"):
        r = srv.get("/sql", params={"q": q, "page": page})
        assert r.status_code == 400 and "page must be a whole number" in r.text and len(r.content) < 5000, page
    r = srv.get("/sql", params={"q": q, "page": "1000000000", "per": "200"})  # in range, far past the end
    assert r.status_code == 200 and len(r.content) < 20_000 and "<td>" not in r.text
    r = srv.get("/sql", params={"q": q, "page": "3"})
    assert r.text.count("<tr><td>") == 100 and "of <b id=\"sql-total\">1,000,000</b>" in r.text
    assert srv.peak_rss_mb() - before < 150
    assert srv.get("/catalog/demo/pairs", params={"kind": "rejects", "page": "9" * 30}).status_code == 400
    assert srv.get("/catalog/demo/explore", params={"page": "9" * 30}).status_code == 400

    evil = {"Origin": "https://evil.example", "Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "no-cors",
            "Sec-Fetch-Dest": "image"}
    for url in ("/sql?q=SELECT%201", f"/thumb/demo?id={_q('coco/train2017/000000000479')}", "/static/style.css",
                "/catalog/demo"):
        assert srv.get(url, headers=evil).status_code == 403, url
        assert srv.get(url, headers={"Sec-Fetch-Site": "same-site", "Sec-Fetch-Mode": "cors"}).status_code == 403
        assert srv.get(url, headers={"Origin": "http://localhost:1"}).status_code == 403
        assert srv.get(url, headers={"Origin": "null"}).status_code == 403
        ok = srv.get(url, headers={"Sec-Fetch-Site": "same-origin", "Origin": srv.url.rstrip("/")})
        assert ok.status_code == 200 and ok.headers["cross-origin-resource-policy"] == "same-origin", url
    nav = srv.get("/catalog/demo", headers={"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "navigate",
                                            "Sec-Fetch-Dest": "document", "Origin": "https://evil.example"})
    assert nav.status_code == 200  # a link followed from elsewhere still opens the page
    framed = srv.get("/catalog/demo", headers={"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "navigate",
                                               "Sec-Fetch-Dest": "iframe"})
    assert framed.status_code == 403


def _png_bomb(side: int) -> bytes:
    """A 1-bit PNG of side x side pixels, all zero: ~20 kB of file, side^2 pixels once decoded."""
    row = b"\x00" + bytes((side + 7) // 8)
    comp = zlib.compressobj(9)
    data = b"".join(comp.compress(row) for _ in range(side)) + comp.flush()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")
    ihdr = side.to_bytes(4, "big") * 2 + bytes([1, 0, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", data) + chunk(b"IEND", b"")


def test_thumbnails_refuse_decompression_bombs(demo_build, server_of, tmp_path):
    """Item 8: a 13000x13000 1-bit PNG (~20 kB) stored in a shard is refused before decoding, as the builder
    refuses it, and 12 concurrent requests for it leave the server's peak memory where it was."""
    out = tmp_path / "cats"
    build = out / "bombs"
    shutil.copytree(demo_build, build)
    bomb = _png_bomb(13000)
    assert len(bomb) < 40_000
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        with Image.open(io.BytesIO(bomb)) as im:
            assert im.size == (13000, 13000)
    (build / "shards" / "bomb.tar").write_bytes(bomb)
    tbl = pq.read_table(build / "catalog.parquet")
    extra = {c: [None] * 12 for c in tbl.column_names}
    extra.update(id=[f"bomb/{i}" for i in range(12)], source=["bomb"] * 12, shard=["bomb.tar"] * 12,
                 offset=[0] * 12, size=[len(bomb)] * 12, width=[13000] * 12, height=[13000] * 12,
                 sha256=[hashlib.sha256(bomb).hexdigest()] * 12)
    write_catalog(build, pa.concat_tables([tbl, pa.table(extra, schema=tbl.schema)]))
    srv = server_of(out)
    before = srv.peak_rss_mb()
    results = []
    threads = [threading.Thread(target=lambda i=i: results.append(srv.http.get(f"/thumb/bombs?id=bomb%2F{i}")))
               for i in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [r.status_code for r in results] == [422] * 12
    assert all("decompression bomb" in r.text and "169,000,000 pixels" in r.text for r in results)
    assert srv.peak_rss_mb() - before < 100, (before, srv.peak_rss_mb())
    ok = srv.get("/thumb/bombs?id=" + _q("coco/train2017/000000000479"))  # the server goes on
    assert ok.status_code == 200


def test_front_page_with_a_non_utf8_folder_name(demo_build, server_of, tmp_path):
    """Item 6: a folder under --out whose name is not UTF-8 is a warning on the front page, not a 500."""
    out = tmp_path / "cats"
    shutil.copytree(demo_build, out / "demo")
    shutil.copytree(demo_build, os.fsdecode(os.fsencode(out) + b"/caf\xe9"))
    srv = server_of(out)
    r = srv.get("/")
    assert r.status_code == 200 and 'href="/catalog/demo"' in r.text
    assert "caf\\xe9" in html.unescape(r.text) and r.text.count('class="warning"') == 1
    assert srv.get("/catalog/caf%E9").status_code == 404


def test_unconvertible_values_and_a_report_without_its_columns(demo_build, server_of, tmp_path):
    """Item 11 (page parts): values Python cannot hold are shown, not a 500; a duplicates table without its
    columns is one line (422)."""
    out = tmp_path / "cats"
    build = out / "demo"
    shutil.copytree(demo_build, build)
    pq.write_table(pa.table({"x": [1, 2]}), build / "duplicates.parquet")
    srv = server_of(out)
    r = srv.get("/sql", params={"q": "SELECT 'infinity'::DATE AS d, make_date(10000, 1, 1) AS e, 7 AS n"})
    assert r.status_code == 200 and "10000-01-01" in r.text and "<td>7</td>" in r.text
    r = srv.get("/sql", params={"q": "SELECT * FROM test_all_types()"})
    assert r.status_code == 200 and r.text.count("<tr><td>") == 3
    r = srv.get("/catalog/demo/pairs", params={"kind": "duplicates"})
    assert r.status_code == 422 and "has no column id, duplicate_of" in r.text and "rebuild" in r.text
    assert "Traceback" not in "".join(srv.lines)


def test_every_id_round_trips_through_the_pages(demo_build, server_of, tmp_path):
    """Item 12: ids from file names `a\\nb`, `.`, `..` (and `?`, `#`, `%`, spaces, slashes) are linked so that
    following the link shows that image and its bytes."""
    out = tmp_path / "cats"
    build = out / "odd"
    shutil.copytree(demo_build, build)
    tbl = pq.read_table(build / "catalog.parquet").sort_by("id")
    odd = ["a\nb", ".", "..", "x/../y", "q?a=1#f", "50% off", " lead", "a/./b/"]
    ids = tbl.column("id").to_pylist()
    ids[:len(odd)] = odd
    tbl = tbl.set_column(tbl.schema.get_field_index("id"), "id", pa.array(ids, pa.string()))
    write_catalog(build, tbl)
    rows = _rows(build)
    srv = server_of(out)
    page = srv.get("/sql", params={"q": "SELECT id FROM odd WHERE NOT regexp_matches(id, '^(coco|imagenet)/')",
                                       "per": "25"}).text
    links = {html.unescape(t): html.unescape(h) for h, t in
             re.findall(r'<a class="tile" href="([^"]+)" title="([^"]*)"', page)}
    for id_ in odd:
        href = links[id_]
        r = srv.get(href)
        assert r.status_code == 200, (id_, href)
        assert f'<h1 id="image-id">{html.escape(id_, quote=False)} <small>' in r.text, id_
        img = re.search(r'id="full" src="([^"]+)"', r.text).group(1)
        body = srv.get(html.unescape(img)).content
        assert hashlib.sha256(body).hexdigest() == rows[id_]["sha256"], id_


class _CountingSlots:
    """A semaphore that records how many holders it had at once."""

    def __init__(self, inner):
        self.inner, self.now, self.most = inner, 0, 0
        self.lock = threading.Lock()

    def __enter__(self):
        self.inner.acquire()
        with self.lock:
            self.now += 1
            self.most = max(self.most, self.now)

    def __exit__(self, *exc):
        with self.lock:
            self.now -= 1
        self.inner.release()


def test_thumbnail_decodes_are_capped(demo_build, tmp_path):
    """Item 8: however many requests and prefetches ask at once, at most `decode_slots` images are decoded
    at the same time (16 distinct 2400x2400 PNGs, asked for by 16 threads and a prefetch of all of them)."""
    from viewer.store import Store

    out = tmp_path / "cats"
    build = out / "big"
    shutil.copytree(demo_build, build)
    blobs = []
    for i in range(16):
        buf = io.BytesIO()
        Image.new("RGB", (2400, 2400), (i * 15, 80, 200 - i * 10)).save(buf, "PNG")
        blobs.append(buf.getvalue())
    (build / "shards" / "big.tar").write_bytes(b"".join(blobs))
    offsets = [sum(len(b) for b in blobs[:i]) for i in range(16)]
    tbl = pq.read_table(build / "catalog.parquet")
    extra = {c: [None] * 16 for c in tbl.column_names}
    extra.update(id=[f"big/{i}" for i in range(16)], source=["big"] * 16, shard=["big.tar"] * 16, offset=offsets,
                 size=[len(b) for b in blobs], sha256=[hashlib.sha256(b).hexdigest() for b in blobs])
    write_catalog(build, pa.concat_tables([tbl, pa.table(extra, schema=tbl.schema)]))
    store = Store(out, decode_slots=2)
    store._decodes = slots = _CountingSlots(store._decodes)
    locs = [store.locate("big", f"big/{i}") for i in range(16)]
    store.prefetch(locs)
    got = []
    threads = [threading.Thread(target=lambda loc=loc: got.append(store.thumbnail(loc))) for loc in locs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 16 and all(Image.open(io.BytesIO(g)).size == (160, 160) for g in got)
    assert slots.most == 2
