"""Planning cost (enumerate + sample, before any decode) over a generated listing of 4M file names.

    python benchmarks/bench_planning.py                 # 4,000,000 names (ImageNet-1K 1,281,167 + Open Images rest)
    python benchmarks/bench_planning.py --names 500000  # smaller, quicker
    python benchmarks/bench_planning.py --size 241690   # also time a --size cut

Writes `imagenet/files.txt` (`train/<wnid>/<wnid>_<n>.JPEG`, 1,000 wnids) and `openimages/files.txt`
(`train/<16 hex>.jpg`) under a scratch data root, and a two-component recipe reading them through the
readers' `listing` option: the real readers, sampling and same-file merge of `builders build`, with the
directory walk replaced by a sequential read (no 4M-inode tree on a shared disk). Each measurement runs
in its own process, so peak RSS (ru_maxrss) is that step's alone. Baseline, same run, same names:
reading the listing files and sorting the names (`sorted()` of 4M str), the least any planner does.
Target (issue 3): planning under 60 s and under 4 GiB.

    python benchmarks/bench_planning.py --cc12m 12000000   # the CC12M case (issue 13), 12M tar members

The CC12M case writes an img2dataset webdataset layout of tar headers only: `cc12m/NNNNN.tar` with
`<key>.jpg`, `<key>.txt`, `<key>.json` per downloaded sample (10,000 samples per shard, 90% of them
downloaded; members hold no bytes, so 12M members are 6 GB of headers instead of ~150 GB of images) and
`cc12m/NNNNN.parquet` (key, status, url, caption). It plans `cc-1.28m` on it three ways, each in its own
process: without the index cache (every plan today: every member header read), the first plan with the
cache (headers read, index written), and a plan with the cache warm. The member index step alone is
timed too.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

INET_TRAIN = 1_281_167


def write_listings(root: Path, names: int) -> dict[str, int]:
    inet = min(INET_TRAIN, names)
    oi = names - inet
    (root / "imagenet").mkdir(parents=True, exist_ok=True)
    (root / "openimages").mkdir(parents=True, exist_ok=True)
    with open(root / "imagenet" / "files.txt", "w") as f:
        per = -(-inet // 1000)
        for i in range(inet):
            wnid = f"n{1440764 + (i // per) * 997:08d}"
            f.write(f"train/{wnid}/{wnid}_{i}.JPEG\n")
    with open(root / "openimages" / "files.txt", "w") as f:
        for i in range(oi):
            f.write(f"train/{(i * 0x9E3779B97F4A7C15 + 12345) % (1 << 64):016x}.jpg\n")
    recipe = root / "bench-planning.toml"
    recipe.write_text(
        'name = "bench-planning"\ntype = "Scene"\nprovenance = "benchmarks/bench_planning.py"\n'
        '[[components]]\nsource = "imagenet"\nsplits = ["train"]\ncount = "all"\noptions = { listing = "files.txt" }\n'
        '[[components]]\nsource = "openimages"\nsplits = ["train"]\ncount = "all"\n'
        'options = { listing = "files.txt" }\n')
    return {"imagenet": inet, "openimages": oi}


BASELINE = """
import resource, sys, time, json
t = time.perf_counter()
names = []
for p in sys.argv[1:]:
    with open(p) as f:
        names += [line.rstrip("\\n") for line in f]
