"""Ego4D frames at 0.2 fps: the builder's reader against `ffmpeg -vf fps=0.2` (the system ffmpeg), on the
same videos, on the same machine, in one run. Every figure is printed next to its baseline.

    python benchmarks/bench_ego4d.py                 # 4-minute videos, 3 repeats (min taken)
    python benchmarks/bench_ego4d.py --minutes 2 --repeat 1 --scratch /tmp/bench_ego4d

Videos (generated once, kept in --scratch): 960x540, 30 fps H.264 (libx264 veryfast, crf 23, 3 B-frames),
a drifting texture with a frame-index barcode; one with GOP 30, one with GOP 250.

Cases, per video:
  all     every 0.2 fps frame: t = 0, 5, 10, ... s
  tenth   a tenth of them, chosen by the builder's own (seed, id) ranking
Both sides write the same output: one JPEG file per frame, shorter side 512 (the builder's --max-side).
  ours            Ego4D.load (frame table from the container index; per target seek to its keyframe or
                  decode forward, whichever decodes fewer frames) + images.process (resize, JPEG q90) + write
  ffmpeg fps=0.2  ffmpeg -threads 1 -i V -vf fps=0.2,scale=-2:512 -q:v 2 DIR/%06d.jpg
  ffmpeg select   the exact frames ours took: -vf select='eq(n,A)+eq(n,B)+...',scale=-2:512 (for `tenth`:
                  what one would run with ffmpeg to write only the sampled frames)
Single-threaded on both sides (builds run one worker process per core); ffmpeg with its default threads is
printed for reference. Files are read from the page cache on both sides. The barcode of every written
JPEG is read back: ours must be the first frame with time >= t, ffmpeg's select output the same frames.

    python benchmarks/bench_ego4d.py --case build    # whole build: shards grouped by video vs rank order
    python benchmarks/bench_ego4d.py --case mixing   # loader diversity over ego-241k-shaped shards

`build`: a generated corpus (default 42 videos of 3 minutes, 320x180, GOP 30/60/250 in turn; one video
per GOP is encoded, the rest are byte copies under their own uids) and `builders build ego-241k --size N
--workers 1` on it twice, in-process: today's layout (shards cut in rank order, `group_by_video = false`)
and the grouped one (the default), with the shard size set so the plan has about as many shards as
ego-241k has (~25). Reported: wall time of the whole build, video opens, frames decoded per frame kept;
the two catalogs must hold the same frames (frame index and sha256 per id). Target: >= 2x.

`mixing`: the training loader (slotmim.loader) over shards laid out by the real planner from Ego4D-like
candidates (metadata only, a tenth of Ego4D: 960 videos, log-normal lengths averaging ~23 min; sample of
24,169 = ego-241k / 10; shards a tenth of 1 GB, so about as many as ego-241k's), written with the real
shard writer with 1-byte images (the loader's raw stream does not decode). Reported: the fraction of
distinct videos among 1,000 consecutive samples of one loader stream, for both layouts and several
`train.open_shards` / `train.shuffle_buffer` settings.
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

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # synthetic_video: the test suite's video generator

from synthetic_video import VideoSpec, read_barcode, write_video  # noqa: E402

from builders import images, sampling  # noqa: E402
from builders.sources import get_source  # noqa: E402

MAX_SIDE = 512


def make_tree(scratch: Path, minutes: float) -> dict[int, VideoSpec]:
    frames = int(minutes * 60 * 30)
    specs = {gop: VideoSpec(f"bench-gop{gop}-{frames}f", num_frames=frames, fps=30, gop=gop, bframes=3, width=960,
                            height=540, textured=True, crf=23, preset="veryfast", encoder_threads=0)
             for gop in (30, 250)}
    folder = scratch / "ego4d" / "v1" / "full_scale"
    for spec in specs.values():
        path = folder / f"{spec.video_uid}.mp4"
        if not path.exists():
            print(f"encoding {path.name} ({frames} frames, once) ...", flush=True)
            tmp = path.with_name(f".{path.name}")
            write_video(tmp, spec)
            tmp.rename(path)
    meta = {"videos": [{"video_uid": s.video_uid, "duration_sec": s.duration_s,
                        "video_metadata": {"fps": 30.0, "num_frames": s.num_frames}} for s in specs.values()]}
    (scratch / "ego4d" / "ego4d.json").write_text(json.dumps(meta))
    return specs


def barcode_of(path: Path) -> int | None:
    return read_barcode(np.asarray(Image.open(path).convert("RGB")))


def run_ours(src, root: Path, records, out: Path) -> tuple[float, dict]:
    from builders.sources.ego4d.decode import ExtractStats

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    src.extract_stats = ExtractStats()
    start = time.perf_counter()
    taken = {}
    for rec, payload in src.load(root, records):
        stored = images.process(payload, MAX_SIDE, 90)
        (out / f"{rec.frame_index:06d}.jpg").write_bytes(stored.data)
        taken[rec.id] = rec.frame_index
    seconds = time.perf_counter() - start
    return seconds, {"taken": taken, "stats": src.extract_stats}


def run_ffmpeg(video: Path, vf: str, out: Path, threads: int | None = 1) -> float:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    thread_args = ["-threads", str(threads)] if threads else []
    filter_args = ["-filter_threads", str(threads)] if threads else []
    cmd = ["ffmpeg", "-v", "error", "-nostdin", *thread_args, "-i", str(video), *filter_args, "-vf", vf,
           "-fps_mode", "passthrough", *thread_args, "-q:v", "2", str(out / "%06d.jpg")]
    start = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - start


def table_cost(video: Path, repeat: int) -> tuple[float, float, int]:
    """Seconds to build the frame table from the container index and by demuxing (fastest of `repeat`
    opens each; the open itself is not counted), and the number of frames."""
    import av

    from builders.sources.ego4d.frames import read_frame_table

    times: dict[str, float] = {}
    frames = 0
    for source in ("index", "demux"):
        for _ in range(max(1, repeat)):
            with av.open(str(video)) as c:
                t = time.perf_counter()
                table = read_frame_table(c, c.streams.video[0], video, source)
                times[source] = min(times.get(source, 1e9), time.perf_counter() - t)
            frames = len(table)
    return times["index"], times["demux"], frames


def best(fn, repeat: int):
    runs = [fn() for _ in range(repeat)]
    times = [r[0] if isinstance(r, tuple) else r for r in runs]
    return min(times), runs[times.index(min(times))]


# ------------------------------------------------------------------------------------ whole build

GOPS = (30, 60, 250)


def encode_base(path: Path, gop: int, seconds: int, width: int, height: int) -> None:
    """One H.264 MP4 (FFmpeg's testsrc2 pattern, 30 fps, 3 B-frames, GOP `gop`), encoded by PyAV."""
    import av

    tmp = path.with_name(f".{path.name}.tmp")
    source = av.open(f"testsrc2=size={width}x{height}:rate=30:duration={seconds}", format="lavfi")
    with av.open(str(tmp), "w", format="mp4", options={"movflags": "+faststart"}) as out:
        stream = out.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.codec_context.gop_size = gop
        stream.codec_context.options = {"bf": "3", "keyint_min": str(gop), "sc_threshold": "0", "crf": "23",
                                        "preset": "veryfast", "threads": "1"}
        for frame in source.decode(video=0):
            frame.pict_type = 0  # NONE: the encoder places keyframes (lavfi marks every frame I)
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    source.close()
    tmp.rename(path)


def make_corpus(scratch: Path, videos: int, minutes: float, width: int, height: int) -> Path:
    """`videos` Ego4D videos of `minutes` each, GOP 30, 60 and 250 in turn, and their ego4d.json. One video
    per GOP is encoded (once, kept under `scratch`); the others are byte copies of it under their own
    uids: separate files, each opened, indexed and decoded on its own. (Decoded frames are not hashed
    for duplicates, so equal pixels across videos change nothing in a build.)"""
    root = scratch / "ego4d"
    folder = root / "v1" / "full_scale"
    folder.mkdir(parents=True, exist_ok=True)
    seconds = round(minutes * 60)
    entries = []
    for i in range(videos):
        gop = GOPS[i % len(GOPS)]
        base = scratch / "bases" / f"gop{gop}-{seconds}s-{width}x{height}.mp4"
        if not base.exists():
            base.parent.mkdir(parents=True, exist_ok=True)
            print(f"encoding {base.name} (once) ...", flush=True)
            encode_base(base, gop, seconds, width, height)
        uid = f"corpus-{i:03d}-gop{gop}"
        path = folder / f"{uid}.mp4"
        if not path.exists() or path.stat().st_size != base.stat().st_size:
            shutil.copyfile(base, path)
        entries.append({"video_uid": uid, "duration_sec": seconds,
                        "video_metadata": {"fps": 30.0, "num_frames": seconds * 30}})
    for stale in folder.glob("*.mp4"):
        if stale.stem not in {e["video_uid"] for e in entries}:
            stale.unlink()
    (root / "ego4d.json").write_text(json.dumps({"videos": entries}))
    return root


def build_once(scratch: Path, recipe: str, name: str, size: int, shard_mb: float) -> dict:
    from builders.build import BuildOptions, build
    from builders.sources.ego4d import Ego4D
    from builders.sources.ego4d.decode import ExtractStats

    out = scratch / "out"
    shutil.rmtree(out / name, ignore_errors=True)
    stats = ExtractStats()
    Ego4D.extract_stats = stats  # the serial engine runs the shard tasks in this process: summed here
    try:
        start = time.perf_counter()
        info = build(BuildOptions(recipe=recipe, data_root=scratch, out=out, name=name, size=size, workers=1,
                                  shard_size_mb=shard_mb, check_leakage=False))
        seconds = time.perf_counter() - start
    finally:
        Ego4D.extract_stats = None
    import pyarrow.parquet as pq
    rows = pq.read_table(out / name / "catalog.parquet", columns=["id", "frame_index", "sha256"]).to_pylist()
    return {"seconds": seconds, "write_s": info["timings"]["write_s"], "opens": stats.videos,
            "decoded_per_kept": stats.decoded_per_kept, "seeks": stats.seeks, "kept": stats.frames_kept,
            "shards": len(info["shards"]), "frames": {r["id"]: (r["frame_index"], r["sha256"]) for r in rows}}


def case_build(args) -> int:
    from builders.plan import estimate_stored_bytes

    scratch = args.scratch or Path(tempfile.gettempdir()) / "bench_ego4d_build"
    t = time.perf_counter()
    make_corpus(scratch, args.videos, args.minutes, args.width, args.height)
    candidates = args.videos * len(range(0, round(args.minutes * 60) * 1000, 5000))
    size = args.size or candidates * 2 // 5
    # ego-241k: ~25 shards of 1 GB. The same number here, from the planner's own estimate per frame.
    shard_mb = size / args.shards * estimate_stored_bytes([], scratch, MAX_SIDE) / 1e6
    print(f"corpus: {args.videos} videos x {args.minutes:g} min, {args.width}x{args.height}, GOP "
          f"{'/'.join(map(str, GOPS))} ({time.perf_counter() - t:.0f} s); {candidates} candidates at 0.2 fps; "
          f"builds of --size {size} with --workers 1, {shard_mb:.2f} MB shards; fastest of {args.repeat}\n")
    rank_recipe = scratch / "ego-241k-rank-order.toml"
    rank_recipe.write_text('name = "ego-241k-rank-order"\ntype = "Ego"\nprovenance = "bench_ego4d.py: ego-241k '
                           'with shards cut in rank order (the layout before grouping)"\n[[components]]\n'
                           'source = "ego4d"\ncount = 241690\noptions = { group_by_video = false }\n')
    runs: dict[str, list[dict]] = {"today (rank order)": [], "grouped by video": []}
    for _ in range(args.repeat):
        runs["today (rank order)"].append(build_once(scratch, str(rank_recipe), "rank", size, shard_mb))
        runs["grouped by video"].append(build_once(scratch, "ego-241k", "grouped", size, shard_mb))
    best_of = {k: min(v, key=lambda r: r["seconds"]) for k, v in runs.items()}
    print(f"{'layout':20} {'shards':>6} {'kept':>5} {'build s':>8} {'write s':>8} {'opens':>6} {'seeks':>6} "
          f"{'decoded/kept':>12}")
    for label, r in best_of.items():
        print(f"{label:20} {r['shards']:>6} {r['kept']:>5} {r['seconds']:>8.2f} {r['write_s']:>8.2f} "
              f"{r['opens']:>6} {r['seeks']:>6} {r['decoded_per_kept']:>12.1f}")
    today, grouped = best_of.values()
    same = today["frames"] == grouped["frames"]
    ratio = today["seconds"] / grouped["seconds"]
    print(f"\nsame frames (frame index + sha256 per id, {len(today['frames'])} ids): {'yes' if same else 'NO'}")
    print(f"whole build: {ratio:.2f}x faster grouped ({today['opens'] / grouped['opens']:.1f}x fewer opens); "
          f"writing stage {today['write_s'] / grouped['write_s']:.2f}x; target >= 2x: "
          f"{'met' if ratio >= 2 and same else 'NOT met'}")
    return 0 if same else 1


# ----------------------------------------------------------------------------------------- mixing

def synthetic_candidates(videos: int, seed: int = 0):
    """Ego4D-like candidates from metadata alone: `videos` videos of 1-120 min (log-normal, mean ~23 min),
    t = 0, 5, 10, ... s. Nothing is decoded in this case, so no video files exist."""
    from builders.records import Record

    rng = np.random.default_rng(seed)
    minutes = np.clip(rng.lognormal(np.log(17.0), 0.8, videos), 1, 120)
    for v, m in enumerate(minutes):
        uid = f"{v:08x}-synthetic"
        for t_ms in range(0, int(m * 60_000), 5000):
            yield Record(id=f"ego4d/{uid}/{t_ms}", source="ego4d", source_split="full_scale",
                         source_path=f"ego4d/v1/full_scale/{uid}.mp4", video_uid=uid)


def write_layout(folder: Path, shards: list, order: str) -> list[str]:
    """Shards as the shard task writes them: members in plan order ("plan"; what the reader yields for
    a rank-order shard) or grouped by video ("video": reader order of a grouped shard written as it
    comes) or in shard_task.write_order ("shuffled": what the shard task does for a grouped plan)."""
    from builders.shard_task import write_order
    from builders.shards import ShardWriter

    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    paths, first = [], 0
    for i, shard in enumerate(shards):
        path = folder / f"{i:06d}.tar"
        writer = ShardWriter(path)
        keyed = [(first + j, rec) for j, rec in enumerate(shard)]
        if order == "shuffled":
            keyed.sort(key=lambda kr: write_order(kr[1].id))
        for key, rec in keyed:
            writer.add(f"{key:09d}", b"\xff", json.dumps({"id": rec.id, "video_uid": rec.video_uid}).encode())
        first += len(shard)
        writer.finish()
        paths.append(str(path))
    return paths


def distinct_fraction(shards: list[str], open_shards: int, buffer: int, windows: int = 20) -> float:
    from slotmim.config import load_preset
    from slotmim.loader import StreamPlan, TwoViewStream

    cfg = load_preset("cpu-smoke")
    cfg.train.open_shards, cfg.train.shuffle_buffer = open_shards, buffer
    stream = TwoViewStream(shards, cfg, 1, 1, 0, 1, StreamPlan(epoch=0))
    stream._tar_errors = 0
    samples = stream._shuffled(stream._raw_samples(0, 1), __import__("random").Random("bench"))
    fractions = []
    for _ in range(windows):
        uids = {json.loads(next(samples)["json"])["video_uid"] for _ in range(1000)}
        fractions.append(len(uids) / 1000)
    return float(np.mean(fractions))


def case_mixing(args) -> int:
    from builders import sampling
    from builders.plan import Plan
    from builders.sources import get_source

    scratch = args.scratch or Path(tempfile.gettempdir()) / "bench_ego4d_mixing"
    scale = args.scale
    videos, count = round(9_600 * scale), round(241_690 * scale)
    ranked, offered = sampling.select(synthetic_candidates(videos), 0, count)
    layouts = {}
    for label, group, order in (("today (rank order)", False, "plan"), ("grouped, video runs", True, "video"),
                                ("grouped, shuffled", True, "shuffled")):
        plan = Plan("ego-241k", scratch, {"ego4d": get_source("ego4d", {"group_by_video": group})},
                    list(ranked.records))
        plan.lay_out(MAX_SIDE, 1000 * scale)
        layouts[label] = write_layout(scratch / order, plan.shards, order)
    per_video = {}
    for rec in ranked.records:
        per_video[rec.video_uid] = per_video.get(rec.video_uid, 0) + 1
    print(f"{videos} videos, {offered:,} candidates, {count:,} sampled ({count / len(per_video):.1f} per video), "
          f"{len(layouts['grouped, shuffled'])} shards of {1000 * scale:g} MB (est.)\n")
    print(f"{'layout':20} {'open_shards':>11} {'shuffle_buffer':>14} {'distinct videos / 1,000 samples':>32}")
    for label, shards in layouts.items():
        for open_shards, buffer in args.settings:
            if not label.endswith("shuffled") and (open_shards, buffer) not in ((1, 1000), (16, 1000)):
                continue
            frac = distinct_fraction(shards, open_shards, buffer)
            print(f"{label:20} {open_shards:>11} {buffer:>14} {frac:>32.3f}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", choices=("extract", "build", "mixing"), default="extract")
    ap.add_argument("--minutes", type=float, default=None,
                    help="length of each test video [extract: 4, build: 3]")
    ap.add_argument("--repeat", type=int, default=None, help="runs per measurement; the fastest counts [3; build 1]")
    ap.add_argument("--scratch", type=Path, default=None, help="where videos and outputs go (kept)")
    ap.add_argument("--videos", type=int, default=42, help="build: videos in the corpus")
    ap.add_argument("--width", type=int, default=320, help="build: video width")
    ap.add_argument("--height", type=int, default=180, help="build: video height")
    ap.add_argument("--size", type=int, default=0, help="build: frames kept (default: 2/5 of the candidates)")
    ap.add_argument("--shards", type=int, default=25, help="build: about this many shards (ego-241k: ~25)")
    ap.add_argument("--scale", type=float, default=0.1, help="mixing: fraction of Ego4D / ego-241k simulated")
    args = ap.parse_args()
    if args.case == "build":
        args.minutes = args.minutes or 3.0
        args.repeat = args.repeat or 1
        return case_build(args)
    if args.case == "mixing":
        args.settings = [(1, 1000), (4, 1000), (8, 1000), (16, 1000), (32, 1000), (1, 5000)]
        return case_mixing(args)
    args.minutes = args.minutes or 4.0
    args.repeat = args.repeat or 3
    if shutil.which("ffmpeg") is None:
        print("ffmpeg not found: apt-get install -y ffmpeg", file=sys.stderr)
        return 2
    version = subprocess.run(["ffmpeg", "-version"], capture_output=True, text=True).stdout.split("\n")[0]
    import av
    scratch = args.scratch or Path(tempfile.gettempdir()) / "bench_ego4d"
    specs = make_tree(scratch, args.minutes)
    root = scratch / "ego4d"
    src = get_source("ego4d")
    src.check(root, ["full_scale"])
    candidates = list(src.records(root, ["full_scale"]))
    print(f"{version}; PyAV {av.__version__} (FFmpeg {'.'.join(map(str, av.library_versions['libavcodec']))} "
          f"libavcodec); repeats: {args.repeat}, fastest counts\n")
    verdicts = []
    for gop, spec in specs.items():
        video = root / "v1" / "full_scale" / f"{spec.video_uid}.mp4"
        recs = [r for r in candidates if r.video_uid == spec.video_uid]
        ranked = [r for _, _, r in sampling.ranked(recs, 0)]
        cases = {"all": recs, "tenth": ranked[:max(1, len(recs) // 10)]}
        seconds_of_video = spec.num_frames / spec.fps
        print(f"GOP {gop}: {seconds_of_video:.0f} s of 960x540 at 30 fps = {spec.num_frames} frames, "
              f"{len(recs)} frames at 0.2 fps, {video.stat().st_size / 1e6:.0f} MB")
        print(f"  {'case':6} {'kept':>4} {'ours s':>8} {'ffmpeg fps=0.2 s':>17} {'ffmpeg select s':>16} "
              f"{'vs fps=0.2':>10} {'vs select':>9} {'decoded/kept ours':>18} {'ffmpeg':>7}")
        fps_dir = scratch / "out" / "ffmpeg-fps" / f"{gop}"
        fps_s = best(lambda: run_ffmpeg(video, f"fps=0.2,scale=-2:{MAX_SIDE}", fps_dir), args.repeat)[0]
        fps_codes = [barcode_of(p) for p in sorted(fps_dir.glob("*.jpg"))]
        for case, records in cases.items():
            ours_dir = scratch / "out" / "ours" / f"{gop}-{case}"
            ours_s, ours = best(lambda: run_ours(src, root, records, ours_dir), args.repeat)
            stats = ours[1]["stats"]
            indices = sorted(set(ours[1]["taken"].values()))
            select = "select='" + "+".join(f"eq(n\\,{i})" for i in indices) + f"',scale=-2:{MAX_SIDE}"
            sel_dir = scratch / "out" / "ffmpeg-select" / f"{gop}-{case}"
            sel_s = best(lambda: run_ffmpeg(video, select, sel_dir), args.repeat)[0]
            # Same frames? Ours: barcode == recorded frame index; ffmpeg select: the same indices in order.
            ours_ok = all(barcode_of(p) == int(p.stem) for p in sorted(ours_dir.glob("*.jpg")))
            same = ours_ok and [barcode_of(p) for p in sorted(sel_dir.glob("*.jpg"))] == indices
            print(f"  {case:6} {stats.frames_kept:>4} {ours_s:>8.2f} {fps_s:>17.2f} {sel_s:>16.2f} "
                  f"{fps_s / ours_s:>9.1f}x {sel_s / ours_s:>8.1f}x {stats.decoded_per_kept:>18.1f} "
                  f"{spec.num_frames / stats.frames_kept:>7.0f}")
            print(f"  {'':6} {seconds_of_video / ours_s:.0f}x realtime; {stats.seeks} seeks; frame table "
                  f"{stats.table_s * 1000:.0f} ms ({', '.join(stats.table_origin)}); same frames as the rule "
                  f"and as ffmpeg select: {'yes' if same else 'NO'}")
            if case == "all":
                print(f"  {'':6} ffmpeg fps=0.2 wrote {len(fps_codes)} frames; equal to ours (first frame >= t): "
                      f"{'yes' if fps_codes == indices else 'no'} (first ones: {fps_codes[:5]} vs {indices[:5]})")
            need = {(30, "all"): 3.0, (30, "tenth"): 10.0, (250, "all"): 1.0, (250, "tenth"): 1.0}[(gop, case)]
            verdicts.append((f"GOP {gop} {case}", fps_s / ours_s, need, same))
        index_s, demux_s, frames = table_cost(video, args.repeat)
        print(f"  frame table of {frames} frames: from FFmpeg's index + ctts {index_s * 1000:.1f} ms, by demuxing "
              f"every packet {demux_s * 1000:.1f} ms ({demux_s / index_s:.0f}x)")
        mt_s = best(lambda: run_ffmpeg(video, f"fps=0.2,scale=-2:{MAX_SIDE}", fps_dir, threads=None), args.repeat)[0]
        print(f"  (ffmpeg fps=0.2 with its default threads: {mt_s:.2f} s)\n")
    print("targets (speed-up vs ffmpeg fps=0.2, single-threaded):")
    for name, ratio, need, same in verdicts:
        print(f"  {name:14} {ratio:6.1f}x  (needs >= {need:g}x)  {'ok' if ratio >= need and same else 'MISSED'}")
    return 0 if all(r >= n and s for _, r, n, s in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
