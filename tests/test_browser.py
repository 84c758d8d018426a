"""`builders serve` in a real browser: Debian's chromium driven by Playwright's Python API, against a server
this test starts with the real CLI on the demo catalog (plus a copy with hostile labels).

Screenshots go to runs/screenshots/ (ignored by git); with SLOTMIM_DOC_SCREENSHOTS=1 those of the explorer
(serve-explore-facets.png, serve-charts.png, serve-boxes.png, serve-similar.png, shown in docs/serve.md)
go to docs/img/ instead:
serve-sql-grid.png (a query's thumbnail grid), serve-image.png (an image page), serve-hostile.png (a label
holding markup, shown as text) and serve-results.png (evaluation results: tables, the scatter, a picture).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import time
from pathlib import Path
from urllib.parse import quote

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.helpers import BIN, REPO
from tests.helpers.serve_data import HOSTILE, make_results, make_serve_root, write_catalog

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]
SHOTS = REPO / "runs" / "screenshots"

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed "
                                                               "(scripts/bootstrap installs it with apt)")


@pytest.fixture(scope="module")
def served(demo_build, tmp_path_factory):
    base = tmp_path_factory.mktemp("served")
    root = make_serve_root(demo_build, base)
    results = make_results(base / "results")
    proc = subprocess.Popen([str(BIN / "builders"), "serve", "--out", str(root), "--port", "0",
                             "--results", str(results)],
                            stderr=subprocess.PIPE, text=True)
    url, deadline, seen = None, time.time() + 60, []
    while url is None and time.time() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        seen.append(line)
        m = re.search(r"at (http://\S+/)", line)
        url = m.group(1) if m else None
    if url is None:
        proc.kill()
        raise AssertionError("builders serve did not start: " + "".join(seen))
    yield url, root
    proc.terminate()
    proc.wait(timeout=20)


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture()
def page(browser):
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = ctx.new_page()
    pg.dialogs = []
    pg.on("dialog", lambda d: (pg.dialogs.append(d.message), d.dismiss()))
    yield pg
    ctx.close()


def _all_decoded(pg, selector: str) -> list[tuple[int, int]]:
    """(naturalWidth, naturalHeight) of every image matched, once all have loaded; a broken one fails with
    what the server answers for it."""
    pg.wait_for_function("s => [...document.querySelectorAll(s)].every(i => i.complete)", arg=selector,
                         timeout=30_000)
    got = pg.eval_on_selector_all(selector, "els => els.map(i => [i.naturalWidth, i.naturalHeight, i.src])")
    broken = [src for w, h, src in got if not (w > 0 and h > 0)]
    if broken:
        import httpx
        r = httpx.get(broken[0])
        raise AssertionError(f"{len(broken)} image(s) did not decode, e.g. {broken[0]}: the server now answers "
                             f"{r.status_code} {r.headers.get('content-type')} {r.content[:200]!r}")
    return [(w, h) for w, h, _ in got]


def test_catalog_list_renders(served, page):
    url, _ = served
    page.goto(url)
    rows = page.locator("#catalogs tr.catalog-row")
    assert rows.count() == 2
    text = page.locator("#catalogs").inner_text()
    assert "demo" in text and "hostile" in text and "360" in text and "Mixed" in text
    page.click("text=demo")
    assert page.locator("#table1").inner_text().count("360") == 1
    assert page.locator("#per-source").inner_text().count("imagenet") == 1


def test_query_shows_a_grid_of_thumbnails_that_decode(served, page):
    url, root = served
    rows = {r["id"]: r for r in pq.read_table(root / "demo/catalog.parquet").to_pylist()}
    page.goto(url + "sql")
    page.fill("textarea[name=q]", "SELECT id, label, width, height FROM demo ORDER BY id")
    page.select_option("select[name=per]", "100")
    page.click("button[type=submit]")
    page.wait_for_load_state("load")
    sizes = _all_decoded(page, ".grid img")
    assert len(sizes) == 100
    ids = page.eval_on_selector_all(".grid a.tile", "els => els.map(a => a.title)")
    assert ids == sorted(rows)[:100]
    for id_, (w, h) in zip(ids, sizes):  # each thumbnail has its image's shape
        r = rows[id_]
        assert max(w, h) == min(160, max(r["width"], r["height"]))
        assert abs(w / h - r["width"] / r["height"]) < 0.05
    assert page.locator("#result tbody tr").count() == 100
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "serve-sql-grid.png"))
    page.click("#next")
    page.wait_for_load_state("load")
    assert len(_all_decoded(page, ".grid img")) == 100


def test_image_page_serves_the_catalog_bytes(served, page):
    url, root = served
    rows = {r["id"]: r for r in pq.read_table(root / "demo/catalog.parquet").to_pylist()}
    id_ = "imagenet/train/n02085620_1"  # the EXIF-rotated sample: stored upright
    row = rows[id_]
    page.goto(url + "sql?q=" + f"SELECT id FROM demo WHERE id = '{id_}'")
    with page.expect_response(lambda r: "/img/demo?id=" in r.url) as got:
        page.click(".grid a.tile")
    body = got.value.body()
    assert hashlib.sha256(body).hexdigest() == row["sha256"] and len(body) == row["size"]
    (w, h), = _all_decoded(page, "#full")
    assert (w, h) == (row["width"], row["height"])
    shown = page.locator("#row").inner_text()
    for col in ("id", "sha256", "shard", "offset", "size", "source_path"):
        assert str(row[col]) in shown, col
    assert page.locator("#label").inner_text().startswith(row["label"])
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "serve-image.png"), full_page=True)


def test_hostile_value_is_shown_as_text(served, page):
    url, root = served
    rows = sorted(pq.read_table(root / "hostile/catalog.parquet").to_pylist(), key=lambda r: r["id"])
    row = rows[0]
    assert row["label"] == HOSTILE
    page.goto(url + "image/hostile/" + row["id"])
    assert page.locator("#label").inner_text().startswith(HOSTILE)
    assert page.evaluate("typeof window.__pwned") == "undefined"
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "serve-hostile.png"))
    page.goto(url + "sql?q=SELECT id, label FROM hostile ORDER BY id LIMIT 30")
    cells = page.eval_on_selector_all("#result tbody tr td:nth-child(2)", "tds => tds.map(td => td.textContent)")
    assert cells.count(HOSTILE) == 10
    assert page.evaluate("typeof window.__pwned") == "undefined"
    assert page.locator("img[src=x]").count() == 0 and page.dialogs == []


def test_results_page_renders(served, page):
    url, _ = served
    page.goto(url)
    page.click("header >> text=results")
    assert page.locator("table.report").count() >= 2
    assert page.locator("#scatter circle.dot").count() == 3
    assert "Pearson r = 1.000" in page.locator("main").inner_text()
    assert "<i>x</i>" in page.locator("#scatter").text_content()  # a dataset name with markup, as text
    (w, h), = _all_decoded(page, "figure.picture img")
    assert (w, h) == (40, 30)
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "serve-results.png"), full_page=True)


# -- the explorer (issue 25) ----------------------------------------------------------------------------------
# The explorer's screenshots are part of docs/serve.md: they are rewritten there only when asked
# (SLOTMIM_DOC_SCREENSHOTS=1), so a test run never changes a tracked file.
DOC_SHOTS = REPO / "docs" / "img" if os.environ.get("SLOTMIM_DOC_SCREENSHOTS") == "1" else SHOTS
ENCODER = "timm:vit_tiny_patch16_224"
ODD_IDS = ["..", ".", "a\nb"]


@pytest.fixture(scope="module")
def explorer(named_build, tmp_path_factory):
    """A server over the demo build made from a raw tree with ImageNet's synset mapping file, plus `small`
    (40 of its rows, three with ids that are not URL-safe, one an exact copy) for similar images."""
    named = tmp_path_factory.mktemp("explorer") / "cats" / "demo"
    shutil.copytree(named_build, named)  # the session's build, copied: `small` and the serve caches go next to it
    small = named.parent / "small"
    shutil.copytree(named, small)
    tbl = pq.read_table(small / "catalog.parquet").sort_by("id")
    tbl = pa.concat_tables([tbl.slice(0, 20), tbl.slice(tbl.num_rows - 20, 20)])
    ids = tbl.column("id").to_pylist()
    ids[30:33] = ODD_IDS
    tbl = tbl.set_column(0, "id", pa.array(ids, pa.string()))
    write_catalog(small, pa.concat_tables([tbl, tbl.slice(5, 1).set_column(0, "id", pa.array(["copy"]))]))
    proc = subprocess.Popen([str(BIN / "builders"), "serve", "--out", str(named.parent), "--port", "0",
                             "--encoder", ENCODER], stderr=subprocess.PIPE, text=True)
    url, deadline, seen = None, time.time() + 60, []
    while url is None and time.time() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        seen.append(line)
        m = re.search(r"at (http://\S+/)", line)
        url = m.group(1) if m else None
    if url is None:
        proc.kill()
        raise AssertionError("builders serve did not start: " + "".join(seen))
    yield url, named.parent, ids
    proc.terminate()
    proc.wait(timeout=20)


def _console_errors(pg) -> list[str]:
    errors: list[str] = []
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    return errors


def test_explorer_facets_in_chromium(explorer, page):
    url, root, _ = explorer
    errors = _console_errors(page)
    page.goto(url + "catalog/demo")
    page.click("#explore-link")
    assert page.locator("#total").inner_text() == "360"
    page.click("#facet-source a[data-value=coco]")
    assert page.locator("#total").inner_text() == "160"
    assert "☑" in page.locator("#facet-source li.on").inner_text()
    n59 = int(page.locator("#facet-objects a[data-value='5–9'] .n").inner_text())
    page.click("#facet-objects a[data-value='5–9']")
    assert int(page.locator("#total").inner_text()) == n59 > 0
    sizes = _all_decoded(page, ".grid img")
    assert len(sizes) == min(48, n59)
    con_n = pq.read_table(root / "demo/catalog.parquet").to_pylist()
    assert n59 == sum(1 for r in con_n if r["source"] == "coco" and r["num_objects"] is not None
                      and 5 <= r["num_objects"] <= 9)
    assert page.locator("#chart-objects rect.bar").count() == 1  # only the chosen bucket is left
    DOC_SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(DOC_SHOTS / "serve-explore-facets.png"))
    page.click("#clear-all")
    page.click("#facet-label a[data-value=n02085620]")
    assert page.locator("#total").inner_text() == "20"
    assert page.locator(".grid .tile .sub").first.inner_text() == "Chihuahua"
    assert errors == []  # no CSP violation, nothing broken


def test_catalog_charts_in_chromium(explorer, page):
    url, _, _ = explorer
    page.goto(url + "catalog/demo")
    assert page.locator("#chart-source rect.bar").count() == 2
    assert page.locator("#chart-class rect.bar").count() == 10
    assert "Chihuahua" in page.locator("#chart-class").inner_text()
    widths = page.eval_on_selector_all("#chart-source rect.bar", "rs => rs.map(r => r.getBBox().width)")
    assert abs(widths[1] / widths[0] - 160 / 200) < 0.01  # bars to scale: imagenet 200, coco 160
    tiles = page.eval_on_selector_all(".grid a.tile", "els => els.map(a => a.title)")
    assert {t.split("/")[0] for t in tiles} == {"imagenet", "coco"}
    DOC_SHOTS.mkdir(parents=True, exist_ok=True)
    page.locator(".charts").first.screenshot(path=str(DOC_SHOTS / "serve-charts.png"))


def test_box_overlay_toggles_in_chromium(explorer, page):
    url, _, _ = explorer
    page.goto(url + "image/demo?id=coco%2Ftrain2017%2F000000000479")
    _all_decoded(page, "#full")
    img, svg = page.locator("#full").bounding_box(), page.locator("#overlay").bounding_box()
    assert all(abs(img[k] - svg[k]) < 1 for k in ("x", "y", "width", "height"))
    assert page.locator("#overlay rect").count() == 5 and page.locator("#overlay").is_visible()
    DOC_SHOTS.mkdir(parents=True, exist_ok=True)
    page.locator(".image-page").screenshot(path=str(DOC_SHOTS / "serve-boxes.png"))
    page.click("#boxes-toggle")
    assert not page.locator("#overlay").is_visible()
    page.click("#boxes-toggle")
    assert page.locator("#overlay").is_visible()


def test_similar_images_in_chromium(explorer, page):
    url, _, ids = explorer
    page.goto(url + "image/small?id=" + quote(ids[5], safe=""))
    page.click("#similar-link")
    page.wait_for_selector("#similar-status", timeout=900_000)  # the page reloads itself while computing
    titles = page.eval_on_selector_all(".grid a.tile", "els => els.map(a => a.title)")
    assert titles[0] == "copy" and ids[5] not in titles and len(titles) == 24
    assert page.locator(".grid .tile .sub").first.inner_text() == "cos 1.000"
    _all_decoded(page, ".grid img")
    DOC_SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(DOC_SHOTS / "serve-similar.png"), full_page=True)


def test_odd_ids_open_from_their_tiles_in_chromium(explorer, page):
    url, root, _ = explorer
    rows = {r["id"]: r for r in pq.read_table(root / "small/catalog.parquet").to_pylist()}
    page.goto(url + "sql?q=" + "SELECT id FROM small WHERE length(id) < 4")
    for id_ in ODD_IDS:
        page.goto(url + "sql?q=" + "SELECT id FROM small WHERE length(id) < 4 ORDER BY id")
        with page.expect_response(lambda r: "/img/small?id=" in r.url) as got:
            page.locator(".grid a.tile").nth(sorted(ODD_IDS).index(id_)).click()
        assert page.locator("#image-id").inner_text().startswith(id_.replace("\n", " ")) or \
            page.locator("#image-id").text_content().startswith(id_)
        assert hashlib.sha256(got.value.body()).hexdigest() == rows[id_]["sha256"]
