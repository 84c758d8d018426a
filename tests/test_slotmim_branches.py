"""Edge branches of the training package, each checked by value: method config checks, tiny method nets
(no local crops, compile wrappers), crops that fall back to the centre, schedules, the loader without masks
or with nothing decodable, shard names, and the shared layer's small helpers."""

from __future__ import annotations

import random

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from slotmim.config import ViewConfig, load_preset
from slotmim.data import StreamPlan, _arch_patch_size, check_shard_name, make_loader, open_catalog
from slotmim.errors import SlotMIMError
from slotmim.methods import build_method, method_class
from slotmim.methods.vit import sincos_pos_embed
from slotmim.model import sincos_pos_embed as grid_sincos
from slotmim.schedules import Schedules
from slotmim.views import overlapping_crops, random_resized_crop
from slotmim_data.atomic import pid_alive
from slotmim_data.catalogs import BadName, catalogs_root, inside
from tests.helpers.slotmim_catalogs import write_catalog

torch.set_num_threads(1)


def _method_cfg(method: str, **sections):
    cfg = load_preset(f"{method}-cpu-smoke")
    cfg.model.img_size, cfg.model.depth = 32, 1
    if method != "mae":
        cfg.multicrop.local_crops, cfg.multicrop.local_size = 2, 16
        cfg.head.out_dim, cfg.head.hidden_dim, cfg.head.bottleneck_dim = 32, 32, 16
    else:
        cfg.mae.decoder_dim, cfg.mae.decoder_depth, cfg.mae.decoder_heads = 32, 1, 2
    cfg.update(sections, "cfg")
    return cfg


@pytest.mark.parametrize("method, sections, message", [
    ("dino", {"multicrop": {"global_crops": 1}},
     "cfg: multicrop.global_crops must be >= 2 for dino (the teacher's views)"),
    ("ibot", {"multicrop": {"blur_p": [1.0, 0.1]}},
     "cfg: multicrop.blur_p needs 3 values (global crop 1, global crop 2, local crops), got [1.0, 0.1]"),
    ("dino", {"multicrop": {"photometric": False}}, "cfg: dino needs multicrop.photometric = true (its augmentations)"),
    ("mae", {"mae": {"decoder_dim": 30, "decoder_heads": 4}},
     "cfg: mae.decoder_dim 30 is not a multiple of mae.decoder_heads 4"),
    ("mae", {"mae": {"mask_ratio": 1.0}}, "cfg: mae.mask_ratio must be a finite number in (0, 1), got 1.0"),
    ("dino", {"multicrop": {"local_crops": -1}},
     "cfg: multicrop.local_crops must be a finite number in [0, 64], got -1"),
    ("ibot", {"ibot": {"pred_ratio": [0.6], "pred_ratio_var": [0.5]}},
     "cfg: each ibot.pred_ratio r needs 0 <= var <= r and r + var < 1"),
])
def test_method_config_errors(method, sections, message):
    with pytest.raises(SlotMIMError) as info:
        _method_cfg(method, **sections)
    assert str(info.value) == message


def test_unknown_method_class():
    with pytest.raises(SlotMIMError) as info:
        method_class("simclr")
    assert str(info.value) == "unknown method 'simclr'; expected one of dino, ibot, mae, slotmim"


def test_dino_and_ibot_without_local_crops():
    for method in ("dino", "ibot"):
        cfg = _method_cfg(method, multicrop={"local_crops": 0})
        torch.manual_seed(0)
        model = build_method(cfg).eval()
        images = torch.rand(2, 3, 32, 32)
        if method == "dino":
            logits = model.student(images)
            assert logits.shape == (2, 32)
        else:
            masks = torch.zeros(2, 4, 4, dtype=torch.bool)
            masks[:, :2] = True
            cls_logits, patch_logits = model.student(images, masks)
            assert cls_logits.shape == (2, 32) and patch_logits.shape[:2] == (2, 16)
            # masked patches are the mask token, not their pixels: changing those pixels changes nothing
            altered = images.clone()
            altered[:, :, :16] = 0.0
            same_cls, same_patches = model.student(altered, masks)
            torch.testing.assert_close(same_cls, cls_logits)
            torch.testing.assert_close(same_patches, patch_logits)
            assert not torch.allclose(model.student(altered, ~masks)[0], model.student(images, ~masks)[0])


def test_compile_wraps_student_and_teacher_forwards():
    for method, has_teacher in (("mae", False), ("dino", True)):
        model = build_method(_method_cfg(method))
        student_forward = model.student.forward
        teacher_forward = model.teacher.forward if has_teacher else None
        model.compile_()  # lazy: nothing compiles until a call
        assert model.student.forward._torchdynamo_orig_callable == student_forward
        if has_teacher:
            assert model.teacher.forward._torchdynamo_orig_callable == teacher_forward
        else:
            assert model.teacher is None


