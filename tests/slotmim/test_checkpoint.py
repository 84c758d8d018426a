"""Checkpoint and weight files branch by branch: tiny slotmim-train checkpoints made in-process (SlotMIM and MAE,
ViT at 32 px, one block), their exports, damaged or foreign files (one-line errors), and the evaluation
encoders built from them."""

from __future__ import annotations

import fractions
import json
import os
import pickle
import random
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from evals.encoder import Encoder, torch_threads
from evals.encoders import load_encoder
from evals.errors import EvalInputError
from evals.weights import load_timm_weights, read_state_dict, unwrap_state_dict
from slotmim.checkpoint import CHECKPOINT_FORMAT, read_checkpoint, rng_state, set_rng_state
from slotmim.config import load_preset
from slotmim.errors import SlotMIMError
from slotmim.export import create_timm_backbone, export_teacher, heads_path
from slotmim.methods import build_method
from slotmim.safeload import UnsafePickleError, load_weights_only
from slotmim.teacher import NoPrototypesError, load_teacher
from slotmim_core.errors import UserError

SIZE = 32


def _tiny_cfg(method: str):
    cfg = load_preset("cpu-smoke" if method == "slotmim" else f"{method}-cpu-smoke")
    cfg.model.img_size, cfg.model.patch_size, cfg.model.depth = SIZE, 8, 1
    if method == "slotmim":
        cfg.model.num_prototypes, cfg.model.out_dim = 16, 32
        cfg.model.projector_hidden_dim = cfg.model.predictor_hidden_dim = 32
    elif method == "mae":
        cfg.mae.decoder_dim, cfg.mae.decoder_depth, cfg.mae.decoder_heads = 32, 1, 2
    else:
        cfg.multicrop.local_crops, cfg.multicrop.local_size = 2, 16
        cfg.head.out_dim, cfg.head.hidden_dim, cfg.head.bottleneck_dim = 32, 32, 16
    cfg.validate("test")
    return cfg


def _write_checkpoint(path, method: str, pretrain_dataset: str | None):
    torch.manual_seed(0)
    cfg = _tiny_cfg(method)
    model = build_method(cfg)
    ckpt = {"format": CHECKPOINT_FORMAT, "version": 2, "config": cfg.to_dict(), "model": model.state_dict(),
            "step": 3}
    if pretrain_dataset:
        ckpt["pretrain_dataset"] = pretrain_dataset
    torch.save(ckpt, path)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    slot = _write_checkpoint(root / "slotmim.pt", "slotmim", None)
    mae = _write_checkpoint(root / "mae.pt", "mae", "toy-recipe")
    dino = _write_checkpoint(root / "dino.pt", "dino", None)
    backbone, heads = export_teacher(slot, root / "export" / "teacher.safetensors")
    return {"root": root, "slotmim": slot, "mae": mae, "dino": dino, "export": backbone, "heads": heads}


@pytest.fixture()
def images():
    return torch.rand(2, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(0))


def _message(exc_type, fn, *args, **kwargs) -> str:
    with pytest.raises(exc_type) as info:
        fn(*args, **kwargs)
    text = str(info.value)
    assert "\n" not in text
    return text


# ------------------------------------------------------------------------------------- pickles
def test_bare_pickle_globals_are_named_through_memo_and_stack_global(tmp_path):
    path = tmp_path / "many.pt"
    with open(path, "wb") as f:  # more pickles back to back than the scanner reads; protocol 4: STACK_GLOBAL
        for _ in range(9):  # module and name strings come from the memo (BINGET): they were pushed before
            pickle.dump(["fractions", "Fraction", fractions.Fraction(1, 3)], f, protocol=4)
    assert _message(UnsafePickleError, load_weights_only, path) == (
        f"checkpoint {path} refused: it pickles Python objects (fractions.Fraction) that only full unpickling "
        "loads, and unpickling can run arbitrary code; re-save its tensors as a plain state dict or .safetensors "
        "in a trusted environment (docs/evals.md, 'Files that need full pickle')")


def test_not_a_checkpoint(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, path)
    assert _message(SlotMIMError, read_checkpoint, path) == \
        f"{path} is not a slotmim-train checkpoint (no format='slotmim-train-checkpoint' entry; it holds weights(1))"
    torch.save([torch.zeros(2)], path)
    assert _message(SlotMIMError, read_checkpoint, path) == (
        f"{path} is not a slotmim-train checkpoint (no format='slotmim-train-checkpoint' entry; it holds a list, "
        "not a dict)")


