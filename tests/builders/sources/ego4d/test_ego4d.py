"""Ego4D at 0.2 fps: real H.264 MP4s written with PyAV whose frames carry their own index (a block
barcode), a raw tree in the Ego4D layout, frames read back from the built shards with webdataset.

Every stored frame is checked against the rule: for target t the frame taken is the first frame whose
presentation time is >= t. The truth comes from the frame times the generator used, not from the code
under test."""

from __future__ import annotations

import io
import json
import math
import random
import struct
from fractions import Fraction
from pathlib import Path

import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest
import webdataset as wds
from PIL import Image

from builders.sources.ego4d import candidate_times_ms
from builders.sources.ego4d.decode import ExtractStats, extract_frames, upright
from builders.sources.ego4d.frames import read_frame_table
from tests.helpers import run_cli
from tests.helpers.synthetic_video import (
    VideoSpec,
    corrupt_frame,
    read_barcode,
    write_audio_only,
    write_ego4d_tree,
    write_video,
)

TICKS = 90000  # the generator's time base: 1/90000 s


def _vfr_times() -> list[float]:
    rng = np.random.default_rng(7)
    steps = rng.uniform(0.01, 0.15, 160)  # ~13 s of irregular frames ...
    times = np.concatenate([[0.0], np.cumsum(steps)])
    tail = times[-1] + 7.0 + np.cumsum(rng.uniform(0.02, 0.06, 60))  # ... a 7 s hole, then more
    return [float(t) for t in np.concatenate([times, tail])]


SPECS = [
    VideoSpec("gop30-cfr", num_frames=1200, fps=30, gop=30),  # 40 s
    VideoSpec("gop250-bframes", num_frames=1200, fps=30, gop=250, bframes=3, preset="veryfast"),
    VideoSpec("gop12-25fps", num_frames=575, fps=25, gop=12, bframes=2, preset="veryfast"),  # 23 s
    VideoSpec("vfr", frame_times_s=_vfr_times(), gop=20, bframes=2, preset="veryfast"),
    VideoSpec("rotated", num_frames=600, rotation=90, in_metadata=False),  # probed, not in ego4d.json
    VideoSpec("truncated", num_frames=900, gop=30, truncate_at=0.55),
    VideoSpec("short", num_frames=90),  # 3 s: only t = 0
    VideoSpec("corrupt", num_frames=600, gop=30),  # its keyframe at 5 s is overwritten below
]
SPEC = {s.video_uid: s for s in SPECS}
V2_SPEC = VideoSpec("in-v2", num_frames=360, gop=60)  # 12 s, only in the v2 folder
AUDIO_ONLY_S = 12.0


def truth_ticks(spec: VideoSpec) -> list[int]:
    return [round(t * TICKS) for t in spec.times]


def expected_frame(spec: VideoSpec, target: Fraction) -> int | None:
    """The rule, from the generator's own frame times."""
    ticks = truth_ticks(spec)
    for i, tick in enumerate(ticks):
        if Fraction(tick - ticks[0], TICKS) >= target:
            return i
    return None


def frame_index_of(image: Image.Image, rotation_applied: int) -> int | None:
    """Undo the rotation the reader applied (the red marker must then be top-left) and read the code."""
    if rotation_applied:
        image = image.rotate(-rotation_applied, expand=True)
    return read_barcode(np.asarray(image.convert("RGB")))