def test_sincos_position_embeddings():
    with pytest.raises(ValueError) as info:
        grid_sincos(6, 2, 2)
    assert str(info.value) == "a 2-D sin-cos position embedding needs a width divisible by 4, got 6"
    with_cls, without = sincos_pos_embed(8, 2), sincos_pos_embed(8, 2, cls_token=False)
    assert with_cls.shape == (1, 5, 8) and without.shape == (1, 4, 8)
    torch.testing.assert_close(with_cls[:, 1:], without)
    assert with_cls[0, 0].abs().sum() == 0


# ------------------------------------------------------------------------------------- views and schedules
@pytest.mark.parametrize("width, height, scale, ratio, box", [
    (100, 100, (1.0, 1.0), (2.0, 3.0), (0, 25, 100, 75)),  # image narrower than every ratio: full width
    (300, 100, (1.0, 1.0), (0.5, 1.0), (100, 0, 200, 100)),  # wider than every ratio: full height, centred
    (100, 100, (1.2, 1.3), (0.9, 1.1), (0, 0, 100, 100)),  # no crop of that area fits: the whole image
])
def test_random_resized_crop_falls_back_to_the_centre(width, height, scale, ratio, box):
    assert random_resized_crop(width, height, scale, ratio, random.Random(0)) == box


def test_overlapping_crops_give_up_on_one_crop_twice():
    cfg = ViewConfig(crop_scale=(0.0001, 0.0001), crop_ratio=(1.0, 1.0), min_overlap=0.5)
    first, second = overlapping_crops(10_000, 10_000, cfg, random.Random(0), attempts=3)
    assert first == second and first[2] - first[0] == 100


def test_teacher_temperature_with_one_warmup_epoch():
    cfg = load_preset("cpu-smoke")
    cfg.loss.warmup_teacher_temp_epochs = 1
    schedules = Schedules.from_config(cfg, steps_per_epoch=10, total_steps=100)
    assert schedules.teacher_temp_at(0) == schedules.teacher_temp_at(9) == cfg.loss.warmup_teacher_temp
    assert schedules.teacher_temp_at(10) == cfg.loss.teacher_temp


# ------------------------------------------------------------------------------------- the loader
def test_loader_without_masks(tiny_catalog):
    cfg = load_preset("cpu-smoke")
    cfg.update({"mask": {"enabled": False}, "loss": {"use_within": False}, "train": {"batch_size": 8,
                                                                                   "shuffle_buffer": 16}}, "cfg")
    batches = list(make_loader(open_catalog(tiny_catalog), cfg, 0, 1, StreamPlan(epoch=0), num_workers=0))
    assert len(batches) == 5
    assert all("mask1" not in b and "mask2" not in b and b["view1"].shape == (8, 3, 64, 64) for b in batches)


def test_loader_stops_when_nothing_decodes(tmp_path):
    catalog = write_catalog(tmp_path / "broken", num_images=1004, per_shard=1004, corrupt=tuple(range(1004)),
                            size=(8, 8))
    cfg = load_preset("cpu-smoke")
    cfg.train.batch_size, cfg.train.shuffle_buffer = 4, 1
    loader = make_loader(open_catalog(catalog), cfg, 0, 1, StreamPlan(epoch=0), num_workers=0)
    with pytest.raises(SlotMIMError) as info:
        next(iter(loader))
    text = str(info.value)
    assert text.startswith("1000 samples in a row failed to decode (last: ")
    assert text.endswith("); are the shards JPEG webdataset tars?") and "000000.tar" in text


@pytest.mark.parametrize("name", [3, "", "a\x00b", "a\\b"])
def test_shard_names_that_are_not_file_names(name, tmp_path):
    with pytest.raises(SlotMIMError) as info:
        check_shard_name(name, tmp_path / "catalog.parquet")
    assert str(info.value) == (f"catalog {tmp_path / 'catalog.parquet'}: shard {name!r} is not a file name under "
                               "shards/; rebuild it with `builders build`")


def test_catalog_rows_without_a_shard(tmp_path):
    path = tmp_path / "catalog.parquet"
    pq.write_table(pa.table({"shard": pa.array(["000000.tar", None], pa.string())}), path)
    with pytest.raises(SlotMIMError) as info:
        open_catalog(path)
    assert str(info.value) == f"catalog {path} has rows without a shard; rebuild it with `builders build`"


def test_patch_size_from_the_arch_name():
    assert _arch_patch_size("vit_small_patch14_dinov2") == 14
    with pytest.raises(SlotMIMError) as info:
        _arch_patch_size("deit_tiny")
    assert str(info.value) == "cannot tell the patch size of 'deit_tiny'; set model.patch_size in the preset"


# ------------------------------------------------------------------------------------- shared helpers
def test_pid_alive_non_positive_pids():
    assert pid_alive(0) is False and pid_alive(-5) is False


