"""`builders serve` benchmark: a thumbnail page of 100 images from a 1 GB shard.

Generates one catalog whose single shard is ~1 GB of 683x512 JPEGs (the size a build stores at the
default --max-side 512), written with the builder's own ShardWriter, then starts the real `builders serve`
and measures, against `tar` extracting the same 100 members from the same shard in the same run:

* time to first full grid: the SQL page for `... ORDER BY hash(id) LIMIT 100` (ids spread over the whole
  shard) plus all 100 of its thumbnails, fetched 6 at a time as a browser does, from a freshly started
  server (thumbnail cache empty);
* thumbnails/s over those 100 (cold), and the same page again (warm: thumbnails come from the cache);
* with Debian's chromium (if installed): the page loaded in a real browser until every thumbnail decoded.

The shard is read from the page cache in both cases (it was just written, and `tar` reads it first).

    python benchmarks/bench_serve.py [--scratch DIR] [--size-gb 1.0] [--repeat 3]

With `--pages`, instead: every kind of page of the explorer on the demo catalog (`builders build demo`),
from the real server, each fetched --repeat times after one warm-up (median, the HTML only; thumbnails are
fetched separately by the browser), against two baselines from the same run: the server's smallest
response (`/static/style.css`: the HTTP round trip) and `builders stats`' own DuckDB queries in-process.

    python benchmarks/bench_serve.py --pages [--repeat 5]

With `--similar SPEC`: the features of the demo catalog with that encoder, computed as `builders serve
--encoder SPEC` does (wall and CPU, once), then one "images like this one" query (the matrix product and
top-k over the cached features) against a baseline of the same product in numpy on random features of
the demo catalog's size and of 1.28M images.

    python benchmarks/bench_serve.py --similar timm:vit_tiny_patch16_224
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import html
import io
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from builders import schemas  # noqa: E402
from builders.shards import ShardWriter  # noqa: E402

BIN = Path(sys.executable).parent
QUERY = "SELECT id FROM bench ORDER BY hash(id) LIMIT 100"
CHROMIUM = "/usr/bin/chromium"


def make_shard(root: Path, size_gb: float) -> tuple[Path, list[dict]]:
    build = root / "bench"
    (build / "shards").mkdir(parents=True)
    rng = np.random.default_rng(0)
    bases = []
    for i in range(48):  # distinct textured images; each is stored many times under distinct keys
        lo = rng.integers(0, 255, (16, 22, 3), dtype=np.uint8)
        im = Image.fromarray(lo).resize((683, 512), Image.Resampling.BICUBIC)
        noise = rng.integers(-15, 15, (512, 683, 3))  # photo-like: ~100-150 kB at quality 92
        arr = np.clip(np.asarray(im, dtype=np.int16) + noise, 0, 255).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, "JPEG", quality=92)
        bases.append(buf.getvalue())
    writer = ShardWriter(build / "shards" / "000000.tar")
    rows, total, i = [], 0, 0
    target = size_gb * 1e9
    import hashlib
    digests = [hashlib.sha256(b).hexdigest() for b in bases]
    while total < target:
        data = bases[i % len(bases)]
        key = f"{i:09d}"
        id_ = f"bench/{key}"
        off = writer.add(key, data, json.dumps({"id": id_}).encode())
        rows.append({"id": id_, "source": "bench", "source_split": "train", "source_path": f"bench/{key}.jpg",
                     "orig_width": 683, "orig_height": 512, "width": 683, "height": 512,
                     "sha256": digests[i % len(bases)], "shard": "000000.tar", "key": key, "offset": off,
                     "size": len(data)})
        total += len(data) + 1536
        i += 1
    nbytes, digest = writer.finish()
    cols = {f.name: [r.get(f.name) for r in rows] for f in schemas.CATALOG}
    schemas.write_table(pa.table(cols, schema=schemas.CATALOG), schemas.CATALOG, build / "catalog.parquet")
    (build / "build.json").write_text(json.dumps({"recipe": "bench", "images": len(rows),
                                                  "shards": [{"name": "000000.tar", "count": len(rows),
                                                              "bytes": nbytes, "sha256": digest}]}))
    return build, rows


def start_server(out: Path):
    proc = subprocess.Popen([str(BIN / "builders"), "serve", "--out", str(out), "--port", "0"],
                            stderr=subprocess.PIPE, text=True)
    while True:
        line = proc.stderr.readline()
        if not line:
            raise SystemExit("builders serve did not start")
        m = re.search(r"at (http://\S+/)", line)
        if m:
            return proc, m.group(1)


def grid(client, url: str) -> tuple[float, float, int]:
    """(seconds for page + all thumbnails, seconds for the thumbnails alone, thumbnail bytes)."""
    t0 = time.perf_counter()
    page = client.get(url + "sql", params={"q": QUERY, "per": "100"})
    page.raise_for_status()
    thumbs = [html.unescape(u) for u in re.findall(r'<img src="(/thumb/[^"]+)"', page.text)]
    assert len(thumbs) == 100, len(thumbs)
    t1 = time.perf_counter()
    with cf.ThreadPoolExecutor(6) as pool:  # a browser's connections per host
        sizes = list(pool.map(lambda u: len(client.get(url.rstrip("/") + u).content), thumbs))
    t2 = time.perf_counter()
    assert all(s > 0 for s in sizes)
    return t2 - t0, t2 - t1, sum(sizes)


def browser_grid(url: str) -> float | None:
    if not Path(CHROMIUM).exists():
        return None
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu",
                              "--disable-background-networking", "--disable-component-update", "--disable-sync",
                              "--no-first-run"])
        pg = b.new_page()
        from urllib.parse import urlencode
        pg.goto(url)  # the catalog list (no thumbnails): the renderer process is up before the clock starts
        t0 = time.perf_counter()
        pg.goto(url + "sql?" + urlencode({"q": QUERY, "per": "100"}))
        pg.wait_for_function("() => { const i = [...document.querySelectorAll('.grid img')];"
                             " return i.length === 100 && i.every(x => x.complete && x.naturalWidth > 0); }",
                             timeout=60_000, polling=10)
        dt = time.perf_counter() - t0
        b.close()
    return dt


def cpu_s(pid: int) -> float:
    """user + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def tar_extract(shard: Path, keys: list[str], dest: Path, thumbs: bool = False) -> tuple[float, float]:
    """(wall, CPU) seconds of `tar -xf` of the members (and, with thumbs, of thumbnailing the files after)."""
    from viewer.store import make_thumbnail

    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir()
    r0 = os.times()
    t0 = time.perf_counter()
    subprocess.run(["tar", "-xf", str(shard), "-C", str(dest), *[f"{k}.jpg" for k in keys]], check=True)
    if thumbs:
        for k in keys:
            make_thumbnail((dest / f"{k}.jpg").read_bytes(), 160)
    dt = time.perf_counter() - t0
    r1 = os.times()
    assert len(list(dest.iterdir())) == len(keys)
    cpu = (r1.children_user - r0.children_user + r1.children_system - r0.children_system
           + r1.user - r0.user + r1.system - r0.system)
    return dt, cpu


