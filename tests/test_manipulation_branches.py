"""Behaviour-cloning parts branch by branch: head counts and pooling widths, the policy MLP kinds, the
protocol config's checks, presets, the frame codec, the CLI without an encoder, and the demo-token cache
(stale cache files, progress from the cache, no temporary file left after a failure)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from evals.errors import EvalInputError
from evals.manipulation import features
from evals.manipulation.frames import FrameCodec
from evals.manipulation.policy import (
    AttentivePolicy,
    AttentivePooling,
    MAPPooling,
    default_num_heads,
    orthogonal_init,
)
from evals.manipulation.presets import load_preset
from evals.manipulation.train import ManipulationConfig, evaluation_points, rollout_threads
from tests.helpers.metaworld_demos import TASK, tiny_demo_catalog


@pytest.fixture(autouse=True)
def one_torch_thread():
    from evals.encoders import torch_threads

    with torch_threads(1):
        yield


@pytest.mark.parametrize("embed_dim, encoder_heads, heads", [
    (192, 3, 3), (192, 5, 8), (36, 0, 4), (6, 0, 2), (7, 0, 1), (7, 7, 7)])
def test_default_num_heads(embed_dim, encoder_heads, heads):
    assert default_num_heads(embed_dim, encoder_heads) == heads


def test_pooling_widths_must_divide():
    with pytest.raises(ValueError) as info:
        AttentivePooling(10, 3)
    assert str(info.value) == "embed_dim 10 is not divisible by num_heads 3"
    with pytest.raises(ValueError) as info:
        MAPPooling(10, 3)
    assert str(info.value) == "embed_dim 10 is not divisible by 2 x num_heads = 6"


def test_policy_kinds():
    with pytest.raises(ValueError) as info:
        AttentivePolicy(16, pool_head="cls")
    assert str(info.value) == "pool_head 'cls': expected one of map, mha"
    with pytest.raises(ValueError) as info:
        AttentivePolicy(16, mlp="deep")
    assert str(info.value) == "mlp 'deep': expected one of hu, plain"
    torch.manual_seed(0)
    plain = AttentivePolicy(16, action_dim=3, num_heads=2, hidden=(8,), pool_head="mha", mlp="plain")
    assert [type(m).__name__ for m in plain.mlp] == ["Linear", "ReLU", "Linear"]  # no LayerNorm, no tanh
    with torch.no_grad():
        plain.mlp[-1].bias.fill_(5.0)
    actions = plain(torch.randn(2, 5, 16))
    assert actions.shape == (2, 3) and actions.max() > 1.0  # unbounded, unlike hu's tanh
    linear = torch.nn.Linear(4, 4, bias=False)
    orthogonal_init(linear)
    torch.testing.assert_close(linear.weight @ linear.weight.T, torch.eye(4), atol=1e-5, rtol=0)


@pytest.mark.parametrize("changes, message", [
    ({"pool_head": "cls"}, "pool_head 'cls': expected one of map, mha"),
    ({"mlp": "deep"}, "mlp 'deep': expected one of hu, plain"),
    ({"tasks": {"lab": ["x"]}}, "tasks: unknown suite 'lab'; expected keys among metaworld, kitchen"),
    ({"demos_catalogs": {"robosuite": "x"}},
     "demos_catalogs: unknown suite 'robosuite'; expected keys among metaworld, kitchen"),
    ({"threads": -1}, "threads must be 0 (torch's default) or positive, got -1"),
    ({"eval_episodes": 0}, "eval_episodes must be positive, got 0"),
    ({"seeds": []}, "seeds: at least one seed is needed"),
])
def test_config_checks(changes, message):
    with pytest.raises(ValueError) as info:
        ManipulationConfig(**changes).validate()
    assert str(info.value) == message


def test_rollout_threads_and_evaluation_points():
    assert rollout_threads(torch.device("cuda"), 4) is None
    assert rollout_threads(torch.device("cpu"), 10_000) == 1
    assert evaluation_points(10, 3) == [3, 6, 9, 10]
    assert evaluation_points(10, 5) == [5, 10]
    assert evaluation_points(2, 5) == [2]


def test_preset_files(tmp_path):
    with pytest.raises(EvalInputError) as info:
        load_preset(str(tmp_path / "none.toml"))
    assert str(info.value) == f"preset file {tmp_path / 'none.toml'} does not exist"
    with pytest.raises(EvalInputError) as info:
        load_preset("fast")
    assert str(info.value) == "unknown manipulation preset 'fast'; known: cpu-smoke, paper (or pass a .toml file)"
    custom = tmp_path / "mine.toml"
    custom.write_text('base = "cpu-smoke"\nsteps = 7\nhidden = [8]\n')
    config = load_preset(str(custom))
    assert config.preset == "mine" and config.steps == 7 and config.hidden == [8]
    assert config.encoder == "timm:vit_tiny_patch16_224"  # from cpu-smoke


def test_frame_codec(monkeypatch):
    frame = np.zeros((32, 32, 3), dtype=np.uint8)
    frame[:, 16:] = 200
    codec = FrameCodec(max_side=64, quality=95)
    data = codec.encode(frame)
    same = codec.decode(data, 32)  # stored at its own size: no resize
    assert same.shape == (32, 32, 3) and abs(int(same[0, 0, 0]) - 0) < 8 and abs(int(same[0, 31, 0]) - 200) < 8
    assert codec.decode(data, 16).shape == (16, 16, 3)
    import builders.images
    from builders.images import Reject

    monkeypatch.setattr(builders.images, "process", lambda *a, **k: Reject("corrupt image", "bad"))
    with pytest.raises(RuntimeError) as info:
        codec.encode(frame)
    assert str(info.value).startswith("the image stage rejected a rendered frame: Reject(")


def test_manipulation_cli_needs_an_encoder(tmp_path):
    from evals.cli import app

    result = CliRunner().invoke(app, ["manipulation", "--preset", "paper", "--out", str(tmp_path / "r")])
    assert result.exit_code == 2
    assert result.output.strip() == "error: preset 'paper' names no encoder; pass --encoder SPEC"
    assert not (tmp_path / "r").exists()


# ------------------------------------------------------------------------------------- demo-token cache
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