@pytest.fixture(scope="module")
def ego_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ego_data")
    write_ego4d_tree(root, SPECS)
    videos = root / "ego4d" / "v1" / "full_scale"
    corrupt_frame(videos / "corrupt.mp4", 150)  # the keyframe at t = 5 s: its whole GOP is lost
    write_audio_only(videos / "audio-only.mp4", AUDIO_ONLY_S)
    (videos / "garbage.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(random.Random(1).randbytes(4000)))
    write_video(root / "ego4d" / "v2" / "full_scale" / "in-v2.mp4", V2_SPEC)
    write_video(root / "ego4d" / "v2" / "full_scale" / "short.mp4", SPEC["short"])  # in both: v2 wins
    meta_path = root / "ego4d" / "ego4d.json"
    meta = json.loads(meta_path.read_text())
    meta["videos"].append({"video_uid": "audio-only", "duration_sec": AUDIO_ONLY_S, "video_metadata": {"fps": None}})
    meta["videos"].append({"video_uid": "in-v2", "duration_sec": V2_SPEC.duration_s,
                           "video_metadata": {"fps": 30.0, "num_frames": 360}})
    meta["videos"].append({"video_uid": "not-downloaded", "duration_sec": 100.0, "video_metadata": {}})
    meta_path.write_text(json.dumps(meta))
    return root


def video_path(root: Path, uid: str) -> Path:
    return root / "ego4d" / ("v2" if uid == "in-v2" else "v1") / "full_scale" / f"{uid}.mp4"


# ----------------------------------------------------------------------------- extraction, no build

def test_frame_table_from_container_index_equals_demux(ego_root):
    import av

    for uid in ("gop30-cfr", "gop250-bframes", "gop12-25fps", "vfr", "rotated", "truncated"):
        path = video_path(ego_root, uid)
        tables = {}
        for source in ("index", "demux"):
            with av.open(str(path)) as c:
                tables[source] = read_frame_table(c, c.streams.video[0], path, source)
        fast, slow = tables["index"], tables["demux"]
        assert fast is not None and fast.origin == "container index", uid
        if uid == "truncated":  # demuxing stops at the cut; the index still knows every frame
            n = len(slow)
            assert len(fast) == len(SPEC[uid].times) > n and np.array_equal(fast.pts[:n], slow.pts)
            continue
        for name in ("pts", "decode_pos", "dts_by_decode", "end_by_decode", "key_decode_pos", "key_pts"):
            assert np.array_equal(getattr(fast, name), getattr(slow, name)), (uid, name)
        ticks = truth_ticks(SPEC[uid])
        assert (fast.pts - fast.pts[0]).tolist() == [t - ticks[0] for t in ticks], uid


@pytest.mark.parametrize("uid", ["gop30-cfr", "gop250-bframes", "gop12-25fps", "vfr", "rotated"])
@pytest.mark.parametrize("table_source", ["auto", "demux"])
def test_every_extracted_frame_is_the_one_the_rule_asks_for(ego_root, uid, table_source):
    spec = SPEC[uid]
    rng = random.Random(f"targets-{uid}")  # str seeds are hashed with SHA-512: the same cases in every process
    duration_ms = int(spec.duration_s * 1000)
    every_5s = [Fraction(ms, 1000) for ms in candidate_times_ms(spec.duration_s, 5000)]
    sparse = sorted({Fraction(rng.randrange(0, duration_ms + 2000), 1000) for _ in range(25)})
    exact_frames = [Fraction(round(t * TICKS), TICKS) for t in spec.times[::37]]  # t == a frame's time
    # neighbours: consecutive frames and small gaps, inside the reorder window of B-frames
    dense = [Fraction(round(spec.times[i] * TICKS), TICKS) for i in (100, 101, 102, 103, 105, 108, 124, 141, 142)]
    for targets in (every_5s, sparse, exact_frames, dense):
        stats = ExtractStats()
        results = list(extract_frames(video_path(ego_root, uid), targets, stats=stats, table_source=table_source))
        assert [r.target_s for r in results] == sorted(set(targets))
        for r in results:
            want = expected_frame(spec, r.target_s)
            if want is None:
                assert r.reject is not None and r.reject.reason == "past the last frame", r
                continue
            assert r.reject is None, (uid, r)
            assert r.frame_index == want, (uid, float(r.target_s), r.frame_index, want)
            ticks = truth_ticks(spec)
            assert r.frame_time_s == float(Fraction(ticks[want] - ticks[0], TICKS))
            assert Fraction(r.pts - ticks[0]) * r.time_base >= r.target_s  # exact, unlike the float
            assert frame_index_of(r.image, r.rotation) == want, (uid, float(r.target_s))
            assert r.rotation == (90 if uid == "rotated" else 0)
            assert r.image.size == ((spec.height, spec.width) if r.rotation else (spec.width, spec.height))
        assert stats.table_mismatches == 0 and stats.seeks_landed_early == 0


def test_vfr_hole_two_targets_share_the_next_frame(ego_root):
    spec = SPEC["vfr"]
    first_after_hole = next(i for i in range(1, len(spec.times)) if spec.times[i] - spec.times[i - 1] > 5)
    gap_start = spec.times[first_after_hole - 1]
    targets = [Fraction(math.ceil(gap_start * 1000) + 1000, 1000), Fraction(math.ceil(gap_start * 1000) + 6000, 1000)]
    got = list(extract_frames(video_path(ego_root, "vfr"), targets))
    assert [r.frame_index for r in got] == [first_after_hole, first_after_hole]
    assert all(frame_index_of(r.image, 0) == first_after_hole for r in got)


@pytest.mark.parametrize("uid,gop", [("gop30-cfr", 30), ("gop250-bframes", 250)])
def test_decodes_only_what_the_targets_need(ego_root, uid, gop):
    """Per target, frames decoded <= the cost of seeking to its keyframe (plus the reorder delay);
    every 5 s of a 30 fps video is 1 kept frame per 150."""
    import av

    path = video_path(ego_root, uid)
    with av.open(str(path)) as c:
        table = read_frame_table(c, c.streams.video[0], path)
    spec = SPEC[uid]
    rng = random.Random(3)
    targets = sorted({Fraction(rng.randrange(0, int(spec.duration_s * 1000)), 1000) for _ in range(12)})
    stats = ExtractStats()
    before = 0
    for r in extract_frames(path, targets, stats=stats):
        j = r.frame_index
        key_frame_index = int(np.searchsorted(table.pts, table.key_pts[table.keyframe_for(j)]))
        spent = stats.frames_decoded - before
        assert spent <= (j - key_frame_index + 1) + spec.bframes + 1, (float(r.target_s), spent)
        before = stats.frames_decoded
    every_5s = [Fraction(ms, 1000) for ms in candidate_times_ms(spec.duration_s, 5000)]
    stats = ExtractStats()
    assert all(r.reject is None for r in extract_frames(path, every_5s, stats=stats))
    total = len(spec.times)
    if gop == 30:  # every target is a keyframe: one frame decoded per frame kept
        assert stats.frames_decoded <= stats.frames_kept * (1 + spec.bframes)
    else:  # 250-frame GOPs: at most one GOP's worth per target, far below decoding everything
        assert stats.frames_decoded < total * 0.8


def test_truncated_video_keeps_the_frames_that_decode(ego_root):
    spec = SPEC["truncated"]
    targets = [Fraction(ms, 1000) for ms in candidate_times_ms(spec.duration_s, 2500)]
    results = list(extract_frames(video_path(ego_root, "truncated"), targets))
    kept = [r for r in results if r.reject is None]
    lost = [r for r in results if r.reject is not None]
    assert kept and lost
    assert all(r.reject.reason == "truncated video" for r in lost)
    assert max(r.target_s for r in kept) < min(r.target_s for r in lost)  # a prefix survives
    for r in kept:
        assert r.frame_index == expected_frame(spec, r.target_s) == frame_index_of(r.image, 0)


def test_corrupt_keyframe_rejects_its_gop_only(ego_root):
    spec = SPEC["corrupt"]
    targets = [Fraction(k, 2) for k in range(40)]  # every 0.5 s: 15 frames apart
    results = {r.target_s: r for r in extract_frames(video_path(ego_root, "corrupt"), targets)}
    assert results[Fraction(5)].reject is not None and results[Fraction(5)].reject.reason == "undecodable frame"
    for t, r in results.items():
        if r.reject is None:  # whatever is stored is exactly right
            assert r.frame_index == expected_frame(spec, t) == frame_index_of(r.image, 0)
        else:
            assert r.reject.reason == "undecodable frame" and 5 <= t < 6, (float(t), r.reject)
    assert sum(r.reject is None for r in results.values()) >= 37


def test_unusable_files_are_rejected_whole(ego_root, tmp_path):
    folder = ego_root / "ego4d" / "v1" / "full_scale"
    cases = {folder / "audio-only.mp4": "no video stream", folder / "garbage.mp4": "unreadable video",
             tmp_path / "absent.mp4": "missing file"}
    for path, reason in cases.items():
        got = list(extract_frames(path, [Fraction(0), Fraction(5)]))
        assert [r.reject.reason for r in got] == [reason, reason], path


def test_candidate_times():
    assert list(candidate_times_ms(3.0, 5000)) == [0]  # shorter than 5 s: its t = 0 frame
    assert list(candidate_times_ms(10.0, 5000)) == [0, 5000]  # t < duration, strictly
    assert list(candidate_times_ms(10.001, 5000)) == [0, 5000, 10000]
    assert list(candidate_times_ms(None, 5000)) == [0]


def test_upright_follows_ffmpeg_display_matrix_convention():
    img = Image.new("RGB", (4, 2))
    img.putpixel((0, 0), (255, 0, 0))
    for rotation, size, red_at in ((90, (2, 4), (0, 3)), (-90, (2, 4), (1, 0)), (180, (4, 2), (3, 1))):
        out, applied = upright(img, rotation)
        assert out.size == size and out.getpixel(red_at) == (255, 0, 0) and applied == rotation % 360


# --------------------------------------------------------------------------------------- the build

def expected_candidates() -> dict[str, int]:
    counts = {uid: len(candidate_times_ms(s.duration_s, 5000)) for uid, s in SPEC.items()}
    counts["in-v2"] = len(candidate_times_ms(V2_SPEC.duration_s, 5000))
    counts["audio-only"] = len(candidate_times_ms(AUDIO_ONLY_S, 5000))
    counts["garbage"] = 1  # cannot be probed: one candidate, so a build records why it was dropped
    return counts


@pytest.fixture(scope="module")
def ego_builds(ego_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("ego_catalogs")
    total = sum(expected_candidates().values())
    common = ["--data-root", str(ego_root), "--out", str(out), "--shard-size-mb", "0.05"]
    run_cli("build", "ego-241k", "--size", str(total), "--workers", "1", "--name", "all-w1", *common)
    run_cli("build", "ego-241k", "--size", str(total), "--workers", "2", "--name", "all-w2", *common)
    run_cli("build", "ego-241k", "--size", "20", "--workers", "2", "--name", "small", *common)
    run_cli("build", "ego-1.28m", "--size", "45", "--workers", "2", "--name", "mid-1.28m", *common)
    return out, total


def read_build(folder: Path) -> tuple[dict[str, dict], dict[str, dict]]:
    rows = {r["id"]: r for r in pq.read_table(folder / "catalog.parquet").to_pylist()}
    rejects = {r["id"]: r for r in pq.read_table(folder / "rejects.parquet").to_pylist()}
    return rows, rejects


def test_build_stores_exactly_the_frames_the_rule_asks_for(ego_builds):
    out, total = ego_builds
    folder = out / "all-w2"
    rows, rejects = read_build(folder)
    assert len(rows) + len(rejects) == total
    info = json.loads((folder / "build.json").read_text())
    assert info["sources"]["ego4d"]["offered"] == total and info["images"] == len(rows)
    assert len(info["shards"]) > 1
    by_key = {r["key"]: r for r in rows.values()}
    shards = sorted(str(p) for p in (folder / "shards").glob("*.tar"))
    seen = 0
    for sample in wds.WebDataset(shards, shardshuffle=False, empty_check=False):
        row = by_key[sample["__key__"]]
        side = json.loads(sample["json"])
        assert side["id"] == row["id"] and side["frame_index"] == row["frame_index"]
        uid, t_ms = row["id"].split("/")[1:]
        spec = V2_SPEC if uid == "in-v2" else SPEC[uid]
        target = Fraction(int(t_ms), 1000)
        assert row["video_uid"] == uid and row["source"] == "ego4d" and row["source_split"] == "full_scale"
        meta = json.loads(row["meta"])
        assert meta["target_time_s"] == float(target)
        want = expected_frame(spec, target)
        ticks = truth_ticks(spec)
        assert row["frame_index"] == want, row["id"]
        assert row["frame_time_s"] == float(Fraction(ticks[want] - ticks[0], TICKS))
        image = Image.open(io.BytesIO(sample["jpg"]))
        assert frame_index_of(image, meta.get("rotation_applied", 0)) == want, row["id"]
        if uid == "rotated":  # upright: 160x120 coded, displayed rotated by 90 degrees
            assert (row["width"], row["height"], row["orig_width"], row["orig_height"]) == (120, 160, 120, 160)
        seen += 1
    assert seen == len(rows)
    assert {r["source_path"] for r in rows.values() if r["video_uid"] == "short"} == {"ego4d/v2/full_scale/short.mp4"}
    assert sum(r["video_uid"] == "short" for r in rows.values()) == 1  # 3 s of video: the t = 0 frame


def test_build_rejects_with_reasons(ego_builds):
    out, _ = ego_builds
    _, rejects = read_build(out / "all-w2")
    reasons: dict[str, set[str]] = {}
    for rid, r in rejects.items():
        reasons.setdefault(r["reason"], set()).add(rid.split("/")[1])
    assert reasons.pop("no video stream") == {"audio-only"}
    assert sum(rid.startswith("ego4d/audio-only/") for rid in rejects) == len(candidate_times_ms(AUDIO_ONLY_S, 5000))
    assert reasons.pop("unreadable video") == {"garbage"}
    assert reasons.pop("truncated video") == {"truncated"}
    assert reasons.pop("undecodable frame") == {"corrupt"}
    assert "ego4d/corrupt/5000" in rejects
    assert not reasons, reasons  # nothing else was rejected
    assert all(r["detail"] for r in rejects.values())


def test_build_is_deterministic_across_worker_counts(ego_builds):
    out, _ = ego_builds
    con = duckdb.connect()
    cols = "id, video_uid, frame_time_s, frame_index, sha256, shard, key, \"offset\", size, meta"
    w1 = con.execute(f"SELECT {cols} FROM '{out / 'all-w1' / 'catalog.parquet'}' ORDER BY id").fetchall()
    w2 = con.execute(f"SELECT {cols} FROM '{out / 'all-w2' / 'catalog.parquet'}' ORDER BY id").fetchall()
    assert w1 == w2
    s1 = json.loads((out / "all-w1" / "build.json").read_text())["shards"]
    s2 = json.loads((out / "all-w2" / "build.json").read_text())["shards"]
    assert s1 == s2  # byte-identical shards


def test_subsets_nest_across_sizes_and_recipes(ego_builds):
    out, _ = ego_builds
    planned = {}
    for name in ("small", "mid-1.28m", "all-w1"):
        rows, rejects = read_build(out / name)
        planned[name] = set(rows) | set(rejects)
    assert len(planned["small"]) == 20 and len(planned["mid-1.28m"]) == 45
    assert planned["small"] < planned["mid-1.28m"] < planned["all-w1"]


def test_catalog_columns(ego_builds):
    out, _ = ego_builds
    cat = out / "all-w1" / "catalog.parquet"
    con = duckdb.connect()
    nulls = con.execute(f"SELECT count(*) FILTER (video_uid IS NULL OR frame_time_s IS NULL OR frame_index IS NULL), "
                        f"count(*) FILTER (label IS NOT NULL OR num_objects IS NOT NULL), count(*) "
                        f"FROM '{cat}'").fetchone()
    assert nulls[0] == 0 and nulls[1] == 0 and nulls[2] > 0
    per_video = dict(con.execute(f"SELECT video_uid, count(*) FROM '{cat}' GROUP BY 1").fetchall())
    assert per_video["gop30-cfr"] == 8 and per_video["in-v2"] == 3 and per_video["rotated"] == 4
    assert "not-downloaded" not in per_video  # listed in ego4d.json, absent on disk: not a candidate


# ---------------------------------------------------------------------------------- bad layouts

def _fail(tmp: Path, *args: str) -> str:
    proc = run_cli("build", *args, "--data-root", str(tmp), "--out", str(tmp / "out"), check=False)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, proc.stderr  # one line for a person
    return errors[0]


def test_layout_errors_are_one_line_exit_2(tmp_path, ego_root):
    message = _fail(tmp_path, "ego-241k")
    assert "ego4d" in message and "does not exist" in message
    (tmp_path / "ego4d").mkdir()
    assert "full_scale" in _fail(tmp_path, "ego-241k")
    (tmp_path / "ego4d" / "v1" / "full_scale").mkdir(parents=True)
    assert "no <video_uid>.mp4" in _fail(tmp_path, "ego-241k")
    write_video(tmp_path / "ego4d" / "v1" / "full_scale" / "one.mp4", VideoSpec("one", num_frames=10))
    assert "ego4d.json is missing" in _fail(tmp_path, "ego-241k")
    (tmp_path / "ego4d" / "ego4d.json").write_text("{not json")
    assert "cannot be read as JSON" in _fail(tmp_path, "ego-241k")
    (tmp_path / "ego4d" / "ego4d.json").write_text(json.dumps({"clips": []}))
    assert "no \"videos\" list" in _fail(tmp_path, "ego-241k")
    recipe = tmp_path / "ego-bad.toml"
    recipe.write_text('name = "ego-bad"\n[[components]]\nsource = "ego4d"\ncount = 5\n'
                      'options = { frame_interval_s = 0 }\n')
    assert "frame_interval_s" in _fail(ego_root, str(recipe))
    # too few frames for the full recipe: says how many there are and what to do
    assert "--size" in _fail(ego_root, "ego-241k")


def test_other_containers_fall_back_to_a_demuxed_table(ego_root, tmp_path):
    """Matroska has no MP4 sample tables: the table comes from demuxing, the frames are still exact."""
    import av

    src_path, mkv = video_path(ego_root, "gop12-25fps"), tmp_path / "gop12-25fps.mkv"
    with av.open(str(src_path)) as src, av.open(str(mkv), "w") as dst:
        out = dst.add_stream_from_template(src.streams.video[0])
        for packet in src.demux(src.streams.video[0]):
            if packet.dts is not None:
                packet.stream = out
                dst.mux(packet)
    spec = SPEC["gop12-25fps"]
    targets = [Fraction(ms, 1000) for ms in (0, 1234, 5000, 10000, 17777, 22000)]
    stats = ExtractStats()
    for r in extract_frames(mkv, targets, stats=stats):
        assert r.reject is None and frame_index_of(r.image, 0) == r.frame_index
        assert r.frame_index == expected_frame(spec, r.target_s)  # 25 fps: whole milliseconds
    assert dict(stats.table_origin) == {"demux": 1}


def test_serve_shows_a_video_s_kept_frames_on_a_time_line(ego_builds):
    """`builders serve`'s image page of a real Ego4D build: every kept frame of the video on the time line,
    in time order, and the frame's bytes as the catalog has them."""
    import hashlib

    from starlette.testclient import TestClient

    from viewer.app import create_app

    out, _ = ego_builds
    rows = pq.read_table(out / "all-w1" / "catalog.parquet").to_pylist()
    by_video: dict[str, list[dict]] = {}
    for r in rows:
        by_video.setdefault(r["video_uid"], []).append(r)
    uid, frames = max(by_video.items(), key=lambda kv: len(kv[1]))
    frames.sort(key=lambda r: (r["frame_time_s"], r["id"]))
    assert len(frames) >= 3
    c = TestClient(create_app(out))
    mid = frames[len(frames) // 2]
    page = c.get(f"/image/all-w1/{mid['id']}").text
    assert page.count("<circle cx=") == len(frames)
    titles = [f"{r['frame_time_s']:.3f} s: {r['id']}" for r in frames]
    positions = [page.index(t) for t in titles]
    assert positions == sorted(positions)  # left to right in time order
    assert f"{mid['frame_time_s']:.3f} s (frame {mid['frame_index']:,})" in page and uid in page
    body = c.get(f"/img/all-w1/{mid['id']}").content
    assert hashlib.sha256(body).hexdigest() == mid["sha256"]


def test_shards_group_frames_by_video_then_time_and_open_each_video_about_once(ego_builds, ego_root, tmp_path,
                                                                                monkeypatch):
    """The default layout (group_by_video) against rank order (group_by_video = false): the same frames,
    byte for byte, per id; keys run through each video in time order; far fewer opens."""
    from builders.build import BuildOptions, build
    from builders.sources.ego4d import Ego4D

    out, total = ego_builds
    rank_recipe = tmp_path / "ego-rank.toml"
    rank_recipe.write_text('name = "ego-rank"\ntype = "Ego"\nprovenance = "test"\n[[components]]\nsource = "ego4d"\n'
                           'count = 241690\noptions = { group_by_video = false }\n')
    opens = {}
    for name, recipe in (("grouped", "ego-241k"), ("rank", str(rank_recipe))):
        stats = ExtractStats()
        monkeypatch.setattr(Ego4D, "extract_stats", stats)  # summed over the serial build's readers
        info = build(BuildOptions(recipe=recipe, data_root=ego_root, out=tmp_path / "out", name=name, size=total,
                                  workers=1, shard_size_mb=0.5, check_leakage=False))
        opens[name] = (stats.videos, len(info["shards"]))
    grouped, _ = read_build(tmp_path / "out" / "grouped")
    rank, _ = read_build(tmp_path / "out" / "rank")
    cli = read_build(out / "all-w1")[0]  # the CLI's build, 0.05 MB shards: one frame each
    assert {i: r["sha256"] for i, r in cli.items()} == {i: r["sha256"] for i, r in grouped.items()}
    same = ("frame_index", "frame_time_s", "sha256", "width", "height", "meta")
    assert {i: tuple(r[c] for c in same) for i, r in grouped.items()} == {i: tuple(r[c] for c in same)
                                                                         for i, r in rank.items()}
    by_key = [grouped[i] for i in sorted(grouped, key=lambda i: grouped[i]["key"])]
    order = [(r["source_path"], int(r["id"].rsplit("/", 1)[1])) for r in by_key]
    assert order == sorted(order)
    videos = len({r["source_path"] for r in grouped.values()})
    shards_of = {}
    for r in grouped.values():
        shards_of.setdefault(r["source_path"], set()).add(r["shard"])
    assert sum(len(s) for s in shards_of.values()) <= videos + opens["grouped"][1] - 1  # only boundaries repeat
    assert opens["rank"][0] > opens["grouped"][0] and opens["grouped"][0] <= videos + opens["grouped"][1] + 3
    with pytest.raises(Exception, match="group_by_video = 'yes'"):
        from builders.sources import get_source
        get_source("ego4d", {"group_by_video": "yes"}).check(ego_root / "ego4d", ["full_scale"])


def test_fragmented_mp4_falls_back_to_a_demuxed_table(ego_root, tmp_path):
    """A fragmented MP4 (moov with mvex, samples in moof boxes): FFmpeg's index is built as fragments
    are read, so the container-index table is refused and the demuxed one gives the same exact frames."""
    import av

    src_path, frag = video_path(ego_root, "gop12-25fps"), tmp_path / "fragmented.mp4"
    with av.open(str(src_path)) as src, \
            av.open(str(frag), "w", format="mp4", options={"movflags": "frag_keyframe+empty_moov"}) as dst:
        out = dst.add_stream_from_template(src.streams.video[0])
        for packet in src.demux(src.streams.video[0]):
            if packet.dts is not None:
                packet.stream = out
                dst.mux(packet)
    with av.open(str(frag)) as c:
        assert read_frame_table(c, c.streams.video[0], frag, "index") is None
    spec = SPEC["gop12-25fps"]
    targets = [Fraction(ms, 1000) for ms in (0, 1234, 5000, 10000, 17777, 22000)]
    stats = ExtractStats()
    for r in extract_frames(frag, targets, stats=stats):
        assert r.reject is None and frame_index_of(r.image, 0) == r.frame_index
        assert r.frame_index == expected_frame(spec, r.target_s)
    assert dict(stats.table_origin) == {"demux": 1}


def _with_a_stale_ctts_first(boxes: list, grow: int) -> list:
    """A second ctts in front of the track's real one, saying pts = dts (no B-frames): this project's box
    reader takes the first, FFmpeg the last. Chunk offsets move by `grow` (the boxes added before mdat)."""
    out = []
    for kind, body in boxes:
        if kind == b"stbl":
            stale = []
            for child, data in body:
                if child == b"ctts":
                    (entries,) = struct.unpack_from(">I", data, 4)
                    samples = int(np.frombuffer(data, ">u4", entries * 2, 8)[::2].sum())
                    stale.append((b"ctts", b"\0\0\0\0" + struct.pack(">III", 1, samples, 0)))
                stale.append((child, data))
            out.append((kind, _with_a_stale_ctts_first(stale, grow)))
        elif kind in (b"stco", b"co64"):
            (entries,) = struct.unpack_from(">I", data := body, 4)
            dtype = ">u4" if kind == b"stco" else ">u8"
            offsets = np.frombuffer(data, dtype, entries, 8) + grow
            out.append((kind, data[:8] + offsets.astype(dtype).tobytes()))
        elif isinstance(body, list):
            out.append((kind, _with_a_stale_ctts_first(body, grow)))
        else:
            out.append((kind, body))
    return out


def test_a_frame_table_that_disagrees_with_the_demuxer_falls_back_to_demuxing(ego_root, tmp_path):
    """The ctts this project reads (the first) says pts = dts while FFmpeg's packets carry the B-frame
    offsets (of the last): the first packets disagree with the table, so it is refused and the demuxed
    table gives the exact frames."""
    import av

    from tests.helpers.mp4_boxes import parse_boxes, write_boxes

    src_path, edited = video_path(ego_root, "gop12-25fps"), tmp_path / "two-ctts.mp4"
    boxes = parse_boxes(src_path.read_bytes())
    assert [k for k, _ in boxes].index(b"moov") < [k for k, _ in boxes].index(b"mdat")
    edited.write_bytes(write_boxes(_with_a_stale_ctts_first(boxes, 24), large=False, zero_last=False))
    assert edited.stat().st_size == src_path.stat().st_size + 24  # one 24-byte box (one track)
    with av.open(str(edited)) as c:
        stream = c.streams.video[0]
        assert read_frame_table(c, stream, edited, "index") is None
    with av.open(str(edited)) as c:
        table = read_frame_table(c, c.streams.video[0], edited, "auto")
        assert table is not None and table.origin == "demux" and len(table) == SPEC["gop12-25fps"].num_frames
    spec = SPEC["gop12-25fps"]
    targets = [Fraction(ms, 1000) for ms in (0, 1234, 5000, 10000, 17777, 22000)]
    stats = ExtractStats()
    results = list(extract_frames(edited, targets, stats=stats))
    assert len(results) == len(targets)
    for r in results:
        assert r.reject is None and frame_index_of(r.image, 0) == r.frame_index
        assert r.frame_index == expected_frame(spec, r.target_s)
    assert dict(stats.table_origin) == {"demux": 1}


def test_a_video_without_a_decodable_codec_and_absurd_durations_are_bounded_rejects(tmp_path):
    """Issue 26 items 4 and 13: an MP4 whose sample description names no known codec (PyAV gives a stream
    whose codec_context is None) is an `unreadable video` reject on both paths, listed in ego4d.json or probed;
    a duration_sec of 1e9 for a 22 s video is not believed (the file is probed)."""
    specs = [VideoSpec("good", num_frames=300), VideoSpec("nocodec", num_frames=300),
             VideoSpec("nocodec-probed", num_frames=300, in_metadata=False),
             VideoSpec("huge", num_frames=660, meta_duration_s=1e9)]
    root = write_ego4d_tree(tmp_path / "data", specs)
    folder = root / "ego4d" / "v1" / "full_scale"
    for uid in ("nocodec", "nocodec-probed"):
        path = folder / f"{uid}.mp4"
        data = path.read_bytes()
        assert data.count(b"avc1") >= 1
        path.write_bytes(data.replace(b"avc1", b"zzzz"))
    expected = {"good": 2, "nocodec": 2, "nocodec-probed": 1, "huge": len(candidate_times_ms(22.0, 5000))}
    total = sum(expected.values())
    out = tmp_path / "out"
    proc = run_cli("build", "ego-241k", "--size", str(total), "--data-root", str(root), "--out", str(out),
                   "--workers", "1", check=False)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    rows, rejects = read_build(out / "ego-241k")
    assert len(rows) + len(rejects) == total
    per_video: dict[str, int] = {}
    for rid in [*rows, *rejects]:
        per_video[rid.split("/")[1]] = per_video.get(rid.split("/")[1], 0) + 1
    assert per_video == expected
    bad = {rid: r for rid, r in rejects.items() if rid.split("/")[1].startswith("nocodec")}
    assert len(bad) == 3 and all(r["reason"] == "unreadable video" and "no codec" in r["detail"]
                                 for r in bad.values()), bad
    assert not set(rejects) - set(bad)  # every frame of the good and the huge video is stored


def test_ego4d_durations_options_and_folders(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source
    from builders.sources.ego4d import _duration_of

    assert _duration_of({"duration_sec": 0, "video_metadata": {"mp4_duration_sec": float("nan"),
                                                               "video_duration_sec": 12.5}}) == 12.5
    assert _duration_of({"duration_sec": True, "video_metadata": {"num_frames": 300, "fps": 30}}) == 10.0
    assert _duration_of({"video_metadata": {"num_frames": 300, "fps": 0}}) is None
    with pytest.raises(LayoutError, match="unknown option 'interval'"):
        get_source("ego4d", {"interval": 5}).interval_ms
    src = get_source("ego4d")
    with pytest.raises(LayoutError, match="ego4d.json is missing"):
        src.durations(tmp_path)
    (tmp_path / "ego4d.json").write_text(json.dumps({"videos": [
        {"video_uid": "a", "duration_sec": 7.0}, {"video_uid": "a", "duration_sec": 9.0}, "junk", {"video_uid": 3}]}))
    assert get_source("ego4d").durations(tmp_path) == {"a": 7.0}
    folder = tmp_path / "v1" / "full_scale"
    (folder / "d.mp4").mkdir(parents=True)  # a folder named like a video is not one
    (folder / "b.txt").write_text("x")
    (folder / "c.MP4").write_bytes(b"x")
    assert get_source("ego4d").video_files(tmp_path) == {"c": ("v1", "c.MP4")}


def test_a_metadata_file_that_is_no_file_is_one_line(tmp_path):
    """ego4d.json as a folder, or v2/ego4d.json (the next place looked at) as a FIFO that would block the read."""
    import os

    from builders.records import LayoutError
    from builders.sources import get_source

    source = get_source("ego4d")
    assert source.metadata_path(tmp_path) is None
    (tmp_path / "v2").mkdir()
    os.mkfifo(tmp_path / "v2" / "ego4d.json")
    for path, kind in ((tmp_path / "v2" / "ego4d.json", "is a FIFO (named pipe), not a file"),
                       (tmp_path / "ego4d.json", "is a folder, not a file")):
        if kind.startswith("is a folder"):
            path.mkdir()
        with pytest.raises(LayoutError) as info:
            source.metadata_path(tmp_path)
        assert str(info.value) == (f"source 'ego4d': metadata file {path} {kind}; put the ego4d.json of your Ego4D "
                                   "download there")
