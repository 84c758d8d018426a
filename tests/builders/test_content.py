"""DetSoup: the five-source merge with LVIS-in-COCO+ counted once, exact cross-source duplicates
removed, near duplicates reported, the evaluation-leakage report and --decontaminate, nesting."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

from builders import content, hashing, plan
from builders.build import BuildOptions, build
from builders.cli import app
from builders.records import Record
from tests.helpers.sources_raw import write_world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_world(tmp_path_factory.mktemp("soup"))


@pytest.fixture(scope="module")
def soup(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    info = build(BuildOptions(recipe="detsoup", data_root=world.root, out=out, workers=2))
    return out, info


def ids(out: Path, name: str) -> set[str]:
    return set(pq.read_table(out / name / "catalog.parquet", columns=["id"]).column("id").to_pylist())


def test_counts_per_source(world, soup):
    out, info = soup
    s = info["sources"]
    planted = world.facts["planted"]
    assert s["imagenet"]["offered"] == 18 and s["coco"]["offered"] == 20
    assert s["openimages"]["offered"] == 7  # require_boxes: the boxable subset only
    assert s["objects365"]["offered"] == 10 and s["objects365"]["version"] == "v2"
    assert s["lvis"]["offered"] == 15
    # LVIS images already in COCO+ count once: removed as duplicates of coco (same file / COCO id).
    assert s["lvis"]["removed_as_duplicate_of"].get("coco") == planted["lvis_in_coco"]
    assert s["lvis"]["kept"] == 4  # the LVIS val images from COCO val2017
    # Two planted exact copies across sources; each pair keeps exactly one (the lower rank).
    kept = ids(out, "detsoup")
    for a, b in planted["exact"]:
        assert (a in kept) != (b in kept), (a, b)
    assert info["dedup"]["exact"]["removed"] == 2
    assert info["duplicates_removed"] == planted["lvis_in_coco"] + 2
    # One Objects365 entry has no file: a reject, not a crash.
    assert s["objects365"]["rejected"] == 1 and info["rejects"] == {"missing file": 1}
    assert info["images"] == 18 + 20 + 7 + 10 + 4 - 2 - 1 == len(kept)
    for name, e in s.items():
        assert e["kept"] == e["planned"] - e["rejected"], name
    rows = pq.read_table(out / "detsoup" / "duplicates.parquet").to_pylist()
    assert len(rows) == info["duplicates_removed"]
    assert {r["kind"] for r in rows} == {"same file", "exact"}
    # Each removed image leads to a kept one (an LVIS image removed as the COCO file, whose COCO
    # record may in turn be an exact copy of a lower-ranked Objects365 image).
    duplicate_of = {r["id"]: r["duplicate_of"] for r in rows}
    for r in rows:
        assert r["id"] not in kept
        target = r["duplicate_of"]
        while target in duplicate_of:
            target = duplicate_of[target]
        assert target in kept


def test_catalog_provenance(world, soup):
    out, _ = soup
    rows = pq.read_table(out / "detsoup" / "catalog.parquet").to_pylist()
    for r in rows:
        assert (world.root / r["source_path"]).is_file()
        assert r["id"].startswith(r["source"] + "/")
    by_id = {r["id"]: r for r in rows}
    lvis = [r for r in rows if r["source"] == "lvis"]
    assert {r["id"] for r in lvis} == set(world.facts["planted"]["lvis_val2017"])
    assert all(r["source_path"].startswith("coco/val2017/") and r["num_objects"] ==
               world.facts["lvis"][r["id"]]["num_objects"] for r in lvis)
    coco = {r["id"]: r["num_objects"] for r in rows if r["source"] == "coco"}
    assert coco == {k: v["num_objects"] for k, v in world.facts["coco"].items() if k in coco}
    assert len(coco) >= 19  # COCO+ less at most the one planted exact copy
    assert all(json.loads(by_id[i]["meta"])["objects365_version"] == "v2" for i in by_id if i.startswith("objects365/"))
    labels = {r["id"]: r["label"] for r in rows if r["source"] == "imagenet"}
    assert all(world.facts["imagenet_train"][k] == v for k, v in labels.items())


def test_leakage_report_and_warning(world, soup):
    out, info = soup
    leak = info["leakage"]
    sets = leak["eval_sets"]
    assert sets["coco-val2017"]["overlap"] == 4 and sets["coco-val2017"]["by_source"] == {"lvis": 4}
    assert sets["imagenet-val"]["overlap"] == 1 and sets["imagenet-val"]["by_source"] == {"openimages": 1}
    assert sets["voc2012-val"]["overlap"] == 0 and sets["voc2012-val"]["images"] == 4
    assert any("evaluation leakage" in w and "coco-val2017" in w for w in info["warnings"])
    rows = pq.read_table(out / "detsoup" / "leakage.parquet").to_pylist()
    assert {r["id"] for r in rows if r["eval_set"] == "coco-val2017"} == set(world.facts["planted"]["lvis_val2017"])
    leaked_oi = world.facts["planted"]["imagenet_val_leak"]
    assert [(r["id"], r["eval_path"]) for r in rows if r["eval_set"] == "imagenet-val"] == [leaked_oi]
    # `builders stats` shows the overlap table and the per-source dedup table.
    result = CliRunner().invoke(app, ["stats", "detsoup", "--out", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "overlap with evaluation sets" in result.output and "coco-val2017" in result.output
    assert "removed as duplicate of" in result.output and "coco 11" in result.output
    assert "objects365 (v2)" in result.output


def test_decontaminate_and_nesting(world, soup, tmp_path):
    out, info = soup
    clean = build(BuildOptions(recipe="detsoup", data_root=world.root, out=tmp_path, workers=1, decontaminate=True))
    assert clean["leakage"]["removed"] == 5 and clean["warnings"] == []
    assert clean["sources"]["lvis"]["kept"] == 0 and clean["sources"]["lvis"]["decontaminated"] == 4
    assert clean["images"] == info["images"] - 5
    assert ids(tmp_path, "detsoup") == (ids(out, "detsoup") - {r for r in ids(out, "detsoup") if r.startswith("lvis/")}
                                        - {world.facts["planted"]["imagenet_val_leak"][0]})
    # --size 20 is a subset of --size 40, both after dedup (rank-ordered decisions).
    small = build(BuildOptions(recipe="detsoup", data_root=world.root, out=tmp_path, name="s20", size=20, workers=1))
    big = build(BuildOptions(recipe="detsoup", data_root=world.root, out=tmp_path, name="s40", size=40, workers=1))
    assert ids(tmp_path, "s20") <= ids(tmp_path, "s40") <= ids(out, "detsoup")
    assert small["images"] <= 20 and big["images"] <= 40
    # Same-file removals are reported only for images that would have made the cut.
    assert small["sources"]["lvis"]["removed_as_duplicate_of"].get("coco", 0) <= \
        big["sources"]["lvis"]["removed_as_duplicate_of"].get("coco", 0) <= 11


def test_near_duplicates_report_then_remove(world, tmp_path):
    rep = build(BuildOptions(recipe="detsoup", data_root=world.root, out=tmp_path, name="nr", workers=1,
                             near_duplicates="report", check_leakage=False))
    a, b = world.facts["planted"]["near"]
    pairs = pq.read_table(tmp_path / "nr" / "near_duplicates.parquet").to_pylist()
    assert any({p["id"], p["other_id"]} == {a, b} and p["cross_source"] for p in pairs), pairs
    assert rep["dedup"]["near"]["removed"] == 0 and {a, b} <= ids(tmp_path, "nr")
    rem = build(BuildOptions(recipe="detsoup", data_root=world.root, out=tmp_path, name="nx", workers=1,
                             near_duplicates="remove", check_leakage=False))
    kept = ids(tmp_path, "nx")
    assert (a in kept) != (b in kept) and rem["dedup"]["near"]["removed"] >= 1
    assert rem["images"] == rep["images"] - rem["dedup"]["near"]["removed"]


def test_cc_leakage_into_voc(world, tmp_path):
    info = build(BuildOptions(recipe="cc-241k", data_root=world.root, out=tmp_path, size=9, workers=1))
    assert info["leakage"]["eval_sets"]["voc2012-val"]["overlap"] == 1
    assert info["leakage"]["eval_sets"]["voc2012-val"]["by_source"] == {"cc12m": 1}
    rows = pq.read_table(tmp_path / "cc-241k" / "leakage.parquet").to_pylist()
    assert [r["eval_path"] for r in rows] == [world.facts["planted"]["voc_leak"]]


def test_pixel_hash_catches_metadata_only_copies(world, tmp_path):
    """exact = "pixels": a PNG of a JPEG's decoded pixels is the same image; bytes differ."""
    import io
    import shutil

    from PIL import Image

    root = tmp_path / "data"
    shutil.copytree(world.root / "imagenet", root / "imagenet")
    (root / "openimages" / "train").mkdir(parents=True)
    src = sorted((root / "imagenet" / "train").rglob("*.JPEG"))[0]
    buf = io.BytesIO()
    Image.open(src).convert("RGB").save(buf, format="PNG")
    (root / "openimages" / "train" / "00000000000000aa.jpg").write_bytes(buf.getvalue())
    for kind, removed in (("bytes", 0), ("pixels", 1)):
        recipe = tmp_path / f"{kind}.toml"
        recipe.write_text(f'name = "px-{kind}"\n[[components]]\nsource = "imagenet"\ncount = "all"\n'
                          f'[[components]]\nsource = "openimages"\ncount = "all"\n[dedup]\nexact = "{kind}"\n')
        info = build(BuildOptions(recipe=str(recipe), data_root=root, out=tmp_path, workers=1, check_leakage=False))
        assert info["dedup"]["exact"]["removed"] == removed, kind