def test_a_reference_checkpoint_is_named_as_one(tmp_path):
    path = tmp_path / "ckpt_epoch_10.pth"  # the CVMI-Lab layout: momentum encoder and patch prototypes
    torch.save({"model": {"module.encoder_k.cls_token": torch.zeros(1, 1, 4),
                          "module.grouping_k.prototypes_patch.weight": torch.zeros(8, 4)}, "epoch": 10}, path)
    assert _message(SlotMIMError, read_checkpoint, path) == (
        f"{path} is a CVMI-Lab SlotMIM checkpoint, not a slotmim-train checkpoint: evaluate it as slotmim:{path} "
        f"or convert it with `slotmim-eval convert {path} OUT`")


def test_config_digest_of_a_config_without_a_train_table():
    """A checkpoint config may leave [train] out (its defaults apply): the digest is still taken, and only a
    train table's seed is ignored."""
    from slotmim.checkpoint import config_digest

    bare = {"method": "mae", "model": {"depth": 1}}
    assert config_digest(bare) == config_digest(json.loads(json.dumps(bare)))
    assert len(config_digest(bare)) == 16 and config_digest(bare) != config_digest({**bare, "method": "dino"})
    assert config_digest({**bare, "train": {"seed": 1}}) == config_digest({**bare, "train": {"seed": 2}}) == \
        config_digest({**bare, "train": {}}) != config_digest(bare)


def test_rng_state_version_1_lists_restore_the_same_streams():
    random.seed(11)
    np.random.seed(12)
    torch.manual_seed(13)
    state = rng_state()
    expected = (random.random(), float(np.random.rand()), float(torch.rand(1)))
    py, npy = state["python"], state["numpy"]
    version_1 = {  # how version-1 checkpoints stored them: nested lists
        "python": [py["version"], py["state"].tolist(), py["gauss_next"]],
        "numpy": [npy["kind"], npy["keys"].tolist(), npy["pos"], npy["has_gauss"], npy["cached_gaussian"]],
        "torch": state["torch"],
    }
    random.seed(0)
    np.random.seed(0)
    set_rng_state(version_1)
    assert (random.random(), float(np.random.rand()), float(torch.rand(1))) == expected
    set_rng_state(state)
    assert (random.random(), float(np.random.rand()), float(torch.rand(1))) == expected


# ------------------------------------------------------------------------------------- teachers and exports
def test_method_without_prototypes_has_no_teacher(files):
    path = files["mae"]
    assert _message(NoPrototypesError, load_teacher, path) == (
        f"checkpoint {path} was trained with mae, which has no SlotMIM prototypes; "
        "load its backbone with slotmim.checkpoint.load_backbone or `slotmim-train export` it")


def test_export_target_that_is_not_an_export_folder_is_refused(files, tmp_path):
    out = tmp_path / "teacher.pt"
    out.write_text("someone's file")
    assert _message(SlotMIMError, export_teacher, files["slotmim"], out) == \
        f"export target {out} exists and is not an export folder; pass a new folder name"
    assert out.read_text() == "someone's file"
    (tmp_path / "x.safetensors").mkdir()
    assert _message(SlotMIMError, export_teacher, files["slotmim"], tmp_path / "x.safetensors") == (
        f"export target {tmp_path / 'x.safetensors'} is a folder; pass a new name (a folder export takes a path "
        "without .safetensors)")


def test_create_timm_backbone_errors(files, tmp_path, images):
    missing = tmp_path / "none.safetensors"
    assert _message(SlotMIMError, create_timm_backbone, missing) == \
        f"exported backbone {missing} does not exist; write it with `slotmim-train export CKPT OUT`"
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign), metadata={"format": "something-else"})
    assert _message(SlotMIMError, create_timm_backbone, foreign) == (
        f"{foreign} is not a slotmim export (metadata format='something-else', expected 'slotmim-teacher-backbone')")
    model = create_timm_backbone(files["export"])  # and the real export rebuilds with plain timm
    teacher = load_teacher(files["slotmim"])
    torch.testing.assert_close(model.forward_features(images), teacher.backbone.forward_features(images))


