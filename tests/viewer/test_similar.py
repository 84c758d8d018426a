"""viewer.similar: features cached next to a catalog, cache files that do not load, an encoder that does not
load, and the neighbours of catalogs too small to have any (a real timm encoder, a few real demo rows)."""

from __future__ import annotations

import shutil
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from tests.helpers.serve_data import write_catalog
from viewer.similar import Similarity

SPEC = "timm:vit_tiny_patch16_224"


def _small_build(demo_build, folder, n: int):
    shutil.copytree(demo_build, folder)
    write_catalog(folder, pq.read_table(folder / "catalog.parquet").sort_by("id").slice(0, n))
    return folder


def _settled(sim: Similarity, *args, timeout: float = 300) -> dict:
    deadline = time.time() + timeout
    state = sim.state(*args)
    while not state["ready"] and not state["error"] and time.time() < deadline:
        time.sleep(0.1)
        state = sim.state(*args)
    return state


def test_cache_files_that_do_not_load_and_an_encoder_that_does_not(demo_build, tmp_path, caplog):
    build = _small_build(demo_build, tmp_path / "two", 2)
    spec = "timm:no_such_model_xyz"
    sim = Similarity([spec])
    why = f"EvalInputError: bad encoder spec {spec!r}: timm has no architecture 'no_such_model_xyz'"
    bad = Similarity.cache_path(build, spec, "g1")
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not an npz")
    with open(Similarity.cache_path(build, spec, "g2"), "wb") as f:  # features of the wrong shape
        np.savez(f, ids=np.asarray(["a", "b"]), features=np.zeros(2, np.float32))
    with caplog.at_level("WARNING", logger="viewer.similar"):
        for ident in ("g1", "g2"):
            state = _settled(sim, "two", ident, build, spec)
            assert state["ready"] is False and state["error"] == why, state
    assert any(m.startswith(f"{bad}: does not read (") and m.endswith("computing the features again")
               for m in caplog.messages)
    assert sim.state("two", "g1", build, spec)["error"] == state["error"]  # the error stays shown for a while


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_features_kept_in_memory_and_catalogs_too_small_for_neighbours(demo_build, tmp_path, caplog):
    one = _small_build(demo_build, tmp_path / "one", 1)
    (one / ".cache").write_text("a file where the cache folder would go")
    two = _small_build(demo_build, tmp_path / "two", 2)
    sim = Similarity([SPEC], threads=1)
    with caplog.at_level("WARNING", logger="viewer.similar"):
        assert _settled(sim, "one", "g", one, SPEC) == {"ready": True}
    assert any(m.startswith("features not cached on disk (") for m in caplog.messages)
    ids = pq.read_table(two / "catalog.parquet").column("id").to_pylist()
    assert sim.neighbours("one", "g", SPEC, ids[0]) == []  # the only image: no other to show
    assert sim.neighbours("one", "g", SPEC, "not-in-it") == []
    assert _settled(sim, "two", "g", two, SPEC) == {"ready": True}  # the encoder loaded once serves both
    (other, cos), = sim.neighbours("two", "g", SPEC, ids[0], k=5)
    assert other == ids[1] and -1.0 <= cos <= 1.0
    assert Similarity.cache_path(two, SPEC, "g").is_file() and not (one / ".cache").is_dir()