def test_bad_dedup_table_is_a_clean_error(tmp_path):
    recipe = tmp_path / "bad.toml"
    recipe.write_text('name = "bad"\n[[components]]\nsource = "imagenet"\n[dedup]\nexact = "md5"\n')
    result = CliRunner().invoke(app, ["build", str(recipe), "--data-root", str(tmp_path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "dedup exact: expected one of 'off', 'bytes', 'pixels', got 'md5'" in result.output


# ---------------------------------------------------------------------------------------- units

def test_near_pairs_match_brute_force():
    rng = np.random.default_rng(0)
    base = rng.integers(0, 2**63, 300, dtype=np.int64).astype(np.uint64)
    flips = (np.uint64(1) << rng.integers(0, 64, 300).astype(np.uint64)) | \
        (np.uint64(1) << rng.integers(0, 64, 300).astype(np.uint64))
    hashes = np.concatenate([base, base[:100] ^ flips[:100], np.zeros(5, np.uint64)])
    for t in (0, 2, 3, 5):
        got = content.near_pairs(hashes, t, max_group=7)
        d = np.bitwise_count(hashes[:, None] ^ hashes[None, :])
        want = [(i, j, int(d[i, j])) for i in range(len(hashes)) for j in range(i + 1, len(hashes)) if d[i, j] <= t]
        assert got == want, t


def test_merge_components_priority_and_same_id():
    from builders.sampling import Ranked

    def rec(i, source, path):
        return Record(id=f"{source}/{i}", source=source, source_split="s", source_path=path)

    def ranked(*items):
        return Ranked(np.array([r for r, _ in items], dtype=np.uint64), [x for _, x in items])
    coco = ranked((1, rec(1, "coco", "coco/a.jpg")), (5, rec(2, "coco", "coco/b.jpg")))
    lvis = ranked((0, rec(1, "lvis", "coco/a.jpg")), (3, rec(3, "lvis", "coco/c.jpg")))
    unique, removed = plan.merge_components([coco, lvis, coco])
    assert [r.id for r in unique.records] == ["coco/1", "lvis/3", "coco/2"]
    assert unique.ranks.tolist() == [1, 3, 5]
    assert [(rank, r["id"], r["duplicate_of"]) for rank, r in removed] == [(0, "lvis/1", "coco/1")]


def test_select_matches_reference_ranking():
    from builders import sampling
    recs = [Record(id=f"x/{i}", source="x", source_split="a", source_path=f"x/{i}") for i in range(3000)]
    ref = sampling.ranked(recs, 5)
    for count in (None, 100):
        got, offered = sampling.select(iter(recs), 5, count)
        want = ref if count is None else ref[:count]
        assert offered == 3000 and [r.id for r in got.records] == [t[1] for t in want]
        assert got.ranks.tolist() == [t[0] for t in want]
    twice, _ = sampling.select(iter(recs[:10] + recs[:10]), 5, None)  # equal ranks: ordered by id
    assert [r.id for r in twice.records][::2] == [t[1] for t in sampling.ranked(recs[:10], 5)]


def test_hash_pool_matches_inline_and_uses_cache(world, tmp_path):
    from builders.sources import get_source
    src = get_source("imagenet")
    recs = list(src.records(world.root / "imagenet", ["train"]))
    cache = tmp_path / "cache.parquet"
    pooled = hashing.compute_hashes(recs, {"imagenet": src}, world.root, (True, False, True), 2, cache, chunk=5,
                                  min_pool=0)
    inline = hashing.compute_hashes(recs, {"imagenet": src}, world.root, (True, False, True), 1, None)
    assert pooled == inline and all(v[4] is not None and v[6] is not None for v in pooled.values())
    cached = hashing.read_cache(cache)
    assert set(cached) == {r.id for r in recs}
    # A cached row is used only while the file's size and mtime match.
    victim = world.root / recs[0].source_path
    import hashlib
    assert hashing.column(pooled, "sha256").get(recs[0].id) == hashlib.sha256(victim.read_bytes()).digest()


def test_serve_shows_duplicate_and_leakage_pairs(world, soup):
    """`builders serve` over the real DetSoup build: the stats page's dedup/overlap tables, duplicate pairs
    (the kept copy as a thumbnail, the removed one by provenance), leakage pairs, and the image page's report rows."""
    import html
    import re
    from urllib.parse import quote

    from starlette.testclient import TestClient

    from viewer.app import create_app

    out, info = soup
    c = TestClient(create_app(out))
    page = c.get("/catalog/detsoup").text
    assert "coco 11" in page and "coco-val2017" in page and "objects365 (v2)" in page
    dups = pq.read_table(out / "detsoup" / "duplicates.parquet").to_pylist()
    kept = ids(out, "detsoup")
    assert dups and not any(d["id"] in kept for d in dups)
    page = c.get("/catalog/detsoup/pairs", params={"kind": "duplicates"}).text
    assert page.count('class="pair"') == len(dups)
    shown = [d for d in dups if d["duplicate_of"] in kept]  # a kept copy can itself be left out later
    assert shown and len(re.findall(r'<img src="/thumb/detsoup\?id=', page)) == len(shown)
    assert page.count('class="noimg">not stored') == 2 * len(dups) - len(shown)
    for d in dups:
        assert d["id"] in page and (f'/thumb/detsoup?id={quote(d["duplicate_of"], safe="")}' in page) == (d in shown)
    thumbs = re.findall(r'<img src="(/thumb/detsoup\?id=[^"]+)"', page)
    assert thumbs and all(c.get(html.unescape(u)).status_code == 200 for u in thumbs[:5])
    leaks = pq.read_table(out / "detsoup" / "leakage.parquet").to_pylist()
    page = c.get("/catalog/detsoup/pairs", params={"kind": "leakage"}).text
    assert page.count('class="pair"') == len(leaks) == 5
    for r in leaks:
        assert r["eval_path"] in page and f'/thumb/detsoup?id={quote(r["id"], safe="")}' in page
    lvis = world.facts["planted"]["lvis_val2017"][0]
    page = c.get(f"/image/detsoup/{lvis}").text
    assert "leakage naming this image" in page and "coco-val2017" in page


def test_build_command_prints_the_leakage_warning(world, soup, monkeypatch):
    """`builders build` turns the build's leakage warnings (here: the real DetSoup build's) into one line each."""
    import builders.build

    out, info = soup
    assert info["warnings"]
    seen = []

    def fake_build(opts, reporter):
        seen.append((opts.recipe, opts.check_leakage))
        return info

    monkeypatch.setattr(builders.build, "build", fake_build)
    result = CliRunner().invoke(app, ["build", "detsoup", "--data-root", str(world.root), "--out", str(out)],
                                env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert seen == [("detsoup", True)]
    lines = [ln for ln in result.output.splitlines() if ln.startswith("warning:")]
    assert len(lines) == len(info["warnings"]) and any("coco-val2017" in ln for ln in lines), result.output


def test_image_page_shows_open_images_boxes_with_class_names(world, soup):
    """Open Images rows: boxes from the split's box CSV (fractions of the image size -> pixels of the stored
    image), named by the class-descriptions file beside it."""
    import re

    from starlette.testclient import TestClient

    from viewer.app import create_app

    out, _ = soup
    rows = [r for r in pq.read_table(out / "detsoup" / "catalog.parquet").to_pylist() if r["source"] == "openimages"]
    c = TestClient(create_app(out))
    boxed = [r for r in rows if r["num_objects"]]
    assert boxed
    for row in boxed:
        page = c.get("/image/detsoup", params={"id": row["id"]}).text
        rects = re.findall(r'<rect x="([\d.]+)" y="([\d.]+)" width="([\d.]+)" height="([\d.]+)" stroke', page)
        assert len(rects) == row["num_objects"], row["id"]
        sx, sy = row["width"] / row["orig_width"], row["height"] / row["orig_height"]
        x, y, w, h = map(float, rects[0])
        want = (0.1 * row["orig_width"] * sx, 0.2 * row["orig_height"] * sy, 0.4 * row["orig_width"] * sx,
                0.4 * row["orig_height"] * sy)  # the CSV's XMin 0.1, XMax 0.5, YMin 0.2, YMax 0.6
        assert all(abs(a - b) < 0.06 for a, b in zip((x, y, w, h), want)), ((x, y, w, h), want)
        assert re.findall(r'class="boxlabel">([^<]+)<', page) == ["Person"] * row["num_objects"]
        assert "oidv6-train-annotations-bbox.csv" in page


def test_dedup_config_rejects_each_bad_option():
    from builders.content import DedupConfig, DedupError

    with pytest.raises(DedupError, match=r"unknown key 'exactly'"):
        DedupConfig.from_recipe({"exactly": "bytes"})
    with pytest.raises(DedupError, match=r"exact = 'sha1'"):
        DedupConfig.from_recipe({"exact": "sha1"})
    with pytest.raises(DedupError, match=r"near duplicates 'drop'"):
        DedupConfig.from_recipe({}, near="drop")
    with pytest.raises(DedupError, match=r"distance 17"):
        DedupConfig.from_recipe({"near_duplicates": "report"}, near_max_distance=17)
    cfg = DedupConfig.from_recipe({"exact": "pixels", "near_max_distance": 5}, near="remove")
    assert (cfg.exact, cfg.near_duplicates, cfg.near_max_distance, cfg.same_file) == ("pixels", "remove", 5, True)


def _rec(i: int, source: str) -> Record:
    return Record(id=f"{source}/{i}", source=source, source_split="train", source_path=f"{source}/{i}.jpg")


def test_exact_duplicates_counts_same_source_pairs_and_removes_cross_source_ones():
    from builders.content import exact_duplicates

    recs = [_rec(0, "a"), _rec(1, "a"), _rec(2, "b"), _rec(3, "b")]
    keys = {"a/0": b"k", "a/1": b"k", "b/2": b"k", "b/3": b"other"}
    removed, within = exact_duplicates(recs, keys)
    assert within == 1  # a/1 is a copy of a/0, same source: kept, counted
    assert [(r["id"], r["duplicate_of"]) for r in removed] == [("b/2", "a/0")]


def test_near_pairs_and_near_duplicates_edge_cases():
    from builders.content import near_duplicates, near_pairs

    assert near_pairs(np.array([5], np.uint64), 3) == []
    assert near_duplicates([_rec(0, "a"), _rec(1, "b")], {"a/0": 7}, 3, True) == ([], [])
    # b/1 is within reach of a/0 (1 bit) and of a/2; c/3 of b/1 only, but b/1 is already gone, and of a/2.
    recs = [_rec(0, "a"), _rec(1, "b"), _rec(2, "a"), _rec(3, "c")]
    ph = {"a/0": 0b0000, "b/1": 0b0001, "a/2": 0b0011, "c/3": 0b0111}
    rows, removed = near_duplicates(recs, ph, 1, True)
    pairs = {(r["id"], r["other_id"], r["distance"], r["cross_source"]) for r in rows}
    assert pairs == {("a/0", "b/1", 1, True), ("b/1", "a/2", 1, True), ("a/2", "c/3", 1, True)}
    assert [(r["id"], r["duplicate_of"]) for r in removed] == [("b/1", "a/0"), ("c/3", "a/2")]
    # Same source within reach: a row, never a removal.
    rows, removed = near_duplicates([_rec(0, "a"), _rec(1, "a")], {"a/0": 0, "a/1": 1}, 2, True)
    assert [(r["cross_source"], r["distance"]) for r in rows] == [(False, 1)] and removed == []


def test_near_duplicates_chain_where_the_first_partner_is_gone(tmp_path):
    from builders.content import near_duplicates

    # c/2's partners are a/0 (kept: 2 bits) ... and b/1 (removed first, 1 bit); partners are walked in rank
    # order, so c/2 goes as a duplicate of a/0 even though b/1 is nearer.
    recs = [_rec(0, "a"), _rec(1, "b"), _rec(2, "c")]
    ph = {"a/0": 0b00, "b/1": 0b01, "c/2": 0b11}
    _, removed = near_duplicates(recs, ph, 2, True)
    assert [(r["id"], r["duplicate_of"]) for r in removed] == [("b/1", "a/0"), ("c/2", "a/0")]
    # With b first in rank order: a/1 (partner b/0) goes; c/2's partners b/0 (kept) -> goes with b/0.
    recs = [_rec(0, "b"), _rec(1, "a"), _rec(2, "c")]
    ph = {"b/0": 0b00, "a/1": 0b01, "c/2": 0b11}
    rows, removed = near_duplicates(recs, ph, 2, False)
    assert len(rows) == 3 and removed == []


def test_eval_hashes_indexes_present_files_and_skips_unreadable_ones(tmp_path):
    import hashlib

    from builders.content import eval_hashes

    (tmp_path / "voc").mkdir()
    (tmp_path / "voc" / "a.jpg").write_bytes(b"one")
    (tmp_path / "voc" / "b.jpg").write_bytes(b"one")
    index = eval_hashes(tmp_path, {"voc2012-val": ["voc/a.jpg", "voc/b.jpg", "voc/gone.jpg"]}, 1, None)
    assert index == {hashlib.sha256(b"one").digest(): [("voc2012-val", "voc/a.jpg"), ("voc2012-val", "voc/b.jpg")]}
    assert eval_hashes(tmp_path, {}, 1, None) == {}


def test_content_check_names_the_sources_it_cannot_hash(tmp_path):
    from builders.content import DedupConfig, check
    from builders.plan import Plan
    from builders.sources import get_source

    folder = tmp_path / "imagenet" / "train" / "n01440764"
    folder.mkdir(parents=True)
    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (9, 9, 9)).save(buf, "JPEG")
    for name in ("a.JPEG", "b.JPEG"):
        (folder / name).write_bytes(buf.getvalue())
    recs = [Record(id=f"imagenet/train/{n}", source="imagenet", source_split="train",
                   source_path=f"imagenet/train/n01440764/{n}.JPEG") for n in "ab"]
    plan = Plan("r", tmp_path, {"imagenet": get_source("imagenet"), "kitchen": get_source("kitchen")}, recs)
    info = check(plan, DedupConfig(exact="bytes"), out_dir=tmp_path / "out", eval_cache=None, check_leakage=False,
                 decontaminate=False, workers=1)
    assert info["dedup"]["not_hashed"] == ["kitchen"]  # rendered frames have no file bytes to hash
    assert info["dedup"]["exact"]["same_source_pairs_kept"] == 1 and len(plan.records) == 2