def _export_copy(files, tmp_path, heads: dict | None = None, heads_meta: dict | None = None):
    out = tmp_path / "copy.safetensors"
    out.write_bytes(files["export"].read_bytes())
    if heads is not None:  # the copy's heads belong to its backbone (same pair id): only their content is damaged
        with safe_open(str(out), framework="pt") as handle:
            pair = (handle.metadata() or {}).get("pair")
        save_file(heads, str(heads_path(out)), metadata={**({"pair": pair} if pair else {}), **(heads_meta or {})})
    return out


def test_load_teacher_from_damaged_heads(files, tmp_path):
    good = load_file(str(files["heads"]))
    config = json.dumps(_tiny_cfg("slotmim").to_dict())
    out = _export_copy(files, tmp_path)
    assert _message(SlotMIMError, load_teacher, out) == (
        f"{heads_path(out)} is missing: load_teacher needs the heads file written next to copy.safetensors "
        "by `slotmim-train export`")
    out = _export_copy(files, tmp_path, good, {"config": "[1, 2]"})
    assert _message(SlotMIMError, load_teacher, out) == (
        f"heads file {heads_path(out)}: its 'config' metadata is not a table; "
        "write it again with `slotmim-train export`")
    no_prototypes = {k: v for k, v in good.items() if k != "prototype_layer.weight"}
    out = _export_copy(files, tmp_path, no_prototypes, {"config": config})
    assert _message(SlotMIMError, load_teacher, out) == (
        f"heads file {heads_path(out)} lacks prototype_layer.weight; write it again with `slotmim-train export`")
    out = _export_copy(files, tmp_path, {**good, "prototype_layer.weight": torch.zeros(8, 4)}, {"config": config})
    assert _message(SlotMIMError, load_teacher, out) == (
        f"heads file {heads_path(out)}: prototype_layer.weight has shape (8, 4), its config wants "
        f"{tuple(good['prototype_layer.weight'].shape)}; the file is damaged or was edited")


def test_load_teacher_from_unreadable_config_metadata_and_edited_teacher_weights(files, tmp_path):
    out = _export_copy(files, tmp_path, load_file(str(files["heads"])), {"config": "{not json"})
    assert _message(SlotMIMError, load_teacher, out) == (
        f"heads file {heads_path(out)} has no readable 'config' metadata (JSONDecodeError); "
        "write it again with `slotmim-train export`")
    ckpt = torch.load(files["slotmim"], weights_only=True)
    name = next(k for k in ckpt["model"] if k.startswith("teacher.prototype_layer."))
    ckpt["model"][name] = torch.zeros(3, 3)
    edited = tmp_path / "edited.pt"
    torch.save(ckpt, edited)
    text = _message(SlotMIMError, load_teacher, edited)
    assert text.startswith(f"checkpoint {edited}: its teacher weights do not fit its own config (Error(s) in loading")
    assert text.endswith("; the file is damaged or was edited")


def test_load_teacher_from_converted_heads_checks_their_shapes(files, tmp_path):
    """Heads without a config (a conversion's): the shapes define the heads, and ones that do not fit are one line."""
    good = load_file(str(files["heads"]))
    out = _export_copy(files, tmp_path, good)
    teacher = load_teacher(out)  # no config: rebuilt from the tensors' shapes, the same teacher
    native = load_teacher(files["export"]).state_dict()
    assert teacher.state_dict().keys() == native.keys()
    for name, tensor in teacher.state_dict().items():
        torch.testing.assert_close(tensor, native[name])
    out = _export_copy(files, tmp_path, {k: v for k, v in good.items() if k != "prototype_layer.weight"})
    assert _message(SlotMIMError, load_teacher, out) == (
        f"heads file {heads_path(out)} lacks prototype_layer.weight; write it again with `slotmim-train export`")
    out = _export_copy(files, tmp_path, {**good, "prototype_layer.weight": torch.zeros(8, 4)})
    assert _message(SlotMIMError, load_teacher, out) == (
        f"heads file {heads_path(out)}: prototype_layer.weight has shape (8, 4), its projector gives 32-d "
        "features; the file is damaged")


