"""evals.manipulation.features: the demo-token cache (stale files, progress from the cache, no temporary file
left after a failure)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evals.manipulation import features
from tests.helpers.metaworld_demos import TASK, tiny_demo_catalog


@pytest.fixture(autouse=True)
def one_torch_thread():
    from evals.encoder import torch_threads

    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from evals.manipulation.demos import read_demos

    return read_demos(tiny_demo_catalog(tmp_path_factory), [TASK], 1)[TASK]


@pytest.fixture(scope="module")
def encoder():
    from evals.encoders import load_encoder

    return load_encoder("timm:vit_tiny_patch16_224", img_size=32)


def test_demo_token_cache(demos, encoder, tmp_path):
    path = features.cache_path(encoder, demos, tmp_path, False)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.zeros((3, 2, 2), dtype=np.float16))  # a stale file of another length: recomputed
    seen = []
    tokens, info = features.demo_tokens(encoder, demos, tmp_path, batch_size=64,
                                        progress=lambda done, total: seen.append((done, total)))
    assert info["cached"] is False and tokens.shape == (len(demos), 1 + 4, 192)
    assert seen == [(len(demos), len(demos))] and np.load(path).shape == tuple(tokens.shape)
    seen.clear()
    again, info = features.demo_tokens(encoder, demos, tmp_path, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(len(demos), len(demos))] and torch.equal(again, tokens)  # read from the cache


def test_demo_token_cache_failure_leaves_no_temporary_file(demos, encoder, tmp_path, monkeypatch):
    calls = []
    original = features.encode_frames

    def fails_second_time(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("device lost")
        return original(*args, **kwargs)

    monkeypatch.setattr(features, "encode_frames", fails_second_time)
    with pytest.raises(RuntimeError, match="device lost"):
        features.demo_tokens(encoder, demos, tmp_path, batch_size=16)
    assert len(calls) == 2 and [p.name for p in tmp_path.iterdir()] == []
