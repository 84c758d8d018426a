"""evals.manipulation.train: the protocol config's checks, rollout threads and evaluation points."""

from __future__ import annotations

import pytest
import torch

from evals.manipulation.train import ManipulationConfig, evaluation_points, rollout_threads


@pytest.fixture(autouse=True)
def one_torch_thread():
    from evals.encoder import torch_threads

    with torch_threads(1):
        yield


@pytest.mark.parametrize("changes, message", [
    ({"suite": "lab"}, "suite 'lab': expected metaworld, kitchen or all"),
    ({"pool_head": "cls"}, "pool_head 'cls': expected one of map, mha"),
    ({"mlp": "deep"}, "mlp 'deep': expected one of hu, plain"),
    ({"tasks": {"lab": ["x"]}}, "tasks: unknown suite 'lab'; expected keys among metaworld, kitchen"),
    ({"demos_catalogs": {"robosuite": "x"}},
     "demos_catalogs: unknown suite 'robosuite'; expected keys among metaworld, kitchen"),
    ({"input": "pixels"}, "input 'pixels': expected frames (an encoder's tokens) or state (the oracle)"),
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


def test_evaluate_manipulation_without_progress_callbacks(tmp_path_factory, tmp_path):
    """As study/work.py calls it: no progress phases; one (task, seed) run of two steps writes its result."""
    import json

    from evals.encoders import load_encoder
    from evals.manipulation.demos import read_demos
    from evals.manipulation.presets import load_preset
    from evals.manipulation.train import evaluate_manipulation
    from tests.helpers.metaworld_demos import SIZE, TASK, tiny_demo_catalog

    config = load_preset("cpu-smoke")
    config.steps, config.eval_every, config.eval_episodes, config.seeds = 2, 2, 1, [0]
    config.demos_per_task, config.img_size, config.batch_size = 2, SIZE, 4
    demo_sets = read_demos(tiny_demo_catalog(tmp_path_factory), [TASK], 2)
    encoder = load_encoder("timm:vit_tiny_patch16_224", img_size=SIZE)
    summary = evaluate_manipulation(encoder, demo_sets, config, tmp_path, "tiny", method="random",
                                    pretrain_dataset="none", workers=1)
    (path,) = summary["files"]
    record = json.loads(open(path).read())["records"][0]
    assert (record["task"], record["seed"], record["encoder"]) == (TASK, 0, "timm:vit_tiny_patch16_224")
    assert summary["per_task"][TASK] == [record["value"]] and 0.0 <= record["value"] <= 100.0
    assert summary["expert_success"][TASK] and summary["tasks"] == [TASK]