# ------------------------------------------------------------------------------------- evaluation encoders
def test_slotmim_encoder_from_checkpoint_export_and_run_folder(files, images, tmp_path):
    native = load_encoder(f"slotmim:{files['slotmim']}", img_size=SIZE)
    assert native.has_prototypes and native.num_prototypes == 16
    assert native.info["init"] == "slotmim-checkpoint" and "pretrain_dataset" not in native.info  # none recorded
    assert (native.info["method"], native.info["step"], native.info["source_format"]) == \
        ("slotmim", 3, "slotmim-train-checkpoint")
    exported = load_encoder(f"slotmim:{files['export']}", img_size=SIZE)
    torch.testing.assert_close(exported.prototype_scores(images), native.prototype_scores(images))
    features, scores, prototypes = native.prototype_features(images)
    assert features.shape == (2, 16, 32) and scores.shape == (2, 16, 4, 4) and prototypes.shape == (16, 32)
    torch.testing.assert_close(features.norm(dim=-1), torch.ones(2, 16))
    empty_run = tmp_path / "run"
    (empty_run / "checkpoints").mkdir(parents=True)
    assert _message(EvalInputError, load_encoder, f"slotmim:{empty_run}") == (
        f"SlotMIM run folder {empty_run} holds no checkpoints/last.pt (nor an export's config.json + "
        "model.safetensors); pass the checkpoint file")


def test_method_checkpoint_encoder_at_its_size_and_another(files, images):
    same = load_encoder(f"slotmim:{files['mae']}", img_size=SIZE)
    assert {k: same.info[k] for k in ("init", "method", "step", "pretrain_dataset")} == \
        {"init": "slotmim-checkpoint", "method": "mae", "step": 3, "pretrain_dataset": "toy-recipe"}
    assert not same.has_prototypes and same.grid_size == (4, 4)
    larger = load_encoder(f"slotmim:{files['mae']}", img_size=48)
    assert larger.info["trained_img_size"] == SIZE and larger.grid_size == (6, 6)
    assert larger.forward_tokens(torch.rand(1, 3, 48, 48)).shape == (1, 1 + 36, same.embed_dim)
    # DINO's backbone takes any input size (dynamic_img_size, for its local crops): rebuilt as a plain ViT at the
    # size asked for, which here is its own
    dino = load_encoder(f"slotmim:{files['dino']}", img_size=SIZE)
    assert (dino.info["method"], dino.info["step"]) == ("dino", 3) and "pretrain_dataset" not in dino.info
    assert not getattr(dino.backbone, "dynamic_img_size", False)
    from slotmim.checkpoint import load_backbone

    trained, _ = load_backbone(files["dino"])
    assert trained.dynamic_img_size
    torch.testing.assert_close(dino.backbone.forward_features((images - dino._mean) / dino._std),
                               trained.forward_features((images - dino._mean) / dino._std))
    with pytest.raises(EvalInputError) as info:
        same.prototype_features(images)
    assert str(info.value) == (f"encoder slotmim:{files['mae']} has no prototypes; prototype maps and K̄ need a "
                               "SlotMIM checkpoint (slotmim:<checkpoint>)")


def test_export_without_heads_and_with_bad_metadata(files, tmp_path, images):
    backbone = load_file(str(files["export"]))
    plain = tmp_path / "plain.safetensors"  # minimal metadata: no step, dataset or method recorded
    save_file(backbone, str(plain), metadata={"timm_model": "vit_tiny_patch16_224",
                                              "timm_kwargs": json.dumps({"patch_size": 8, "depth": 1})})
    enc = load_encoder(f"slotmim:{plain}", img_size=SIZE)
    assert enc.info["init"] == "slotmim-export" and not {"step", "pretrain_dataset", "method"} & set(enc.info)
    torch.testing.assert_close(enc.forward_tokens(images), load_teacher(files["slotmim"]).backbone.forward_features(
        (images - enc._mean) / enc._std))
    save_file(backbone, str(plain), metadata={"format": "x"})
    assert _message(EvalInputError, load_encoder, f"slotmim:{plain}") == (
        f"{plain} carries no 'timm_model' metadata (not a slotmim-train export); load it as timm:<arch>@{plain}")
    save_file(backbone, str(plain), metadata={"timm_model": "vit_tiny_patch16_224", "timm_kwargs": "[8]"})
    assert _message(UserError, load_encoder, f"slotmim:{plain}") == (  # slotmim's own error, passed through
        f"{plain}: its timm_kwargs metadata is not a JSON object; export it again")


