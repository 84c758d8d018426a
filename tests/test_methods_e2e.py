"""MAE, DINO and iBOT end to end on the real demo catalog: `slotmim-train` trains each (its cpu-smoke
preset, shrunk), stops and resumes exactly, runs under a 2-process gloo torchrun, exports a backbone
that plain timm loads with identical features, and `slotmim-eval objectness` / `manipulation` take
the exports; `slotmim-eval report` puts them beside SlotMIM per pre-training dataset."""

from __future__ import annotations

import json
import subprocess

import pytest
import torch
from typer.testing import CliRunner

from tests.helpers.metaworld_demos import SIZE as MW_SIZE
from tests.helpers.metaworld_demos import tiny_demo_catalog
from tests.helpers.slotmim_catalogs import BIN, SUBPROCESS_ENV
from tests.helpers.voc_trees import random_scenes, write_voc_tree

torch.set_num_threads(1)
METHODS = ("mae", "dino", "ibot")
# the cpu-smoke presets with 2 blocks and, for DINO/iBOT, 2 of their 4 local crops, to fit the suite's budget
SHRINK = {"mae": [], "dino": ["--set", "multicrop.local_crops=2"], "ibot": ["--set", "multicrop.local_crops=2"]}


def _train(catalog, method: str, out, *extra: str) -> None:
    """`slotmim-train` in this process (the console script is exercised by torchrun below)."""
    from slotmim.cli import main

    args = ["--catalog", str(catalog), "--preset", f"{method}-cpu-smoke", "--set", "model.depth=2",
            "--set", "train.shuffle_buffer=32", *SHRINK[method], "--batch-size", "8", "--max-steps", "4",
            "--out", str(out), *extra]
    assert main(args) == 0


def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _ckpt(run):
    return torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def runs(demo_catalog, tmp_path_factory):
    """Per method: 4 steps in one go, and 2 steps + --resume for 2 more."""
    root = tmp_path_factory.mktemp("method-runs")
    out = {}
    for method in METHODS:
        full, split = root / f"{method}-full", root / f"{method}-split"
        _train(demo_catalog, method, full)
        _train(demo_catalog, method, split, "--stop-at", "2")
        assert _ckpt(split)["step"] == 2
        _train(demo_catalog, method, split, "--resume")
        out[method] = (full, split)
    return out


@pytest.mark.parametrize("method", METHODS)
def test_trains_and_resumes_exactly(runs, method):
    full, split = runs[method]
    a, b = _ckpt(full), _ckpt(split)
    assert a["step"] == b["step"] == 4 and a["config"]["method"] == method
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    records = _metrics(full)
    assert [r["step"] for r in records] == [1, 2, 3, 4]
    assert [r["loss"] for r in records] == [r["loss"] for r in _metrics(split)]
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in records) and "kbar" not in records[-1]
    if method == "ibot":
        assert {"loss_cls", "loss_patch", "masked_fraction"} <= set(records[-1])
        assert records[-1]["loss"] == pytest.approx(records[-1]["loss_cls"] + records[-1]["loss_patch"], rel=1e-4)
    if method != "mae":  # the last layer is frozen for the first half epoch, then trains
        assert records[0]["prototypes_frozen"] and a["model"]["student.head.last_layer.weight_v"].shape[0] > 0


@pytest.fixture(scope="module")
def exports(runs, tmp_path_factory):
    """`slotmim-train export` of each method's 4-step checkpoint."""
    from slotmim.cli import main

    root = tmp_path_factory.mktemp("method-exports")
    out = {}
    for method in METHODS:
        out[method] = root / f"{method}.safetensors"
        (root / f"{method}.heads.safetensors").write_bytes(b"stale")  # a heads file left from another export
        assert main(["export", str(runs[method][0] / "checkpoints" / "last.pt"), str(out[method])]) == 0
        assert not (root / f"{method}.heads.safetensors").exists()  # no prototypes: no heads file
    return out


@pytest.mark.parametrize("method", METHODS)
def test_export_loads_in_timm_with_identical_features(runs, exports, method):
    import timm
    from safetensors import safe_open
    from safetensors.torch import load_file

    from slotmim.checkpoint import load_backbone

    ckpt = runs[method][0] / "checkpoints" / "last.pt"
    target = exports[method]
    with safe_open(str(target), framework="pt") as f:
        meta = f.metadata()
    assert meta["method"] == method and meta["pretrain_dataset"] == "demo" and meta["heads_file"] == ""
    model = timm.create_model(meta["timm_model"], pretrained=False, num_classes=0, **json.loads(meta["timm_kwargs"]))
    model.load_state_dict(load_file(str(target)))  # strict: no decoder, head or mask token keys
    backbone, info = load_backbone(ckpt)
    assert info["method"] == method
    images = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(model.eval().forward_features(images), backbone.forward_features(images))