names.sort()
print(json.dumps({"seconds": time.perf_counter() - t, "count": len(names),
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

PLAN = """
import resource, sys, time, json
from dataclasses import replace
from pathlib import Path
from builders.build import open_readers
from builders.plan import sample
from builders.recipes import get_recipe
root, recipe, size = Path(sys.argv[1]), get_recipe(sys.argv[2]), (int(sys.argv[3]) or None)
t = time.perf_counter()
plan = sample(recipe.name, open_readers(recipe, root, 0), root, 0, size)
records = plan.records
seconds = time.perf_counter() - t
print(json.dumps({"seconds": seconds, "count": len(records), "first": records[0].id, "last": records[-1].id,
                  "offered": sum(plan.offered.values()),
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run(code: str, *args: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


SAMPLES_PER_SHARD = 10_000  # img2dataset's default number_sample_per_shard
CC_128M = 1_281_167  # images cc-1.28m takes
SUCCESS_EVERY = 10  # every 10th sample failed to download (90% success)


def _ustar_template() -> tuple[bytes, int]:
    head = bytearray(512)
    head[100:108] = b"0000644\0"
    head[108:116] = head[116:124] = b"0000000\0"
    head[124:136] = b"00000000000\0"
    head[136:148] = b"14712345670\0"
    head[156:157] = b"0"
    head[257:265] = b"ustar\x0000"
    head[148:156] = b" " * 8
    return bytes(head), sum(head)


_TEMPLATE, _TEMPLATE_SUM = _ustar_template()


def _ustar(name: bytes) -> bytes:
    """A ustar header of an empty regular file (name < 100 bytes)."""
    check = f"{_TEMPLATE_SUM + sum(name):06o}\0 ".encode()
    return name + _TEMPLATE[len(name):148] + check + _TEMPLATE[156:]


def write_cc12m_headers(root: Path, members: int) -> dict[str, int]:
    """img2dataset webdataset output with empty members (headers only): `members` tar members."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    folder = root / "cc12m"
    folder.mkdir(parents=True, exist_ok=True)
    per_success = 3
    samples = -(-members * SUCCESS_EVERY // (per_success * (SUCCESS_EVERY - 1)))
    written = successes = shard = 0
    while written < members:
        n = min(SAMPLES_PER_SHARD, samples - shard * SAMPLES_PER_SHARD)
        keys = [f"{shard:05d}{i:04d}" for i in range(n)]
        status = ["failed_to_download" if i % SUCCESS_EVERY == SUCCESS_EVERY - 1 else "success" for i in range(n)]
        parts = []
        for key, st in zip(keys, status):
            if st == "success" and written < members:
                k = key.encode()
                parts += [_ustar(k + b".jpg"), _ustar(k + b".txt"), _ustar(k + b".json")]
                written += per_success
                successes += 1
        parts.append(b"\0" * 1024)
        (folder / f"{shard:05d}.tar").write_bytes(b"".join(parts))
        pq.write_table(pa.table({
            "key": keys, "status": status,
            "url": [f"https://images.example.com/photos/{k[:3]}/{k}-large.jpg" for k in keys],
            "caption": [f"a photograph of <PERSON> holding item {k} in the kitchen, natural light" for k in keys]}),
            folder / f"{shard:05d}.parquet")
        shard += 1
    return {"tars": shard, "members": written, "successes": successes}


CC_PLAN = """
import resource, sys, time, json
from pathlib import Path
from builders.build import open_readers
from builders.plan import sample
from builders.recipes import get_recipe
root, index_dir = Path(sys.argv[1]), (Path(sys.argv[2]) if sys.argv[2] != "-" else None)
size = int(sys.argv[3]) or None
recipe = get_recipe("cc-1.28m")
t = time.perf_counter()
readers = [(comp, replace(src, index_dir=index_dir), splits) for comp, src, splits in open_readers(recipe, root, 0)]
plan = sample(recipe.name, readers, root, 0, size)
seconds = time.perf_counter() - t
print(json.dumps({"seconds": seconds, "count": len(plan.records), "first": plan.records[0].id,
                  "offered": sum(plan.offered.values()), "tar_index": plan.details["cc12m"].get("tar_index"),
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

CC_INDEX = """
import sys, time, json
from pathlib import Path
from builders.sources.cc12m import cached_image_members
tars = sorted(Path(sys.argv[1]).glob("*.tar"))
index_dir = Path(sys.argv[2]) if sys.argv[2] != "-" else None
t = time.perf_counter()
n = sum(len(cached_image_members(tar, index_dir)) for tar in tars)
print(json.dumps({"seconds": time.perf_counter() - t, "count": n}))
"""


def cc12m_case(scratch: Path, members: int) -> None:
    t = time.perf_counter()
    facts = write_cc12m_headers(scratch, members)
    print(f"generated {facts['members']:,} tar members ({facts['successes']:,} images in {facts['tars']:,} tars, "
          f"headers only) in {time.perf_counter() - t:.1f} s under {scratch}")
    folder, index = str(scratch / "cc12m"), scratch / "index"
    shutil.rmtree(index, ignore_errors=True)
    idx_plain = run(CC_INDEX, folder, "-")
    # cc-1.28m needs 1,281,167 images; a smaller corpus plans a --size cut of all its images
    size = facts["successes"] if facts["successes"] < CC_128M else 0
    what = f"plan cc-1.28m --size {size:,}" if size else "plan cc-1.28m"
    rows = [(f"{what}, no index cache (today)", run(CC_PLAN, str(scratch), "-", str(size)))]
    rows.append((f"{what}, first (indexes, writes cache)", run(CC_PLAN, str(scratch), str(index), str(size))))
    rows.append((f"{what}, cache warm", run(CC_PLAN, str(scratch), str(index), str(size))))
    idx_cached = run(CC_INDEX, folder, str(index))
    assert idx_plain["count"] == idx_cached["count"] == facts["successes"]
    assert len({(r["count"], r["first"], r["offered"]) for _, r in rows}) == 1, rows
    print(f"{'step':58s} {'records':>10s} {'seconds':>8s} {'peak RSS':>10s}  tar index")
    for label, r in rows:
        print(f"{label:58s} {r['count']:>10,} {r['seconds']:>8.1f} {r['peak_rss_mib']:>7,.0f} MiB  {r['tar_index']}")
    print(f"member index alone over {facts['tars']:,} tars: headers {idx_plain['seconds']:.1f} s, "
          f"cached {idx_cached['seconds']:.1f} s ({idx_plain['seconds'] / idx_cached['seconds']:.0f}x)")
    print(f"planning with the cache warm / without: {rows[2][1]['seconds'] / rows[0][1]['seconds']:.2f}x time "
          f"({rows[0][1]['seconds'] / rows[2][1]['seconds']:.1f}x faster); "
          f"offered {rows[0][1]['offered']:,} records")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--names", type=int, default=4_000_000)
    ap.add_argument("--size", type=int, default=0, help="also plan a --size cut of this many")
    ap.add_argument("--scratch", type=Path, default=None)
    ap.add_argument("--cc12m", type=int, default=0, metavar="MEMBERS",
                    help="run the CC12M tar-index case with this many tar members instead (12000000: full case)")
    args = ap.parse_args()
    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="bench-planning-"))
    try:
        if args.cc12m:
            cc12m_case(scratch, args.cc12m)
            return
        t = time.perf_counter()
        parts = write_listings(scratch, args.names)
        print(f"generated {args.names:,} names ({parts['imagenet']:,} imagenet + {parts['openimages']:,} openimages) "
              f"in {time.perf_counter() - t:.1f} s under {scratch}")
        listings = [str(scratch / "imagenet" / "files.txt"), str(scratch / "openimages" / "files.txt")]
        base = run(BASELINE, *listings)
        plan = run(PLAN, str(scratch), str(scratch / "bench-planning.toml"), "0")
        assert plan["count"] == args.names == base["count"], (plan, base)
        rows = [("baseline: read + sort names", base), ("planning: enumerate + rank + merge", plan)]
        if args.size:
            rows.append((f"planning with --size {args.size:,}",
                         run(PLAN, str(scratch), str(scratch / "bench-planning.toml"), str(args.size))))
        print(f"{'step':38s} {'records':>10s} {'seconds':>8s} {'rec/s':>10s} {'peak RSS':>10s}")
        for label, r in rows:
            print(f"{label:38s} {r['count']:>10,} {r['seconds']:>8.1f} {r['count'] / r['seconds']:>10,.0f} "
                  f"{r['peak_rss_mib']:>7,.0f} MiB")
        print(f"planning / baseline: {plan['seconds'] / base['seconds']:.1f}x time, "
              f"{plan['peak_rss_mib'] / base['peak_rss_mib']:.1f}x peak RSS; "
              f"{plan['peak_rss_mib'] * 1024 * 1024 / args.names:,.0f} bytes per record")
        ok = plan["seconds"] < 60 and plan["peak_rss_mib"] < 4096
        print(f"target (< 60 s, < 4 GiB for 4M): {'met' if ok else 'NOT met'}"
              + ("" if args.names >= 4_000_000 else f" (at {args.names:,} names)"))
    finally:
        if args.scratch is None:
            shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