def test_encoder_input_and_pooling_errors(files, images):
    enc = load_encoder(f"slotmim:{files['mae']}", img_size=SIZE)
    with pytest.raises(ValueError) as info:
        enc.forward_tokens(images[:, :1])
    assert str(info.value) == "expected images B×3×H×W, got (2, 1, 32, 32)"
    with pytest.raises(EvalInputError) as info:
        enc.pooled(images, pool="max")
    assert str(info.value) == "unknown pooling 'max'; expected 'cls' or 'mean'"
    from timm.models.vision_transformer import VisionTransformer

    gap = VisionTransformer(img_size=SIZE, patch_size=8, embed_dim=32, depth=1, num_heads=2, num_classes=0,
                            class_token=False, global_pool="avg")
    no_cls = Encoder(gap, spec="test:gap", kind="timm", arch="vit", weights=None, img_size=SIZE)
    assert no_cls.num_prefix_tokens == 0 and not no_cls.has_cls_token
    with pytest.raises(EvalInputError) as info:
        no_cls.pooled(images, pool="cls")
    assert str(info.value) == "encoder test:gap has no CLS token; use pool 'mean'"
    assert no_cls.pooled(images, pool="mean").shape == (2, 32)


@pytest.mark.parametrize("img_size", [0, True, 32.0])
def test_img_size_must_be_a_positive_int(img_size):
    assert _message(EvalInputError, load_encoder, "timm:vit_tiny_patch16_224", img_size=img_size) == \
        f"img_size must be a positive number of pixels, got {img_size!r}"


def test_mean_and_std_override(files, images):
    default = load_encoder(f"slotmim:{files['mae']}", img_size=SIZE)
    custom = load_encoder(f"slotmim:{files['mae']}", img_size=SIZE, mean=(0.5, 0.5, 0.5))
    assert custom.mean == (0.5, 0.5, 0.5) and custom.std == default.std
    shifted = images + torch.tensor([0.015, 0.044, 0.094]).view(1, 3, 1, 1)  # 0.5 - ImageNet mean
    torch.testing.assert_close(custom.forward_tokens(shifted), default.forward_tokens(images), atol=1e-5, rtol=1e-4)


def test_state_dict_unwrapping_and_plain_modules(tmp_path):
    w = torch.ones(2, 2)
    nested = {"teacher": {"model": {"state_dict": {"module.weight": w, "module.bias": torch.zeros(2)}}}}
    assert set(unwrap_state_dict(nested)) == {"weight", "bias"}
    with pytest.raises(EvalInputError) as info:
        unwrap_state_dict([w], "list.pt")
    assert str(info.value).startswith(
        "weights file list.pt holds no tensor state dict (looked under teacher, target_encoder, model_ema, "
        "state_dict, model, module, backbone, encoder): it holds a list, not a dict; known layouts: a timm / DINO")
    assert "CVMI-Lab SlotMIM ckpt_epoch_*.pth" in str(info.value)
    missing = tmp_path / "none.pth"
    assert _message(EvalInputError, read_state_dict, missing) == \
        f"weights file {missing} does not exist; pass an existing local file (nothing is downloaded)"
    linear = torch.nn.Linear(2, 2)  # not a VisionTransformer: loaded as it is, no timm conversion
    assert load_timm_weights(linear, {"weight": w, "bias": torch.zeros(2)}, "x") == \
        {"unexpected_keys": 0, "loaded_tensors": 2}
    torch.testing.assert_close(linear.weight, w)


def test_torch_threads():
    before = torch.get_num_threads()
    with torch_threads(None):
        assert torch.get_num_threads() == before
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


# ------------------------------------------------------------------------------------- pictures
def test_map_pictures_and_prototype_segments(files, tmp_path):
    from PIL import Image

    from evals.pictures import map_grid, prototype_segments

    slot = load_encoder(f"slotmim:{files['slotmim']}", img_size=SIZE)
    images = (torch.rand(3, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(1)) * 255).to(torch.uint8)
    images[2] = 128  # one flat image
    made = {}
    made["prototypes"] = map_grid(slot, images, tmp_path / "p.png", kind="prototypes", fraction=0.5, columns=2)
    mae = load_encoder(f"slotmim:{files['mae']}", img_size=SIZE)
    made["attention"] = map_grid(mae, images, tmp_path / "a.png", kind="auto", columns=2)  # no prototypes: heads
    with pytest.raises(EvalInputError) as info:
        prototype_segments(slot, images, tmp_path / "s.png", prototypes=[0, 99])
    assert str(info.value) == "prototype index 99 out of range; the encoder has 16 prototypes"
    assert not (tmp_path / "s.png").exists()
    made["segments"] = prototype_segments(slot, images, tmp_path / "s.png", prototypes=[3, 0], top=2, batch_size=2)
    for name, path in made.items():
        with Image.open(path) as png:
            assert png.format == "PNG" and png.size[0] > 100 and png.size[1] > 50, name
    with pytest.raises(EvalInputError) as info:
        prototype_segments(mae, images, tmp_path / "x.png")
    assert str(info.value) == (f"encoder slotmim:{files['mae']} has no prototypes; segment retrieval needs a "
                               "slotmim:<checkpoint> encoder")