@pytest.mark.parametrize("method", METHODS)
def test_torchrun_two_gloo_processes(demo_catalog, method, tmp_path):
    out = tmp_path / "ddp"
    cmd = [str(BIN / "torchrun"), "--standalone", "--nproc_per_node", "2", "-m", "slotmim",
           "--catalog", str(demo_catalog), "--preset", f"{method}-cpu-smoke", "--set", "model.depth=1",
           "--set", "train.shuffle_buffer=16", *SHRINK[method], "--batch-size", "4", "--max-steps", "2",
           "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=SUBPROCESS_ENV, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "batch 4 on 2 x cpu" in proc.stdout
    assert [r["step"] for r in _metrics(out)] == [1, 2]
    ckpt = _ckpt(out)
    assert ckpt["world_size"] == 2 and len(ckpt["ranks"]) == 2 and ckpt["config"]["method"] == method


def test_evaluations_take_the_exports_and_report_puts_methods_side_by_side(exports, demo_catalog, tmp_path,  # noqa: F811
                                                                           tmp_path_factory):
    from evals.cli import app
    from slotmim.cli import main as train_main

    slotmim_run = tmp_path / "slotmim"
    assert train_main(["--catalog", str(demo_catalog), "--preset", "cpu-smoke", "--set", "model.depth=2",
                       "--set", "train.shuffle_buffer=16", "--batch-size", "8", "--max-steps", "1",
                       "--out", str(slotmim_run)]) == 0
    voc = write_voc_tree(tmp_path / "raw", random_scenes(4, size=(96, 80), seed=1), size=(96, 80), void_width=2)
    results = tmp_path / "results"
    runner = CliRunner()
    specs = {m: f"slotmim:{exports[m]}" for m in METHODS} | {"slotmim": f"slotmim:{slotmim_run}"}
    # SlotMIM's default maps are its prototypes; attention maps put it in the other methods' table too
    runs = [(m, spec, []) for m, spec in specs.items()]
    runs.append(("slotmim-attention", specs["slotmim"], ["--maps", "attention"]))
    for name, spec, extra in runs:
        result = runner.invoke(app, ["objectness", "-e", spec, "--voc-root", str(voc), "--batch-size", "4",
                                     "--img-size", "64", *extra, "--out", str(results / f"objectness-{name}.json")])
        assert result.exit_code == 0, result.output
        records = json.loads((results / f"objectness-{name}.json").read_text())["records"]
        method = name.split("-")[0]
        assert {r["method"] for r in records} == {method} and {r["pretrain_dataset"] for r in records} == {"demo"}
    demos = tiny_demo_catalog(tmp_path_factory)
    for method in specs:
        result = runner.invoke(app, [
            "manipulation", "--preset", "cpu-smoke", "-e", specs[method], "--catalog", str(demos),
            "--demos-per-task", "1", "--steps", "10", "--eval-every", "10", "--eval-episodes", "1",
            "--img-size", str(MW_SIZE), "--workers", "1", "--cache-dir", str(tmp_path / "cache"),
            "--out", str(results / "manipulation"), "--threads", "1"])
        assert result.exit_code == 0, result.output
    files = sorted((results / "manipulation").rglob("seed*.json"))
    assert {json.loads(f.read_text())["records"][0]["method"] for f in files} == set(specs)
    report = runner.invoke(app, ["report", str(results), "--out", str(tmp_path / "report")])
    assert report.exit_code == 0, report.output
    lines = (tmp_path / "report" / "report.md").read_text().splitlines()

    def table_after(title: str) -> list[str]:
        start = next(i for i, line in enumerate(lines) if line.startswith(title))
        header = next(line for line in lines[start:] if line.startswith("| pre-training data |"))
        rows = lines[lines.index(header, start) + 2:]
        return [c.strip() for c in header.strip("|").split("|")][1:], rows[:next(
            (i for i, r in enumerate(rows) if not r.startswith("|")), len(rows))]

    four = ["dino", "ibot", "mae", "slotmim"]
    methods, rows = table_after("protocol: map_kind=attention")  # objectness, the attention-map protocol
    assert methods == four and [r.split("|")[1].strip() for r in rows] == ["demo"]
    methods, rows = table_after("### mean over tasks")  # manipulation: average success per method
    assert methods == four and [r.split("|")[1].strip() for r in rows] == ["demo"]
