"""evals.results: result files (arrays and paths converted) and the method inferred from them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evals.results import collect_result_files, infer_method, write_result


def test_write_result_converts_arrays_and_paths(tmp_path):
    path = write_result(tmp_path / "r.json", "kbar", [], details={"where": Path("/data/x"), "one": np.array([2.5])})
    assert json.loads(path.read_text())["details"] == {"where": "/data/x", "one": 2.5}
    with pytest.raises(TypeError) as info:
        write_result(tmp_path / "s.json", "kbar", [], details={"tags": {"a"}})
    assert str(info.value) == "not JSON serialisable: set"


def test_infer_method_and_result_files(tmp_path):
    # never a guess from the file name (issue 24: DINO's and iBOT's files are both checkpoint.pth)
    assert infer_method({"kind": "timm", "weights": "/w/dino_vitb16.pth"}) == "unknown"
    assert infer_method({"kind": "timm", "weights": "/w/checkpoint.pth", "method": "ibot"}) == "ibot"
    assert infer_method({"kind": "timm", "weights": None}) == "random-init"
    (tmp_path / "sub").mkdir()
    for name in ("a.json", "sub/b.jsonl", "sub/c.txt"):
        (tmp_path / name).write_text("{}")
    assert collect_result_files([tmp_path / "a.json", tmp_path / "sub"]) == [tmp_path / "a.json",
                                                                             tmp_path / "sub" / "b.jsonl"]