def test_catalogs_root_and_names_that_leave_the_root(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOTMIM_CATALOGS", str(tmp_path / "env"))
    assert catalogs_root(tmp_path / "given") == tmp_path / "given"
    assert catalogs_root("") == tmp_path / "env"
    root = tmp_path / "out"
    root.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (root / "demo").symlink_to(tmp_path / "elsewhere" / "x")
    with pytest.raises(BadName) as info:
        inside(root, "demo")
    assert str(info.value) == (f"build name 'demo' resolves to {(tmp_path / 'elsewhere' / 'x').resolve()}, outside "
                               f"the output root {root.resolve()}")
    assert inside(root, "other") == root.resolve() / "other"


def test_init_helpers_on_a_vit_without_cls_token_position_embedding_or_biases():
    from timm.models.vision_transformer import VisionTransformer

    from slotmim.model import mae_init_
    from slotmim.model import xavier_init_ as _xavier_  # what MAE's decoder init calls

    torch.manual_seed(0)
    vit = VisionTransformer(img_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2, num_classes=0,
                            class_token=False, global_pool="avg", pos_embed="none", qkv_bias=False)
    assert vit.cls_token is None and vit.pos_embed is None and vit.blocks[0].attn.qkv.bias is None
    mae_init_(vit)
    for module in vit.modules():
        if isinstance(module, torch.nn.Linear) and module.bias is not None:
            assert module.bias.abs().sum() == 0
        if isinstance(module, torch.nn.LayerNorm):
            assert torch.equal(module.weight, torch.ones_like(module.weight))
    head = torch.nn.Sequential(torch.nn.Linear(4, 4, bias=False), torch.nn.LayerNorm(4), torch.nn.Linear(4, 2))
    torch.nn.init.constant_(head[1].weight, 3.0)
    torch.nn.init.constant_(head[2].bias, 1.0)
    _xavier_(head)
    assert head[0].bias is None and torch.equal(head[1].weight, torch.ones(4)) and head[2].bias.abs().sum() == 0
    assert head[0].weight.abs().max() <= (6 / 8) ** 0.5  # xavier-uniform bound sqrt(6 / (fan_in + fan_out))


def test_multicrop_parts():
    import io

    from PIL import Image

    from slotmim.method_config import IBOTConfig
    from slotmim.multicrop import IBOTMasking, MultiCropTransform

    with pytest.raises(ValueError) as info:
        IBOTMasking((4, 4), IBOTConfig(pred_ratio=(0.3,), pred_ratio_var=(0.1, 0.2)))
    assert str(info.value) == "ibot.pred_ratio and ibot.pred_ratio_var need the same length"
    cfg = _method_cfg("dino")
    buf = io.BytesIO()
    Image.new("RGB", (80, 60), (200, 40, 40)).save(buf, format="PNG")  # not a JPEG: no draft decoding
    crops = MultiCropTransform(cfg.multicrop, 32)(buf.getvalue(), random.Random(0))
    assert [tuple(v.shape) for v in crops.globals_] == [(3, 32, 32)] * 2
    assert [tuple(v.shape) for v in crops.locals_] == [(3, 16, 16)] * 2 and crops.masks is None


def test_samples_without_an_image_are_skipped_and_counted(tmp_path):
    import io
    import tarfile

    catalog = write_catalog(tmp_path / "c", num_images=8, per_shard=8, size=(40, 40))
    shard = catalog.parent / "shards" / "000000.tar"
    with tarfile.open(shard) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    with tarfile.open(shard, "w") as tar:  # a sample holding only a caption comes first
        info = tarfile.TarInfo("caption-only.txt")
        info.size = 5
        tar.addfile(info, io.BytesIO(b"hello"))
        for member, data in members:
            tar.addfile(member, io.BytesIO(data))
    cfg = load_preset("cpu-smoke")
    cfg.train.batch_size, cfg.train.shuffle_buffer = 4, 1
    batches = list(make_loader(open_catalog(catalog), cfg, 0, 1, StreamPlan(epoch=0), num_workers=0))
    assert len(batches) == 2 and [int(b["corrupt"]) for b in batches] == [1, 1]
    assert [int(b["cursor"]) for b in batches] == [5, 9]  # the caption sample was read, then passed over


@pytest.mark.parametrize("buffer_size", [1, 3, 8])
def test_shuffle_buffer_yields_each_sample_once(buffer_size, tiny_catalog):
    from slotmim.data import TwoViewStream

    cfg = load_preset("cpu-smoke")
    cfg.train.shuffle_buffer = buffer_size
    stream = TwoViewStream([], cfg, steps_per_epoch=1, batch_size=1, rank=0, world_size=1, plan=StreamPlan(0))
    out = list(stream._shuffled(iter(range(20)), random.Random(0)))
    # the buffer's last `buffer_size` samples stay in it when a finite stream ends (the real one is infinite)
    assert len(out) == 20 - buffer_size and len(set(out)) == len(out)
    if buffer_size == 1:
        assert out == list(range(19))  # a one-sample buffer keeps the order