def test_segments_command_with_chosen_prototypes(files, tmp_path):
    from typer.testing import CliRunner

    from evals.cli import app
    from tests.helpers.voc_trees import ORACLE_SCENES, write_voc_tree

    voc = write_voc_tree(tmp_path / "data", ORACLE_SCENES, size=(64, 64), void_width=1)
    common = ["segments", "-e", f"slotmim:{files['slotmim']}", "--voc-root", str(voc), "--img-size", str(SIZE),
              "--num-images", "3", "--top", "2"]
    out = tmp_path / "segments.png"
    result = CliRunner().invoke(app, [*common, "--prototypes", "2, 5,", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert result.output.strip() == f"wrote {out}" and out.stat().st_size > 1000
    bad = CliRunner().invoke(app, [*common, "--prototypes", "2,x", "--out", str(tmp_path / "bad.png")])
    assert bad.exit_code == 2 and bad.output.strip() == "error: --prototypes '2,x': expected comma-separated integers"
    assert not (tmp_path / "bad.png").exists()


# ------------------------------------------------------------------------------------- export folders (issue 24)
def test_export_folder_loads_in_timm_alone_and_is_replaced_as_a_pair(files, images, tmp_path):
    """A patch-8, 32 px, one-block export: config.json carries the true kwargs, so timm's local-dir loader builds
    exactly this model in a fresh process; a later export onto the folder replaces backbone and heads together."""
    folder = tmp_path / "teacher"
    previous = os.umask(0o027)
    try:
        backbone_file, heads_file = export_teacher(files["slotmim"], folder)
    finally:
        os.umask(previous)
    assert (backbone_file, heads_file) == (folder / "model.safetensors", folder / "model.heads.safetensors")
    assert {p.name: os.stat(p).st_mode & 0o777 for p in folder.iterdir()} == {
        "config.json": 0o640, "model.safetensors": 0o640, "model.heads.safetensors": 0o640}
    config = json.loads((folder / "config.json").read_text())
    assert config["model_args"] == {"img_size": SIZE, "patch_size": 8, "depth": 1, "num_classes": 0}
    assert config["slotmim"]["method"] == "slotmim" and config["pretrained_cfg"]["input_size"] == [3, SIZE, SIZE]
    teacher = load_teacher(files["slotmim"])
    x = (images - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor([0.229, 0.224, 0.225]).view(
        1, 3, 1, 1)
    torch.save(x, tmp_path / "x.pt")
    code = ("import sys, torch, timm; m = timm.create_model('local-dir:' + sys.argv[1], pretrained=True).eval(); "
            "torch.save(m.forward_features(torch.load(sys.argv[2])), sys.argv[3]); "
            "print(m.patch_embed.patch_size[0], len(m.blocks), m.patch_embed.img_size[0])")
    proc = subprocess.run([sys.executable, "-c", code, str(folder), str(tmp_path / "x.pt"), str(tmp_path / "y.pt")],
                          capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": ""})
    assert proc.returncode == 0, proc.stderr[-1500:]
    assert proc.stdout.split() == ["8", "1", str(SIZE)]
    torch.testing.assert_close(torch.load(tmp_path / "y.pt"), teacher.backbone.forward_features(x))
    exported = load_encoder(f"slotmim:{folder}", img_size=SIZE)
    native = load_encoder(f"slotmim:{files['slotmim']}", img_size=SIZE)
    torch.testing.assert_close(exported.prototype_scores(images), native.prototype_scores(images))
    assert exported.encoder_id == native.encoder_id and exported.info["run_config"] == native.info["run_config"]
    # MAE exported onto the same folder: its backbone, and no stale SlotMIM heads beside it
    export_teacher(files["mae"], folder)
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    assert not load_encoder(f"slotmim:{folder}", img_size=SIZE).has_prototypes
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no staging left
