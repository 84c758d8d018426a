"""viewer.results: the results page's formatting and loading edge cases."""

from __future__ import annotations

import pytest
from PIL import Image


def test_results_fmt_span_and_picture_cap(tmp_path, monkeypatch):
    from viewer import results

    assert results._fmt(None) == "–" and results._fmt({"n": 0}) == "–"
    assert results._fmt({"n": 1, "mean": 41.04, "unit": "percent"}) == "41.0"
    pts = [{"objectness": 3.0, "success": 5.0, "success_std": 0.0, "seeds": 1, "method": "m",
            "pretrain_dataset": d} for d in ("a", "b")]
    svg = results._scatter_svg(pts, float("nan"), "jaccard", "success_rate")
    # All points equal: the span is widened by one each side, so they sit in the middle of the plot.
    assert svg["r"] is None and [t["text"] for t in svg["xticks"]] == ["1.8", "2.4", "3.0", "3.6", "4.2"]
    assert svg["dots"][0]["cx"] == pytest.approx(56 + 0.5 * (780 - 56 - 180))
    for i in range(4):
        Image.new("RGB", (2, 2)).save(tmp_path / f"p{i}.png")
    (tmp_path / "dir.png").mkdir()
    monkeypatch.setattr(results, "MAX_PICTURES", 3)
    assert [p.name for p in results.pictures(tmp_path)] == ["p0.png", "p1.png", "p2.png"]


def test_results_load_without_records_or_without_a_scatter(tmp_path):
    from viewer import results

    Image.new("RGB", (2, 2)).save(tmp_path / "only.png")
    got = results.load(tmp_path)
    assert got["records"] == 0 and got["tables"] == [] and got["scatter"] is None
    assert [p["name"] for p in got["pictures"]] == ["only.png"]
    from evals.results import make_record, write_result

    write_result(tmp_path / "o.json", "objectness",
                 [make_record("objectness", "timm:vit", "jaccard", 40.0, method="slotmim",
                              pretrain_dataset="coco-plus", task="voc2012-val")])
    got = results.load(tmp_path)
    assert got["records"] == 1 and len(got["tables"]) == 1 and got["scatter"] is None
    assert got["tables"][0]["rows"][0]["cells"] == ["40.0"]


def test_results_folder_removed_while_the_server_runs(tmp_path, demo_build):
    """The page says what is wrong in one line (and lists nothing) instead of failing."""
    from starlette.testclient import TestClient

    from tests.helpers.serve_data import make_results
    from viewer import results
    from viewer.app import create_app

    res = make_results(tmp_path / "results")
    c = TestClient(create_app(demo_build.parent, res))
    assert "41.0" in c.get("/results").text
    for p in sorted(res.rglob("*"), reverse=True):
        p.rmdir() if p.is_dir() else p.unlink()
    res.rmdir()
    got = results.load(res)
    assert got["error"] == f"result path {res} does not exist; pass result JSON files or folders holding them"
    assert (got["records"], got["tables"], got["files"]) == (0, [], [])
    page = c.get("/results")
    assert page.status_code == 200 and f"result path {res} does not exist" in page.text and "41.0" not in page.text