PAGES = {
    "front page": "/",
    "catalog page (stats, 4 charts, 24 first images)": "/catalog/demo",
    "explorer, no filter": "/catalog/demo/explore",
    "explorer, 3 facets chosen": "/catalog/demo/explore?source=coco&split=train2017&objects=5%E2%80%939",
    "explorer, page 5 by id": "/catalog/demo/explore?order=id&page=4",
    "SQL page, 100 rows + grid + charts": "/sql?q=SELECT+*+FROM+demo&per=100",
    "image page with COCO boxes": "/image/demo?id=coco%2Ftrain2017%2F000000000479",
    "rejects page": "/catalog/demo/pairs?kind=rejects",
}


def pages_bench(scratch: Path, repeat: int) -> None:
    import httpx

    from builders.stats import catalog_stats

    out = scratch / "cats"
    subprocess.run([str(BIN / "builders"), "build", "demo", "--data-root", str(scratch / "data"), "--out", str(out),
                    "--workers", "2"], check=True, capture_output=True)
    proc, url = start_server(out)
    med = statistics.median
    try:
        with httpx.Client(base_url=url, timeout=60) as client:
            def timed(path: str) -> float:
                runs = []
                client.get(path).raise_for_status()  # warm-up: first scans, template compilation
                for _ in range(repeat):
                    t0 = time.perf_counter()
                    client.get(path).raise_for_status()
                    runs.append(time.perf_counter() - t0)
                return med(runs)
            floor = timed("/static/style.css")
            stats_runs = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                catalog_stats(out / "demo")
                stats_runs.append(time.perf_counter() - t0)
            stats_s = med(stats_runs)
            print(f"load average (1 min): {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; medians of {repeat}")
            print(f"baseline 1, /static/style.css (HTTP round trip): {floor * 1000:.1f} ms")
            print(f"baseline 2, builders stats' queries in-process (catalog_stats): {stats_s * 1000:.1f} ms")
            for name, path in PAGES.items():
                t = timed(path)
                print(f"{name}: {t * 1000:.0f} ms ({t / floor:.1f}x baseline 1, {t / stats_s:.1f}x baseline 2)")
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def similar_bench(scratch: Path, spec: str) -> None:
    from viewer.similar import Similarity

    out = scratch / "cats"
    subprocess.run([str(BIN / "builders"), "build", "demo", "--data-root", str(scratch / "data"), "--out", str(out),
                    "--workers", "2"], check=True, capture_output=True)
    sim = Similarity([spec])
    t0, c0 = time.perf_counter(), time.process_time()
    while True:
        state = sim.state("demo", "bench", out / "demo", spec)
        if state["ready"] or state["error"]:
            break
        time.sleep(0.2)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if state.get("error"):
        raise SystemExit(f"features failed: {state['error']}")
    ids, feats, _ = sim._ready[("demo", "bench", spec)]
    cache = Similarity.cache_path(out / "demo", spec, "bench")
    print(f"load average (1 min): {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"features of {len(ids)} images with {spec}: {wall:.1f} s wall, {cpu:.1f} s CPU "
          f"({len(ids) / wall:.1f} images/s); cache {cache.stat().st_size / 1e3:.0f} kB")
    runs = []
    for id_ in ids[:20]:
        t = time.perf_counter()
        sim.neighbours("demo", "bench", spec, id_)
        runs.append(time.perf_counter() - t)
    print(f"one query over {len(ids)} features: {statistics.median(runs) * 1e3:.2f} ms (median of 20)")
    rng = np.random.default_rng(0)
    for n in (len(ids), 1_281_167):
        f = rng.standard_normal((n, feats.shape[1]), dtype=np.float32)
        t = time.perf_counter()
        s = f @ f[0]
        np.argpartition(-s, 24)[:24]
        print(f"baseline, flat product + top-24 over {n:,} x {feats.shape[1]} float32: "
              f"{(time.perf_counter() - t) * 1e3:.1f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scratch", type=Path)
    ap.add_argument("--size-gb", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--pages", action="store_true", help="time the explorer's pages on the demo catalog")
    ap.add_argument("--similar", metavar="SPEC", help="time features and a similarity query with this encoder")
    args = ap.parse_args()
    import httpx

    if args.similar:
        scratch = Path(tempfile.mkdtemp(prefix="bench-serve-similar-", dir=args.scratch))
        try:
            similar_bench(scratch, args.similar)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        return

    if args.pages:
        scratch = Path(tempfile.mkdtemp(prefix="bench-serve-pages-", dir=args.scratch))
        try:
            pages_bench(scratch, args.repeat)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        return

    scratch = Path(tempfile.mkdtemp(prefix="bench-serve-", dir=args.scratch))
    try:
        t0 = time.perf_counter()
        build, rows = make_shard(scratch / "cats", args.size_gb)
        shard = build / "shards" / "000000.tar"
        kb = statistics.mean(r["size"] for r in rows) / 1e3
        print(f"shard: {shard.stat().st_size / 1e9:.2f} GB, {len(rows):,} images of 683x512 ({kb:.0f} kB each), "
              f"made in {time.perf_counter() - t0:.0f} s")
        import duckdb
        ids = [r[0] for r in duckdb.execute(QUERY.replace("bench", "read_parquet(?)"),
                                            [str(build / "catalog.parquet")]).fetchall()]
        keys = [i.split("/")[1] for i in ids]
        tar_runs = [tar_extract(shard, keys, scratch / "x") for _ in range(args.repeat)]
        tar_s, tar_cpu = [t[0] for t in tar_runs], [t[1] for t in tar_runs]
        by_hand = [tar_extract(shard, keys, scratch / "x", thumbs=True) for _ in range(args.repeat)]
        cold, thumbs_cold, warm, browser, server_cpu = [], [], [], [], []
        for _ in range(args.repeat):
            proc, url = start_server(build.parent)
            try:
                with httpx.Client(timeout=60, limits=httpx.Limits(max_connections=6)) as client:
                    c0 = cpu_s(proc.pid)
                    total, th, _ = grid(client, url)
                    server_cpu.append(cpu_s(proc.pid) - c0)
                    cold.append(total)
                    thumbs_cold.append(th)
                    warm.append(grid(client, url)[0])
                proc.terminate()
                proc.wait(timeout=20)
                proc, url = start_server(build.parent)
                b = browser_grid(url)
                if b is not None:
                    browser.append(b)
            finally:
                proc.terminate()
                proc.wait(timeout=20)
        med = statistics.median
        hand = med(t[0] for t in by_hand)
        print(f"load average (1 min) after the runs: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; medians of "
              f"{args.repeat} runs")
        print(f"baseline 1, tar -xf of the same 100 members: {med(tar_s) * 1000:.0f} ms wall, "
              f"{med(tar_cpu) * 1000:.0f} ms CPU ({100 / med(tar_s):.0f} originals/s, no thumbnails)")
        print(f"baseline 2, tar -xf + the same 160-px thumbnails, one process: {hand * 1000:.0f} ms wall, "
              f"{med(t[1] for t in by_hand) * 1000:.0f} ms CPU ({100 / hand:.0f} thumbnails/s)")
        print(f"builders serve, first full grid from a fresh server (page + 100 thumbnails, 6 connections): "
              f"{med(cold) * 1000:.0f} ms wall = {med(cold) / med(tar_s):.2f}x tar alone, "
              f"{med(cold) / hand:.2f}x tar + thumbnails; server CPU {med(server_cpu) * 1000:.0f} ms")
        print(f"thumbnails/s, cold cache: {100 / med(thumbs_cold):.0f}/s ({hand / med(thumbs_cold):.2f}x baseline 2)")
        print(f"same grid again, warm cache: {med(warm) * 1000:.0f} ms ({med(warm) / med(tar_s):.2f}x tar alone)")
        if browser:
            print(f"chromium, fresh server, SQL page until all 100 thumbnails decoded: {med(browser) * 1000:.0f} ms "
                  f"({med(browser) / med(tar_s):.2f}x tar alone, {med(browser) / hand:.2f}x tar + thumbnails)")
        else:
            print("chromium: not installed, browser figure skipped")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
