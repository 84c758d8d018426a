"""Issue 24: released checkpoint formats (CVMI-Lab SlotMIM, DINO, iBOT, MAE) loaded with what they carry,
`slotmim-eval convert` to an export that timm loads as a model folder, and reports that never mix two encoders.
The released files are built with each repository's save-dictionary keys and shapes (tests/reference_formats.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from evals.cli import app
from evals.cli_common import labels
from evals.convert import convert
from evals.encoders import load_encoder
from evals.report import build_report
from evals.results import make_record, write_result
from slotmim.cli import main as train_main
from slotmim.teacher import load_teacher
from slotmim_core.errors import UserError
from tests.helpers.reference_formats import cvmi_slotmim, dino_like, mae_like, vit
from tests.helpers.slotmim_catalogs import TINY as TINY_ARGS
from tests.helpers.voc_trees import random_scenes, write_voc_tree
from viewer import results as results_page

torch.set_num_threads(2)
SIZE = 64
TINY = "vit_tiny_patch16_224"


def _one_line(fn, *args, **kwargs) -> str:
    with pytest.raises(UserError) as info:  # EvalInputError, or slotmim's own error passed through
        fn(*args, **kwargs)
    assert "\n" not in str(info.value)
    return str(info.value)


@pytest.fixture(scope="module")
def released(tmp_path_factory):
    root = tmp_path_factory.mktemp("released")
    (root / "dino").mkdir()
    (root / "ibot").mkdir()
    backbone = vit(TINY, seed=5)
    return {
        "root": root,
        "ref": cvmi_slotmim(root / "ckpt_epoch_800.pth", depth=12),
        "dino": dino_like(root / "dino" / "checkpoint.pth", backbone, "dino"),
        "ibot": dino_like(root / "ibot" / "checkpoint.pth", vit(TINY, seed=6), "ibot"),
        "mae": mae_like(root / "checkpoint-799.pth", vit(TINY, seed=7)),
        "backbone": backbone,
    }


@pytest.fixture()
def images():
    return torch.rand(2, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(0))


def _reference_scores(path: Path, images: torch.Tensor) -> torch.Tensor:
    """What the reference's SlotMIMEval.forward_viz computes: encoder_k patch tokens -> projector_k -> cosine with
    grouping_k's prototypes (models/slotmim.py SemanticGrouping.get_dots_patches), as B x C x h x w."""
    model = torch.load(path, weights_only=False)["model"]  # our own test file: trusted
    enc = vit(TINY, img_size=SIZE)
    enc.load_state_dict({k[len("encoder_k."):]: v for k, v in model.items()
                         if k.startswith("encoder_k.") and k != "encoder_k.mask_token"})
    x = (images - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor([0.229, 0.224, 0.225]).view(
        1, 3, 1, 1)
    tokens = enc.eval().forward_features(x)[:, 1:]
    proj = tokens
    for i in (0, 2, 4):
        proj = F.linear(proj, model[f"projector_k.mlp.{i}.weight"], model[f"projector_k.mlp.{i}.bias"])
        if i < 4:
            proj = F.gelu(proj)
    dots = torch.einsum("kd,bld->bkl", F.normalize(model["grouping_k.prototypes_patch.weight"], dim=-1),
                        F.normalize(proj, dim=-1))
    return dots.reshape(images.shape[0], -1, SIZE // 16, SIZE // 16)


# ------------------------------------------------------------------------------------- item 1, 2, 4
def test_cvmi_lab_checkpoint_loads_teacher_projector_and_prototypes(released, images):
    ref = released["ref"]
    enc = load_encoder(f"slotmim:{ref}", img_size=SIZE)
    assert enc.has_prototypes and enc.num_prototypes == 16
    assert (enc.info["method"], enc.info["step"], enc.info["source_format"]) == ("slotmim", 800, "cvmi-lab-slotmim")
    with torch.no_grad():
        torch.testing.assert_close(enc.prototype_scores(images), _reference_scores(ref, images), atol=1e-5, rtol=1e-4)
    # timm: takes the teacher (encoder_k), not the student, and says where the method came from
    timm_enc = load_encoder(f"timm:{TINY}@{ref}", img_size=SIZE)
    torch.testing.assert_close(timm_enc.forward_tokens(images), enc.forward_tokens(images))
    assert timm_enc.info["method"] == "slotmim" and timm_enc.encoder_id == enc.encoder_id
    # args as a plain dict instead of a Namespace: the same
    obj = torch.load(ref, weights_only=False)
    obj["args"] = vars(obj["args"]) | {"output_dir": "output"}
    torch.save(obj, released["root"] / "dict_args.pth")
    assert load_encoder(f"slotmim:{released['root'] / 'dict_args.pth'}", img_size=SIZE).encoder_id == enc.encoder_id


def test_cvmi_lab_checkpoint_prototype_objectness_on_voc(released, tmp_path):
    voc = write_voc_tree(tmp_path / "raw", random_scenes(4, size=(96, 80), seed=1), size=(96, 80), void_width=2)
    out = tmp_path / "obj.json"
    result = CliRunner().invoke(app, ["objectness", "-e", f"slotmim:{released['ref']}", "--voc-root", str(voc),
                                      "--img-size", str(SIZE), "--maps", "prototypes", "--batch-size", "4",
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    records = {r["metric"]: r for r in json.loads(out.read_text())["records"]}
    assert records["jaccard"]["map_kind"] == "prototypes" and 1 <= records["kbar"]["value"] <= 16
    assert records["jaccard"]["method"] == "slotmim" and records["jaccard"]["encoder_id"].startswith("vit-w192")
    segments = tmp_path / "segments.png"
    result = CliRunner().invoke(app, ["segments", "-e", f"slotmim:{released['ref']}", "--voc-root", str(voc),
                                      "--num-images", "4", "--img-size", str(SIZE), "--num-prototypes", "3",
                                      "--top", "2", "--out", str(segments)])
    assert result.exit_code == 0, result.output
    assert segments.stat().st_size > 1000


def test_one_weights_only_loader_allows_namespace_everywhere(released, tmp_path):
    """slotmim: used to refuse the Namespace that timm: accepted; now both read the file, and a file of no known
    layout is named with its key prefixes and the layouts known."""
    other = tmp_path / "other.pth"
    import argparse

    torch.save({"args": argparse.Namespace(x=1), "net": {"layer1.weight": torch.zeros(2), "fc.bias": torch.zeros(1)}},
               other)
    text = _one_line(load_encoder, f"slotmim:{other}")
    assert "matches no known layout: it holds args, net{layer1.(1), fc.(1)}; known layouts:" in text
    assert "CVMI-Lab SlotMIM ckpt_epoch_*.pth" in text and "refused" not in text
    text = _one_line(load_encoder, f"timm:{TINY}@{other}")
    assert "holds no tensor state dict" in text or "lacks" in text
    text = _one_line(load_encoder, f"timm:vit_small_patch16_224@{released['ref']}", img_size=SIZE)
    assert "does not match the architecture" in text
    sd = {f"weird.{k}": v for k, v in vit(TINY).state_dict().items()}
    sd.update({f"other.{i}": torch.zeros(1) for i in range(200)})
    save_file(sd, str(tmp_path / "weird.safetensors"))
    text = _one_line(load_encoder, f"timm:{TINY}@{tmp_path / 'weird.safetensors'}")
    assert "its tensors have the key prefixes" in text and "weird.(150)" in text and "known layouts:" in text


# ------------------------------------------------------------------------------------- item 3, 10, 11
def test_convert_cvmi_lab_to_a_timm_model_folder(released, images, tmp_path):
    previous = os.umask(0o022)
    try:
        summary = convert(released["ref"], tmp_path / "slotmim-ref")
    finally:
        os.umask(previous)
    folder = tmp_path / "slotmim-ref"
    assert summary["num_prototypes"] == 16 and summary["method"] == "slotmim" and summary["step"] == "800"
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.heads.safetensors", "model.safetensors"]
    assert all(os.stat(p).st_mode & 0o777 == 0o644 for p in folder.iterdir())  # item 11: the umask, not 0600
    config = json.loads((folder / "config.json").read_text())
    assert config["architecture"] == TINY and config["model_args"] == {"img_size": SIZE, "patch_size": 16,
                                                                       "depth": 12, "num_classes": 0}
    enc = load_encoder(f"slotmim:{folder}", img_size=SIZE)
    original = load_encoder(f"slotmim:{released['ref']}", img_size=SIZE)
    torch.testing.assert_close(enc.prototype_scores(images), original.prototype_scores(images))
    assert enc.encoder_id == original.encoder_id and enc.info["method"] == "slotmim"
    # timm alone, in a fresh process, loads the folder as it is
    torch.save(images, tmp_path / "x.pt")
    code = ("import sys, torch, timm; m = timm.create_model('local-dir:' + sys.argv[1], pretrained=True).eval(); "
            "x = torch.load(sys.argv[2]); m = m.eval(); "
            "n = (x - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / "
            "torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1); "
            "torch.save(m.forward_features(n), sys.argv[3]); print(type(m).__name__, m.patch_embed.img_size)")
    proc = subprocess.run([sys.executable, "-c", code, str(folder), str(tmp_path / "x.pt"), str(tmp_path / "y.pt")],
                          capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": ""})
    assert proc.returncode == 0, proc.stderr[-1500:]
    assert proc.stdout.split()[0] == "VisionTransformer"
    torch.testing.assert_close(torch.load(tmp_path / "y.pt"), original.forward_tokens(images))


@pytest.mark.parametrize("name, method", [("dino", "dino"), ("ibot", "ibot"), ("mae", "mae")])
def test_convert_official_formats_carries_the_method(released, tmp_path, name, method):
    summary = convert(released[name], tmp_path / name)
    assert summary["method"] == method and summary["heads"] is None and summary["step"] in ("100", "799")
    tensors = load_file(str(tmp_path / name / "model.safetensors"))
    assert len(tensors) == 150  # the old docs' snippet wrote a 16-byte file with none for MAE
    enc = load_encoder(f"slotmim:{tmp_path / name}", img_size=224)
    assert enc.info["method"] == method and not enc.has_prototypes
    direct = load_encoder(f"timm:{TINY}@{released[name]}", img_size=224)
    assert enc.encoder_id == direct.encoder_id  # the export is the same encoder as the file it came from


def test_convert_refusals_are_one_line(released, tmp_path):
    junk = tmp_path / "junk.pth"
    torch.save({"epoch": 3, "notes": "x"}, junk)
    assert "holds no backbone state dict this tool knows: it holds epoch, notes; known layouts:" in _one_line(
        convert, junk, tmp_path / "out")
    cnn = tmp_path / "resnet.safetensors"
    save_file({"conv1.weight": torch.zeros(4, 3, 3, 3)}, str(cnn))
    assert "holds no plain ViT backbone (no cls_token" in _one_line(convert, cnn, tmp_path / "out")
    assert "says it was trained with dino, not mae" in _one_line(convert, released["dino"], tmp_path / "o",
                                                               method="mae")
    result = CliRunner().invoke(app, ["convert", str(junk), str(tmp_path / "out")])
    assert result.exit_code == 2 and result.output.count("\n") == 1 and not (tmp_path / "out").exists()
    result = CliRunner().invoke(app, ["convert", str(released["ref"]), str(tmp_path / "cli")])
    assert result.exit_code == 0, result.output
    assert "CVMI-Lab SlotMIM (method slotmim, step 800)" in result.output and "16 prototypes" in result.output


def test_export_metadata_is_honoured_only_as_written(released, tmp_path):
    """Issue 26 item 13: timm_kwargs may hold only what an export writes; a step that is not a number is one line."""
    convert(released["dino"], tmp_path / "e")
    weights = tmp_path / "e" / "model.safetensors"
    tensors = load_file(str(weights))
    from safetensors import safe_open

    with safe_open(str(weights), framework="pt") as f:
        meta = f.metadata()
    target = tmp_path / "secret.pth"
    save_file(tensors, str(weights), metadata={**meta, "timm_kwargs": json.dumps({"checkpoint_path": str(target)})})
    text = _one_line(load_encoder, f"slotmim:{tmp_path / 'e'}")
    assert "holds 'checkpoint_path', which an export never writes" in text
    save_file(tensors, str(weights), metadata={**meta, "step": "abc"})
    assert _one_line(load_encoder, f"slotmim:{tmp_path / 'e'}") == \
        f"{weights}: its 'step' metadata is 'abc', not an integer; export it again"


# ------------------------------------------------------------------------------------- items 5-9
_ENCODERS: dict = {}  # one load per (spec, size): these tests are about labels and grouping, not loading


def _evaluate(spec: str, out: Path, value: float, kind="objectness", task="voc2012-val", metric="jaccard_void_bug",
              seed=None, img_size=SIZE, **extra):
    if (spec, img_size) not in _ENCODERS:
        _ENCODERS[(spec, img_size)] = load_encoder(spec, img_size=img_size)
    enc = _ENCODERS[(spec, img_size)]
    method, dataset = labels(enc, None, None)
    record = make_record(kind, spec, metric, value, method=method, pretrain_dataset=dataset, task=task, seed=seed,
                         **extra)
    write_result(out, kind, [record], encoder_info=enc.describe())
    return enc


def test_report_on_a_mixed_set_never_mixes_encoders(released, tmp_path):
    runs = tmp_path / "runs"
    # two checkpoint.pth of different methods (k-NN), a CVMI-Lab file plus its export (a run and its export),
    # a random-init ViT-S objectness point next to a random-init ViT-Tiny manipulation point (two architectures)
    knn = dict(kind="knn", task="inet-val", metric="top1", k=20, pool="mean", temperature=0.07)
    _evaluate(f"timm:{TINY}@{released['dino']}", runs / "knn-dino.json", 40.6, img_size=224, **knn)
    _evaluate(f"timm:{TINY}@{released['ibot']}", runs / "knn-ibot.json", 28.8, img_size=224, **knn)
    convert(released["ref"], tmp_path / "ref-export")
    for name, spec in (("ref", f"slotmim:{released['ref']}"), ("export", f"slotmim:{tmp_path / 'ref-export'}")):
        _evaluate(spec, runs / f"obj-{name}.json", 30.0 if name == "ref" else 31.0, map_kind="prototypes",
                  fraction=0.99)
    _evaluate("timm:vit_small_patch16_224", runs / "obj-vits.json", 20.0, map_kind="attention", fraction=0.9)
    for task in ("hammer", "door-open"):
        _evaluate(f"timm:{TINY}", runs / f"mw-tiny-{task}.json", 10.0, kind="manipulation", task=task,
                  metric="success_rate", seed=0, suite="metaworld")
    unknown = runs / "obj-unknown.json"  # a plain backbone file that does not say its method
    save_file({k: v.contiguous() for k, v in vit(TINY, seed=9).state_dict().items()},
              str(tmp_path / "checkpoint.safetensors"))
    _evaluate(f"timm:{TINY}@{tmp_path / 'checkpoint.safetensors'}", unknown, 12.0, map_kind="attention", fraction=0.9)
    (runs / "train").mkdir()
    (runs / "train" / "metrics.jsonl").write_text('{"step": 1, "loss": 3.2}\n{"step": 2, "loss": 3.1}\n')
    bad = {"schema": "slotmim-eval/result/v1", "records": [{"kind": "knn", "encoder": "x", "metric": ["top1"],
                                                            "value": 1.0, "method": {"a": 1}, "task": None}]}
    (runs / "bad.json").write_text(json.dumps(bad))
    null_task = {"kind": "knn", "encoder": "timm:y", "metric": "top5", "value": 2.0, "task": None}
    (runs / "null-task.jsonl").write_text(json.dumps(null_task) + "\n")

    summary = build_report([runs], tmp_path / "report")
    text = summary["markdown"].read_text()
    knn_table = text[text.index("### inet-val — top1"):].split("\n\n")[2]
    assert "| dino | ibot |" in knn_table.splitlines()[0].replace("pre-training data | ", "")
    assert "40.6" in knn_table and "28.8" in knn_table and "n=2" not in knn_table  # item 5: never averaged
    obj = text[text.index("map_kind=prototypes"):].split("\n\n")[1]
    assert "30.5 ± 0.7 (n=2)" not in obj and "30.5" in obj  # item 6: the run and its export are one sample
    assert f"unknown: timm:{TINY}@{tmp_path / 'checkpoint.safetensors'}" in text  # its own column, by its file
    assert len(summary["skipped"]) == 2 and any("metrics.jsonl (not a result file)" in s for s in summary["skipped"])
    assert any("bad.json" in s and "'metric' must be a string" in s for s in summary["skipped"])  # item 8, 26.11
    assert "Skipped 2 files that are not result files" in text
    assert summary["points"] == []  # item 7: ViT-S objectness is not paired with ViT-Tiny manipulation
    assert summary["unpaired"]["manipulation"] and summary["unpaired"]["objectness"]
    assert any("unpaired: " in n and "manipulation point(s) without objectness" in n for n in summary["notes"])
    # CLI form of the docs (item 8) and the /results page (items 8, 9)
    result = CliRunner().invoke(app, ["report", str(runs), "--out", str(tmp_path / "r2")])
    assert result.exit_code == 0, result.output
    assert "skipped 2 files that are not result files" in result.output
    page = results_page.load(runs)
    assert page["error"] is None and page["records"] == summary["num_records"] and len(page["skipped"]) == 2
    titles = [t["title"] for t in page["tables"]]
    assert "objectness: voc2012-val — jaccard_void_bug · protocol: map_kind=prototypes, fraction=0.99" in titles
    assert len(titles) == len(set(titles))  # item 9: no two tables under one heading


def test_scatter_pairs_on_encoder_identity(released, tmp_path):
    runs = tmp_path / "runs"
    for name, value in (("dino", 40.0), ("ibot", 30.0)):
        spec = f"timm:{TINY}@{released[name]}"
        _evaluate(spec, runs / f"obj-{name}.json", value, img_size=224, map_kind="attention", fraction=0.9)
        for seed in (0, 1):
            for task in ("hammer", "door-open"):
                _evaluate(spec, runs / f"mw-{name}-{task}-{seed}.json", value + seed, kind="manipulation", task=task,
                          metric="success_rate", seed=seed, img_size=224, suite="metaworld")
    # the same DINO weights as a backbone-only export: one encoder, so still one point
    convert(released["dino"], tmp_path / "dino-export")
    _evaluate(f"slotmim:{tmp_path / 'dino-export'}", runs / "obj-dino-export.json", 40.0, img_size=224,
              map_kind="attention", fraction=0.9)
    summary = build_report([runs], tmp_path / "report")
    points = {p["method"]: p for p in summary["points"]}
    assert set(points) == {"dino", "ibot"} and points["dino"]["seeds"] == 2
    assert points["dino"]["objectness"] == 40.0 and points["dino"]["success"] == pytest.approx(40.5)
    assert summary["unpaired"] == {"objectness": [], "manipulation": [], "no_identity": 0}


def test_teacher_from_cvmi_lab_file_through_the_slotmim_api(released):
    teacher = load_teacher(released["ref"])
    assert teacher.num_prototypes == 16 and teacher.source["source_format"] == "cvmi-lab-slotmim"
    assert teacher.source["source_args"]["dataset"] == "ImgList"


def test_slotmim_kind_points_released_baselines_to_timm(released):
    path = released["ibot"]
    assert _one_line(load_encoder, f"slotmim:{path}") == (
        f"{path} holds a ibot checkpoint in its repository's own format, which has no SlotMIM prototypes; "
        f"evaluate it as timm:<arch>@{path}, or convert it with `slotmim-eval convert {path} OUT`")


def test_scatter_pairs_pretraining_seeds_of_one_recipe_on_the_run_config(tmp_path):
    """Two pre-training seeds of one recipe (same config digest, different encoders) are one point whose x is the
    mean over both encoders; an encoder of another recipe with the same labels stays its own point."""
    from slotmim.checkpoint import config_digest
    from slotmim.config import load_preset

    cfg = load_preset("cpu-smoke").to_dict()
    other_seed = json.loads(json.dumps(cfg))
    other_seed["train"]["seed"] = 7
    other_recipe = json.loads(json.dumps(cfg))
    other_recipe["model"]["num_prototypes"] = 32
    assert config_digest(cfg) == config_digest(other_seed) != config_digest(other_recipe)
    runs = [("enc-a", config_digest(cfg), 40.0, 60.0), ("enc-b", config_digest(other_seed), 44.0, 64.0),
            ("enc-c", config_digest(other_recipe), 20.0, 30.0)]
    records = []
    for encoder_id, run_config, jaccard, success in runs:
        ids = dict(encoder_id=encoder_id, run_config=run_config)
        records.append(make_record("objectness", f"slotmim:{encoder_id}", "jaccard_void_bug", jaccard,
                                   method="slotmim", pretrain_dataset="coco-plus", task="voc2012-val",
                                   map_kind="attention", fraction=0.9, **ids))
        records += [make_record("manipulation", f"slotmim:{encoder_id}", "success_rate", success, method="slotmim",
                                pretrain_dataset="coco-plus", task=task, seed=0, suite="metaworld", **ids)
                    for task in ("hammer", "door-open")]
    write_result(tmp_path / "r.json", "mixed", records)
    summary = build_report([tmp_path], tmp_path / "out")
    points = sorted(summary["points"], key=lambda p: p["objectness"])
    assert [(p["objectness"], p["success"], p["seeds"]) for p in points] == [(20.0, 30.0, 1), (42.0, 62.0, 2)]


def test_convert_run_folders_checkpoints_exports_and_the_arch_option(released, tiny_catalog, tmp_path):
    """Every source kind `convert` accepts besides the released files (a slotmim-train run folder or checkpoint,
    an export folder or its .safetensors file, a state dict with --arch) and the refusals on the way there."""
    run = tmp_path / "run"
    assert train_main(["--catalog", str(tiny_catalog), *TINY_ARGS, "--batch-size", "8", "--max-steps", "1",
                 "--out", str(run)]) == 0
    # where the source is not something convert reads
    assert "does not exist; pass a checkpoint" in _one_line(convert, tmp_path / "none.pt", tmp_path / "o")
    assert "onto itself" in _one_line(convert, released["ref"], released["ref"])
    (tmp_path / "empty").mkdir()
    assert "neither an export (config.json + model.safetensors) nor a run folder" in _one_line(
        convert, tmp_path / "empty", tmp_path / "o")
    # a run folder is its checkpoints/last.pt; its config names the architecture and method
    assert "drop --arch/--method" in _one_line(convert, run, tmp_path / "o", method="slotmim")
    from_run = convert(run, tmp_path / "from-run")
    assert from_run["format_name"] == "slotmim-train checkpoint"
    assert from_run["method"] == "slotmim" and from_run["heads"] is not None and from_run["num_prototypes"] > 0
    enc = load_encoder(f"slotmim:{run / 'checkpoints' / 'last.pt'}", img_size=SIZE)
    assert load_encoder(f"slotmim:{tmp_path / 'from-run'}", img_size=SIZE).encoder_id == enc.encoder_id
    # an export converts to a folder again, carrying its labels, run config and heads
    again = convert(tmp_path / "from-run", tmp_path / "again", pretrain_dataset="tiny")
    assert again["format_name"] == "slotmim export" and again["pretrain_dataset"] == "tiny"
    assert again["method"] == "slotmim" and again["num_prototypes"] == from_run["num_prototypes"]
    assert "says it was trained with slotmim, not mae" in _one_line(convert, tmp_path / "again", tmp_path / "o2",
                                                                   method="mae")
    file_again = convert(tmp_path / "again" / "model.safetensors", tmp_path / "third")
    assert file_again["format_name"] == "slotmim export" and file_again["folder"] == tmp_path / "third"
    assert load_encoder(f"slotmim:{tmp_path / 'third'}", img_size=SIZE).encoder_id == enc.encoder_id
    # a plain state dict with --arch: the name given is used, a wrong or non-ViT one refused
    plain = tmp_path / "plain.pth"
    torch.save({"model": released["backbone"].state_dict()}, plain)
    assert "--arch 'vit_nope' is not a timm architecture" in _one_line(convert, plain, tmp_path / "o3", arch="vit_nope")
    assert "convert writes ViT exports; resnet18 is a ResNet" in _one_line(convert, plain, tmp_path / "o3",
                                                                         arch="resnet18")
    named = convert(plain, tmp_path / "named", arch=TINY)
    assert named["format"] == "state-dict" and named["heads"] is None
    assert json.loads((tmp_path / "named" / "config.json").read_text())["architecture"] == TINY
