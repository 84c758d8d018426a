"""slotmim-eval manipulation: policy, token cache, parallel rollouts, the cpu-smoke run end to end, and
robot-camera objectness. Uses the tiny demo catalog of tests/test_metaworld.py (64 px, 2 demos)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.helpers.metaworld_demos import HORIZON, SIZE, STEPS, TASK, tiny_demo_catalog

ENCODER = "timm:vit_tiny_patch16_224"


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny models on a shared 2-core box: one thread is many times faster than two spinning ones."""
    from evals.encoder import torch_threads

    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def catalog_dir(tmp_path_factory) -> Path:
    return tiny_demo_catalog(tmp_path_factory)


@pytest.fixture(scope="module")
def encoder():
    from evals.encoders import load_encoder

    return load_encoder(ENCODER, img_size=SIZE)


# ------------------------------------------------------------------------------------------ units

def test_attentive_pooling_equals_multihead_attention():
    from evals.manipulation.policy import AttentivePooling

    torch.manual_seed(0)
    pool = AttentivePooling(48, 4)
    reference = torch.nn.MultiheadAttention(48, 4, batch_first=True)
    with torch.no_grad():
        pool.in_proj_bias.normal_()
        pool.out_proj.bias.normal_()
        reference.in_proj_weight.copy_(pool.in_proj_weight)
        reference.in_proj_bias.copy_(pool.in_proj_bias)
        reference.out_proj.weight.copy_(pool.out_proj.weight)
        reference.out_proj.bias.copy_(pool.out_proj.bias)
    tokens = torch.randn(3, 11, 48)
    expected, weights = reference(pool.query.expand(3, -1, -1), tokens, tokens, average_attn_weights=False)
    got, got_weights = pool(tokens, need_weights=True)
    torch.testing.assert_close(got, expected[:, 0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_weights, weights[:, :, 0], atol=1e-6, rtol=1e-5)


def map_block_direct(pool, tokens):
    """Voltron's MAPBlock with one latent, written out directly: project every token, then attend."""
    heads, dim = pool.num_heads, pool.embed_dim
    x = pool.projection(tokens)  # B x T x D
    q = pool.q(pool.latent).reshape(1, heads, 1, dim // heads)  # 1 x H x 1 x d
    k, v = pool.kv(x).reshape(x.shape[0], -1, 2, heads, dim // heads).permute(2, 0, 3, 1, 4)  # B x H x T x d
    attn = (q @ k.transpose(-2, -1) * (dim // heads) ** -0.5).softmax(dim=-1)
    vals = (attn @ v).transpose(1, 2).reshape(x.shape[0], dim)
    latent = pool.attn_norm(pool.latent + pool.proj(vals))
    return pool.mlp_norm(latent + pool.mlp(latent)), attn[:, :, 0]


def test_map_pooling_equals_direct_map_block():
    from evals.manipulation.policy import MAPPooling

    torch.manual_seed(0)
    pool = MAPPooling(48, 3)  # 3 encoder heads -> 6 attention heads, as Voltron
    assert pool.num_heads == 6
    with torch.no_grad():
        for p in pool.parameters():
            p.add_(0.1 * torch.randn_like(p))
    tokens = torch.randn(3, 11, 48)
    expected, weights = map_block_direct(pool, tokens)
    got, got_weights = pool(tokens, need_weights=True)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_weights, weights, atol=1e-6, rtol=1e-5)


def test_hu_policy_mlp():
    from evals.manipulation.policy import AttentivePolicy

    policy = AttentivePolicy(48, 4, 3)
    layers = list(policy.mlp)
    assert isinstance(layers[0], torch.nn.LayerNorm) and isinstance(layers[-1], torch.nn.Tanh)
    widths = [m.out_features for m in layers if isinstance(m, torch.nn.Linear)]
    assert widths == [512, 256, 128, 4]
    first = layers[1].weight
    # orthogonal init: the 48 columns of the 512 x 48 weight are orthonormal; biases are zero
    torch.testing.assert_close(first.T @ first, torch.eye(48), atol=1e-5, rtol=0)
    assert all(float(m.bias.detach().abs().max()) == 0 for m in layers if isinstance(m, torch.nn.Linear))
    out = policy(torch.randn(5, 7, 48) * 100)
    assert out.abs().max() <= 1.0


def test_success_rules():
    from evals.manipulation.rollout import SuccessRule, success_rates

    flags = np.zeros((4, 20), dtype=bool)
    flags[0, 5:] = True  # holds success to the end: 15 steps
    flags[1, 3:6] = True  # transient success
    flags[2, 19] = True  # only at the last step
    assert success_rates(flags) == {"any": 75.0, "final": 50.0, "more_than_10": 25.0}
    assert SuccessRule.parse("more-than-2")(flags[1])
    from slotmim_core.robots import TaskSpec

    assert SuccessRule.parse("hu", TaskSpec("kitchen", "k", "c", 50, 1, 5)).name == "more_than_5"
    with pytest.raises(ValueError, match="unknown success rule"):
        SuccessRule.parse("sometimes")


def test_presets_load_and_reject_unknown_keys(tmp_path):
    from evals.manipulation.presets import list_presets, load_preset
    from slotmim_core.tomlcfg import ConfigError

    assert {"paper", "cpu-smoke"} <= set(list_presets())
    paper = load_preset("paper")
    assert (paper.steps, paper.batch_size, paper.lr, paper.eval_every, paper.seeds, paper.demos_per_task) == \
        (20000, 128, 1e-3, 1000, [0, 1, 2], 25)
    assert paper.hidden == [512, 256, 128]
    assert (paper.suite, paper.success_rule, paper.pool_head, paper.mlp) == ("all", "hu", "map", "hu")
    assert set(paper.demos_catalogs) == {"metaworld", "kitchen"}
    smoke = load_preset("cpu-smoke")
    assert smoke.tasks == {"metaworld": ["button-press-topdown-v3"], "kitchen": ["light_on"]}
    assert smoke.tasks_per_suite == 1
    assert smoke.encoder == ENCODER and smoke.lr == paper.lr
    bad = tmp_path / "bad.toml"
    bad.write_text('stepz = 3\n')
    with pytest.raises(ConfigError, match="unknown key 'stepz'"):  # the core's error passes through
        load_preset(str(bad))


# ------------------------------------------------------------------------------------------ training

def test_policy_overfits_one_demo(catalog_dir, encoder, tmp_path):
    from evals.manipulation.demos import read_demos
    from evals.manipulation.features import demo_tokens
    from evals.manipulation.train import ManipulationConfig, train_policy

    demos = read_demos(catalog_dir, demos_per_task=1)[TASK]
    assert len(demos) == STEPS and demos.num_episodes == 1
    tokens, info = demo_tokens(encoder, demos, tmp_path / "cache")
    assert not info["cached"] and tokens.dtype == torch.float16 and tokens.shape[0] == STEPS
    again, info = demo_tokens(encoder, demos, tmp_path / "cache")  # computed once, then read back
    assert info["cached"] and torch.equal(again, tokens)
    actions = torch.from_numpy(demos.actions)
    config = ManipulationConfig(steps=600, batch_size=64, eval_every=600)
    losses = []
    policy = train_policy(tokens, actions, config, seed=0, embed_dim=encoder.embed_dim, num_heads=3,
                          device=torch.device("cpu"), on_eval=lambda step, _p, loss: losses.append(loss))
    with torch.no_grad():
        error = torch.nn.functional.mse_loss(policy(tokens), actions).item()
    variance = actions.var(dim=0).mean().item()
    print(f"overfit: action MSE {error:.2e}, action variance {variance:.2e}")
    assert error < 0.02 * variance, (error, variance)


def test_expert_in_evaluation_loop_reaches_expert_success():
    """The evaluation loop (2 worker processes, rendering on, action repeat 2) reproduces the expert exactly:
    replaying the expert's physics-only actions through it gives the expert's success flags, and so does the
    expert run inside the workers."""
    from evals.manipulation.frames import FrameCodec
    from evals.manipulation.rollout import RolloutPool, evaluation_seeds, success_rates
    from slotmim_core.robots import TaskSpec, run_policy_episode
    from slotmim_core.robots.metaworld import MetaWorldEnv, RenderSettings, make_expert

    spec = TaskSpec("metaworld", TASK, "corner", HORIZON, action_repeat=2, success_steps=10)
    seeds = evaluation_seeds(TASK, 3)
    with MetaWorldEnv(TASK) as env:
        expert = make_expert(env)
        episodes = [run_policy_episode(env, lambda obs, _f: expert(obs), s, spec) for s in seeds]
    planned = np.stack([actions for actions, _, _ in episodes])  # episodes x steps x 4
    expected = np.stack([success for _, success, _ in episodes])
    seen = []

    def act(frames):
        seen.append(frames.shape)
        return planned[:, len(seen) - 1]

    with RolloutPool(spec, RenderSettings(96, 72, resize=SIZE), FrameCodec(), SIZE, workers=2,
                     envs_per_worker=2) as pool:
        flags = pool.run(act, seeds)
        in_workers = pool.run_expert(seeds)
    assert seen[0] == (3, SIZE, SIZE, 3) and len(seen) == STEPS == spec.policy_steps
    assert np.array_equal(flags, expected) and np.array_equal(in_workers, expected)
    assert success_rates(flags) == success_rates(expected)
    assert success_rates(flags, ["more_than_10"])["more_than_10"] == 100.0


def test_cpu_smoke_end_to_end(catalog_dir, tmp_path):
    """`slotmim-eval manipulation --preset cpu-smoke`, shrunk to CI size, then `slotmim-eval report`."""
    from typer.testing import CliRunner

    from evals.cli import app
    from evals.results import read_records

    out = tmp_path / "runs"
    result = CliRunner().invoke(app, [
        "manipulation", "--preset", "cpu-smoke", "--catalog", str(catalog_dir), "--demos-per-task", "2",
        "--steps", "40", "--eval-every", "20", "--eval-episodes", "2", "--img-size", str(SIZE), "--workers", "2",
        "--cache-dir", str(tmp_path / "cache"), "--out", str(out), "--pretrain-dataset", "none",
        "--threads", "1"])
    assert result.exit_code == 0, result.output
    assert "success rule: hu" in result.output and "more than 10 policy steps" in result.output
    files = sorted(out.rglob("seed*.json"))
    assert [f.parent.name for f in files] == [TASK]
    records = read_records(files[0])
    best = next(r for r in records if r["metric"] == "success_rate")
    assert best["kind"] == "manipulation" and best["task"] == TASK and best["seed"] == 0
    assert best["success_rule"] == "more_than_10" and best["success_rule_setting"] == "hu"
    assert best["suite"] == "metaworld" and best["action_repeat"] == 2 and best["pool_head"] == "map"
    assert 0.0 <= best["value"] <= 100.0
    payload = json.loads(files[0].read_text())
    assert [e["step"] for e in payload["details"]["curve"]] == [20, 40]
    assert payload["details"]["expert_success"]["more_than_10"] == 100.0
    assert payload["config"]["render"]["resize"] == SIZE and payload["config"]["action_repeat"] == 2
    report = CliRunner().invoke(app, ["report", str(out), "--out", str(tmp_path / "report")])
    assert report.exit_code == 0, report.output
    assert "manipulation" in (tmp_path / "report" / "report.md").read_text()


def test_missing_tasks_are_one_line_errors(catalog_dir, tmp_path):
    from typer.testing import CliRunner

    from evals.cli import app

    result = CliRunner().invoke(app, ["manipulation", "--preset", "cpu-smoke", "--catalog", str(catalog_dir),
                                      "--tasks", "hammer-v3", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "has no demos of hammer-v3" in result.output


def test_demo_catalog_is_built_on_first_use(tmp_path):
    """The preset's catalog is built from its recipe restricted to the preset's tasks x demos."""
    from evals.manipulation.demos import ensure_demo_catalog, read_demos
    from tests.helpers.metaworld_demos import TINY_RECIPE

    recipe = tmp_path / "mw-tiny.toml"
    recipe.write_text(TINY_RECIPE.replace(f"horizon = {HORIZON}", "horizon = 71"))
    built = ensure_demo_catalog(tmp_path / "catalogs" / "smoke", str(recipe), [TASK], 1)
    demos = read_demos(built)[TASK]
    assert demos.num_episodes == 1 and demos.horizon == 71 and len(demos) == 36  # ceil(71 / 2) decisions


# ------------------------------------------------------------------------------------------ objectness

def test_robot_objectness(catalog_dir, encoder):
    from evals.manipulation.robot_objectness import evaluate_robot_objectness

    result = evaluate_robot_objectness(encoder, catalog_dir, every=20, demos_per_task=1)
    assert result["num_images"] == 3
    assert result["roles"]["object"]["count"] >= 1  # the button is visible in every frame
    assert 0.0 <= result["jaccard"] <= 100.0
    assert result["per_task"][TASK]["camera"] == "corner"


def test_robot_objectness_command(catalog_dir, tmp_path):
    from typer.testing import CliRunner

    from evals.cli import app
    from evals.results import read_records

    out = tmp_path / "robot.json"
    result = CliRunner().invoke(app, ["robot-objectness", "-e", ENCODER, "--catalog", str(catalog_dir),
                                      "--every", "45", "--demos-per-task", "1", "--img-size", str(SIZE),
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    records = read_records(out)
    assert {(r["kind"], r["metric"], r["task"]) for r in records} >= {
        ("robot-objectness", "jaccard", "metaworld-demos"), ("robot-objectness", "jaccard", TASK)}


def test_suite_option_and_experts_command(tmp_path):
    from typer.testing import CliRunner

    from evals.cli import app
    from slotmim_core.robots import SUITES, available_suites

    bad = CliRunner().invoke(app, ["manipulation", "--preset", "cpu-smoke", "--suite", "lab", "--out", str(tmp_path)])
    assert bad.exit_code == 2 and "'--suite': 'lab' is not one of 'metaworld', 'kitchen', 'all'" in bad.output
    for name in SUITES:
        if name not in available_suites():  # a suite not installed (or not a suite yet): one line, exit 2
            result = CliRunner().invoke(app, ["manipulation", "--preset", "cpu-smoke", "--suite", name,
                                              "--out", str(tmp_path)])
            assert result.exit_code == 2 and "not available here" in result.output
    result = CliRunner().invoke(app, ["manipulation", "experts", "--suite", "metaworld", "--tasks", TASK,
                                      "--episodes", "2", "--workers", "1"])
    assert result.exit_code == 0, result.output
    line = next(r for r in result.output.splitlines() if r.startswith(TASK))
    assert "more_than_10" in line and line.split()[3] == "100"  # the expert under Hu's rule, 2 episodes


def test_run_task_scores_a_policy_that_succeeds():
    """The BC loop's scoring over a rollout pool whose episodes do succeed: the rule is applied per episode,
    the best evaluation is the highest rate (the earliest of equal bests), the last one is stored too."""
    from types import SimpleNamespace

    from evals.manipulation.train import ManipulationConfig, run_task
    from slotmim_core.robots import TaskSpec

    spec = TaskSpec("metaworld", TASK, "corner", 40, action_repeat=2, success_steps=10)  # 20 policy steps

    def flags(held: list[int]) -> np.ndarray:  # one episode per entry: success held on its last n steps
        out = np.zeros((len(held), spec.policy_steps), dtype=bool)
        for row, n in enumerate(held):
            out[row, spec.policy_steps - n:] = True
        return out

    evaluations = iter([flags([0, 0, 5, 0]), flags([11, 20, 11, 10]), flags([20, 11, 12, 0]), flags([11, 0, 0, 3])])

    class Pool:
        num_workers = 1

        def __init__(self):
            self.seeds = []

        def run(self, act, seeds):
            self.seeds.append(list(seeds))
            return next(evaluations)

    actions = np.random.default_rng(0).uniform(-1, 1, (12, 4)).astype(np.float32)
    demos = type("Demos", (), {"task": TASK, "spec": spec, "actions": actions, "num_episodes": 1,
                               "__len__": lambda self: 12})()
    encoder = SimpleNamespace(embed_dim=16, num_heads=2)
    config = ManipulationConfig(steps=40, batch_size=4, eval_every=10, eval_episodes=4, hidden=[8])
    pool = Pool()
    run = run_task(encoder, demos, config, pool, seed=0, tokens=torch.randn(12, 5, 16))
    assert [e["step"] for e in run.curve] == [10, 20, 30, 40]
    assert [e["success_rate"] for e in run.curve] == [0.0, 75.0, 75.0, 25.0]  # more than 10 policy steps
    assert (run.best_success_rate, run.best_step, run.last_success_rate) == (75.0, 20, 25.0)
    assert run.curve[0]["by_rule"] == {"any": 25.0, "final": 25.0, "more_than_10": 0.0}
    assert run.curve[1]["by_rule"] == {"any": 100.0, "final": 100.0, "more_than_10": 75.0}
    assert len({tuple(s) for s in pool.seeds}) == 1 and len(pool.seeds[0]) == 4  # the same episodes each time


def test_a_rollout_worker_killed_or_raising_is_a_one_line_error_without_a_hang(catalog_dir, tmp_path):
    """A worker SIGKILLed mid-episode (as the OOM killer would) or raising (a seed its environment refuses)
    ends the evaluation at once with one line naming the task, and the pool shuts its other worker down.
    Through the CLI the kill is exit 1, one line, no traceback and no result file."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from evals.manipulation.frames import FrameCodec
    from evals.manipulation.rollout import RolloutError, RolloutPool, evaluation_seeds
    from slotmim_core.robots import TaskSpec
    from slotmim_core.robots.metaworld import RenderSettings

    spec = TaskSpec("metaworld", TASK, "corner", HORIZON, action_repeat=2, success_steps=10)
    seeds = evaluation_seeds(TASK, 2)
    with RolloutPool(spec, RenderSettings(96, 72, resize=SIZE), FrameCodec(), SIZE, workers=2) as pool:
        procs = list(pool._procs)
        calls = []

        def act(frames):
            calls.append(len(frames))
            if len(calls) == 2:
                os.kill(procs[1].pid, signal.SIGKILL)
            return np.zeros((len(frames), 4), np.float32)

        start = time.monotonic()
        with pytest.raises(RolloutError) as died:
            pool.run(act, seeds)
        assert time.monotonic() - start < 30 and len(calls) == 2
    message = str(died.value)
    assert "\n" not in message and f"a rollout worker for {TASK} died" in message and "exit code -9" in message
    assert not any(p.is_alive() for p in procs)
    with RolloutPool(spec, RenderSettings(96, 72, resize=SIZE), FrameCodec(), SIZE, workers=1) as pool:
        with pytest.raises(RolloutError) as failed:
            pool.run(lambda frames: np.zeros((len(frames), 4), np.float32), [-1])  # not a valid seed
    message = str(failed.value)
    assert "\n" not in message and f"a rollout worker for {TASK} failed: " in message and "Error" in message
    # the CLI: a worker killed from outside while the evaluation runs
    out = tmp_path / "runs"
    cmd = [str(Path(sys.executable).parent / "slotmim-eval"), "manipulation", "--preset", "cpu-smoke",
           "--catalog", str(catalog_dir), "--demos-per-task", "2", "--steps", "40", "--eval-every", "20",
           "--eval-episodes", "2", "--img-size", str(SIZE), "--workers", "2", "--cache-dir", str(tmp_path / "cache"),
           "--out", str(out), "--pretrain-dataset", "none", "--threads", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    killed, deadline = None, time.monotonic() + 120
    while killed is None and proc.poll() is None and time.monotonic() < deadline:
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        for pid in children:
            try:
                if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    os.kill(int(pid), signal.SIGKILL)
                    killed = pid
                    break
            except (FileNotFoundError, ProcessLookupError):
                pass
        time.sleep(0.05)
    stdout, stderr = proc.communicate(timeout=120)
    assert killed is not None, stderr
    assert proc.returncode == 1, (stdout, stderr)
    errors = [line for line in (stdout + stderr).splitlines() if "error:" in line]
    assert len(errors) == 1 and f"a rollout worker for {TASK} died" in errors[0], (stdout, stderr)
    assert "Traceback" not in stdout + stderr
    assert not list(out.rglob("*.json")) and not list(out.rglob("*.tmp*"))
