"""MAE / DINO / iBOT pieces against slow loop formulations of the reference implementations, and the
multi-crop views."""

import dataclasses
import io
import math
import random

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from slotmim.config import load_preset
from slotmim.errors import SlotMIMError
from slotmim.layers import create_vit, sincos_pos_embed, vit_tokens
from slotmim.method_config import IBOTConfig, MultiCropConfig
from slotmim.methods import build_method, method_class, method_names
from slotmim.methods.heads import DINOHead, IBOTHead, WeightNormLinear
from slotmim.methods.loss_dino import DINOClsLoss, cross_crop_loss
from slotmim.methods.loss_ibot import IBOTPatchLoss, masked_patch_loss
from slotmim.methods.loss_mae import mae_loss, patchify
from slotmim.methods.mae import random_masking
from slotmim.multicrop import IBOTMasking, MultiCropTransform
from tests.helpers.method_configs import method_cfg as _method_cfg

torch.set_num_threads(1)


def _loop_dino_loss(student, teacher_probs, ncrops, nglobal, student_temp):
    """main_dino.DINOLoss.forward as written there: chunks and a double loop."""
    s = (student / student_temp).chunk(ncrops)
    q = teacher_probs.chunk(nglobal)
    total, terms = 0.0, 0
    for iq in range(nglobal):
        for v in range(ncrops):
            if v == iq:
                continue
            total += torch.sum(-q[iq] * F.log_softmax(s[v], dim=-1), dim=-1).mean()
            terms += 1
    return total / terms


@pytest.mark.parametrize("ncrops,nglobal", [(12, 2), (2, 2), (5, 2)])
def test_cross_crop_loss_matches_the_loop(ncrops, nglobal):
    g = torch.Generator().manual_seed(0)
    batch, dim = 3, 17
    student = torch.randn(ncrops * batch, dim, generator=g, dtype=torch.float64)
    teacher = F.softmax(torch.randn(nglobal * batch, dim, generator=g, dtype=torch.float64) / 0.04, dim=-1)
    fast = cross_crop_loss(student, teacher, ncrops, nglobal, 0.1)
    assert torch.allclose(fast.double(), _loop_dino_loss(student, teacher, ncrops, nglobal, 0.1), atol=1e-5)


def test_dino_center_is_an_ema_of_the_teacher_mean():
    loss = DINOClsLoss(5, 0.1, 0.9)
    t = torch.randn(8, 5)
    loss.queue_center(loss.batch_center(t), torch.tensor(False))  # a skipped step: no update
    loss.apply_pending_center()
    assert torch.equal(loss.center, torch.zeros(1, 5))
    loss.queue_center(loss.batch_center(t), torch.tensor(True))
    assert torch.equal(loss.center, torch.zeros(1, 5))  # queued, applied at the next step's start
    loss.apply_pending_center()
    assert torch.allclose(loss.center, 0.1 * t.mean(0, keepdim=True))
    probs = loss.targets(t, 0.04)
    assert torch.allclose(probs, F.softmax((t - loss.center) / 0.04, dim=-1))


def _loop_ibot_patch_loss(student_patch, teacher_patch, masks, center, student_temp, temp):
    """iBOTLoss's v == q term: per crop, per-image masked mean, mean over images, mean over crops."""
    ngc = len(masks)
    s = (student_patch / student_temp).chunk(ngc)
    t = F.softmax((teacher_patch - center) / temp, dim=-1).chunk(ngc)
    total = 0.0
    for q in range(ngc):
        loss2 = torch.sum(-t[q] * F.log_softmax(s[q], dim=-1), dim=-1)
        mask = masks[q].flatten(-2, -1)
        loss2 = torch.sum(loss2 * mask.float(), dim=-1) / mask.sum(dim=-1).clamp(min=1.0)
        total += loss2.mean()
    return total / ngc


def test_masked_patch_loss_matches_the_loop():
    g = torch.Generator().manual_seed(1)
    ngc, batch, grid, dim = 2, 4, 3, 11
    student = torch.randn(ngc * batch, grid * grid, dim, generator=g, dtype=torch.float64)
    teacher = torch.randn(ngc * batch, grid * grid, dim, generator=g, dtype=torch.float64)
    masks = torch.rand(ngc, batch, grid, grid, generator=g) < 0.4
    masks[0, 1] = False  # an image without masked patches counts as 0
    loss = IBOTPatchLoss(dim, 0.1, 0.9).double()
    loss.center.normal_()
    flat = masks.flatten(0, 1).flatten(1)  # crop-major, the order the method uses
    fast = loss(student, teacher, flat, 0.05)
    slow = _loop_ibot_patch_loss(student, teacher, list(masks), loss.center, 0.1, 0.05)
    assert torch.allclose(fast.double(), slow, atol=1e-6)
    assert masked_patch_loss(student, teacher, torch.zeros_like(flat), 0.1) == 0  # nothing masked: 0


def test_mae_loss_and_patchify_match_the_reference_formulation():
    g = torch.Generator().manual_seed(2)
    images = torch.randn(2, 3, 32, 32, generator=g)
    p = 8
    # models_mae.patchify: reshape + einsum('nchpwq->nhwpqc')
    x = images.reshape(2, 3, 4, p, 4, p)
    ref = torch.einsum("nchpwq->nhwpqc", x).reshape(2, 16, p * p * 3)
    assert torch.equal(patchify(images, p), ref)
    pred = torch.randn(2, 16, p * p * 3, generator=g)
    mask = (torch.rand(2, 16, generator=g) < 0.75).float()
    total, count = 0.0, 0.0
    for b in range(2):
        for n in range(16):
            t = ref[b, n]
            t = (t - t.mean()) / (t.var() + 1e-6) ** 0.5
            total += mask[b, n] * ((pred[b, n] - t) ** 2).mean()
            count += mask[b, n]
    assert torch.allclose(mae_loss(pred, ref, mask, norm_pix=True), total / count, atol=1e-5)
    plain = (((pred - ref) ** 2).mean(-1) * mask).sum() / mask.sum()
    assert torch.allclose(mae_loss(pred, ref, mask, norm_pix=False), plain)


def test_random_masking_keeps_a_quarter_and_restores_order():
    ids_keep, ids_restore, mask = random_masking(3, 16, 0.75, torch.device("cpu"))
    assert ids_keep.shape == (3, 4) and mask.sum(1).tolist() == [12, 12, 12]
    for b in range(3):
        assert mask[b, ids_keep[b]].sum() == 0  # kept patches are the unmasked ones
        shuffled = torch.cat([ids_keep[b], torch.tensor([i for i in range(16) if i not in ids_keep[b]])])
        assert sorted(shuffled.tolist()) == list(range(16))
    assert torch.equal(torch.argsort(ids_restore, 1)[:, :4], ids_keep)


def test_sincos_position_embedding_formula():
    emb = sincos_pos_embed(8, 3)[0]
    assert emb.shape == (10, 8) and torch.equal(emb[0], torch.zeros(8))
    row, col = 1, 2  # token 1 + row * 3 + col
    omega = [1.0, 1 / 100.0]
    expected = [math.sin(col * o) for o in omega] + [math.cos(col * o) for o in omega]
    expected += [math.sin(row * o) for o in omega] + [math.cos(row * o) for o in omega]
    assert torch.allclose(emb[1 + row * 3 + col], torch.tensor(expected))


def test_weight_norm_linear_equals_torch_weight_norm_and_freezes_its_gain():
    layer = WeightNormLinear(6, 4, fixed_gain=True)
    assert not layer.weight_g.requires_grad and torch.equal(layer.weight_g, torch.ones(4, 1))
    ref = torch.nn.utils.parametrizations.weight_norm(torch.nn.Linear(6, 4, bias=False))
    with torch.no_grad():
        ref.parametrizations.weight.original0.copy_(layer.weight_g)
        ref.parametrizations.weight.original1.copy_(layer.weight_v)
    x = torch.randn(3, 6)
    assert torch.allclose(layer(x), ref(x), atol=1e-6)
    head = DINOHead(10, 32, hidden_dim=16, bottleneck_dim=6, norm_last_layer=False)
    assert head.last_layer.weight_g.requires_grad and len(head.last_layers()) == 2
    with torch.no_grad():
        out = head(torch.randn(5, 10))
        bound = float(head.last_layer.weight().norm(dim=1).max())
        assert out.shape == (5, 32) and float(out.abs().max()) <= bound + 1e-5


def test_ibot_head_shares_or_separates_the_patch_layer():
    shared = IBOTHead(10, 32, 64, shared=True, hidden_dim=16, bottleneck_dim=6)
    separate = IBOTHead(10, 32, 64, shared=False, hidden_dim=16, bottleneck_dim=6)
    tokens = torch.randn(2, 5, 10)
    assert shared.forward_patches(tokens).shape == (2, 5, 32) and len(shared.last_layers()) == 2
    assert separate.forward_patches(tokens).shape == (2, 5, 64) and len(separate.last_layers()) == 4
    assert torch.allclose(shared.forward_patches(tokens)[:, 0], shared(tokens[:, 0]), atol=1e-6)


def test_vit_tokens_equal_timm_and_replace_masked_patches():
    cfg = load_preset("ibot-cpu-smoke").model
    cfg.depth = 1
    vit = create_vit(cfg).eval()
    images = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        assert torch.allclose(vit_tokens(vit, images), vit.forward_features(images), atol=1e-6)
        small = vit_tokens(vit, torch.randn(2, 3, 32, 32))  # a local crop: 4x4 grid, resampled positions
        assert small.shape == (2, 1 + 16, 192)
        mask = torch.zeros(2, 8, 8, dtype=torch.bool)
        mask[0, 2:4, 3:6] = True
        token = torch.randn(1, 192)
        masked = vit_tokens(vit, images, mask, token)
        other = images.clone()
        other[0, :, 16:32, 24:48] = 0  # changing masked pixels changes nothing
        assert torch.allclose(masked, vit_tokens(vit, other, mask, token), atol=1e-5)
        assert not torch.allclose(masked[0], vit_tokens(vit, images)[0])
        assert torch.allclose(masked[1], vit_tokens(vit, images)[1], atol=1e-6)


def test_ibot_masking_follows_the_prediction_ratio_choices():
    masking = IBOTMasking((14, 14), IBOTConfig(pred_ratio=(0.0, 0.3), pred_ratio_var=(0.0, 0.2)))
    assert masking.min_patches == 16
    rng = random.Random(0)
    counts = [int(masking(rng).sum()) for _ in range(400)]
    zero = sum(c == 0 for c in counts)
    assert 140 < zero < 260  # ratio 0 is chosen half of the time
    nonzero = [c for c in counts if c]
    assert min(nonzero) >= 16 and max(nonzero) <= int(0.5 * 196) + 16
    assert 0.15 < np.mean(nonzero) / 196 < 0.45


def _jpeg(w=120, h=90):
    arr = (np.random.default_rng(0).random((h, w, 3)) * 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG")
    return buf.getvalue()


def test_multicrop_transform_shapes_kinds_and_determinism():
    cfg = MultiCropConfig(local_size=32)
    transform = MultiCropTransform(cfg, 64, IBOTMasking((8, 8), IBOTConfig()))
    a = transform(_jpeg(), random.Random(5))
    b = transform(_jpeg(), random.Random(5))
    assert len(a.globals_) == 2 and len(a.locals_) == 10
    assert a.globals_[0].shape == (3, 64, 64) and a.locals_[0].shape == (3, 32, 32)
    assert a.globals_[0].dtype == torch.uint8
    assert all(torch.equal(x, y) for x, y in zip(a.globals_ + a.locals_, b.globals_ + b.locals_))
    assert a.photometric == b.photometric and len(a.photometric) == 12
    assert len(a.masks) == 2 and a.masks[0].shape == (8, 8)
    # blur p 1.0 on global crop 1; solarisation only on global crop 2
    rng = random.Random(1)
    draws = [transform(_jpeg(), rng).photometric for _ in range(30)]
    from slotmim.photometric import SIGMA, SOLARIZE

    assert all(d[0][SIGMA] > 0 for d in draws)
    assert all(d[0][SOLARIZE] == 0 and all(x[SOLARIZE] == 0 for x in d[2:]) for d in draws)
    assert any(d[1][SOLARIZE] == 1 for d in draws)
    mae = MultiCropTransform(MultiCropConfig(global_crops=1, local_crops=0, photometric=False), 64)(_jpeg(), rng)
    assert len(mae.globals_) == 1 and not mae.locals_ and not mae.photometric and mae.masks is None


@pytest.mark.parametrize("name", ["mae-cpu-smoke", "dino-cpu-smoke", "ibot-cpu-smoke"])
def test_method_presets_build_and_validate(name):
    cfg = load_preset(name)
    assert cfg.method in method_names() and name.startswith(cfg.method)
    method = build_method(cfg)
    backbone = method.export_backbone()
    assert hasattr(backbone, "blocks") and backbone.embed_dim == 192
    if method.teacher is not None:  # teacher starts as the student, without gradients
        s = dict(method.student.named_parameters())
        assert all(torch.equal(p, s[n]) and not p.requires_grad for n, p in method.teacher.named_parameters())


def test_bad_method_settings_are_one_line_errors():
    from slotmim.errors import SlotMIMError

    cfg = load_preset("mae-cpu-smoke")
    with pytest.raises(SlotMIMError, match="unknown method 'byol'"):
        cfg.update({"method": "byol"}, "test")
    cfg = load_preset("mae-cpu-smoke")
    with pytest.raises(SlotMIMError, match="one crop per image"):
        cfg.update({"multicrop": {"local_crops": 2}}, "test")
    cfg = load_preset("dino-cpu-smoke")
    with pytest.raises(SlotMIMError, match="not a multiple of the patch size"):
        cfg.update({"multicrop": {"local_size": 30}}, "test")
    cfg = load_preset("ibot-cpu-smoke")
    with pytest.raises(SlotMIMError, match="same, non-zero length"):
        cfg.update({"ibot": {"pred_ratio": [0.3]}}, "test")
    cfg = load_preset("dino-cpu-smoke")
    with pytest.raises(SlotMIMError, match="multicrop.pos_interp must be one of dino, timm, got 'nearest'"):
        cfg.update({"multicrop": {"pos_interp": "nearest"}}, "test")


def test_to_crops_is_crop_major_and_normalised():
    from slotmim.layers import IMAGENET_MEAN, IMAGENET_STD
    from slotmim.multicrop import to_crops
    from slotmim.photometric import NUM_PARAMS

    g = torch.Generator().manual_seed(3)
    batch = {"globals": torch.randint(0, 256, (3, 2, 3, 16, 16), dtype=torch.uint8, generator=g),
             "locals": torch.randint(0, 256, (3, 4, 3, 8, 8), dtype=torch.uint8, generator=g),
             "masks": torch.rand(3, 2, 2, 2, generator=g) < 0.5}
    identity = torch.zeros(3, 6, NUM_PARAMS)
    identity[..., :4] = torch.arange(4.0)
    identity[..., 4:7] = 1.0  # brightness, contrast, saturation factors 1; hue 0; no gray/blur/solarize
    batch["photometric"] = identity
    crops = to_crops(batch, torch.device("cpu"))
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    assert crops.num_globals == 2 and crops.num_locals == 4 and crops.batch == 3
    for b in range(3):
        for c in range(2):
            expected = (batch["globals"][b, c].float() / 255 - mean) / std
            assert torch.allclose(crops.globals_[c * 3 + b], expected, atol=1e-5)
            assert torch.equal(crops.masks[c * 3 + b], batch["masks"][b, c])
        for c in range(4):
            expected = (batch["locals"][b, c].float() / 255 - mean) / std
            assert torch.allclose(crops.locals_[c * 3 + b], expected, atol=1e-5)


def _dino_interpolate_pos_encoding(pos_embed, npatch, w, h, patch_size):
    """vision_transformer.VisionTransformer.interpolate_pos_encoding of DINO (iBOT's is the same), step by step."""
    n = pos_embed.shape[1] - 1
    if npatch == n and w == h:
        return pos_embed
    class_pos_embed, patch_pos_embed, dim = pos_embed[:, 0], pos_embed[:, 1:], pos_embed.shape[-1]
    w0, h0 = w // patch_size + 0.1, h // patch_size + 0.1
    patch_pos_embed = F.interpolate(
        patch_pos_embed.reshape(1, int(math.sqrt(n)), int(math.sqrt(n)), dim).permute(0, 3, 1, 2),
        scale_factor=(w0 / math.sqrt(n), h0 / math.sqrt(n)), mode="bicubic")
    assert int(w0) == patch_pos_embed.shape[-2] and int(h0) == patch_pos_embed.shape[-1]
    patch_pos_embed = patch_pos_embed.permute(0, 2, 3, 1).view(1, -1, dim)
    return torch.cat((class_pos_embed.unsqueeze(0), patch_pos_embed), dim=1)


def _dino_tokens(backbone, images, masks=None, masked_embed=None):
    """DINO's / iBOT's prepare_tokens (iBOT: masked patch embeddings replaced), then the blocks and the norm."""
    batch, _, w, h = images.shape
    x = backbone.patch_embed.proj(images).flatten(2).transpose(1, 2)
    if masks is not None:
        x = torch.where(masks.flatten(1).unsqueeze(-1), masked_embed.to(x.dtype), x)
    x = torch.cat((backbone.cls_token.expand(batch, -1, -1), x), dim=1)
    x = x + _dino_interpolate_pos_encoding(backbone.pos_embed, x.shape[1] - 1, w, h,
                                           backbone.patch_embed.patch_size[0])
    return backbone.norm(backbone.blocks(x))


def _local_crop_setup(method: str, pos_interp: str):
    cfg = load_preset(f"{method}-cpu-smoke")
    cfg.model.depth, cfg.model.drop_path_rate, cfg.model.img_size = 1, 0.0, 64
    cfg.multicrop.local_crops, cfg.multicrop.local_size, cfg.multicrop.pos_interp = 2, 32, pos_interp
    cfg.head.out_dim, cfg.head.hidden_dim, cfg.head.bottleneck_dim, cfg.head.patch_out_dim = 64, 32, 16, 48
    torch.manual_seed(0)
    model = build_method(cfg).train()
    with torch.no_grad():  # a position table with structure at every scale, the same for student and teacher
        for net in (model.student, model.teacher):
            net.backbone.pos_embed.copy_(torch.randn(net.backbone.pos_embed.shape, generator=torch.Generator()
                                                     .manual_seed(1)))
        model.cls_loss.center.normal_(0, 0.1)
    g = torch.Generator().manual_seed(2)
    from slotmim.multicrop import Crops

    masks = torch.rand(4, 8, 8, generator=g) < 0.4 if method == "ibot" else None
    crops = Crops(globals_=torch.randn(4, 3, 64, 64, generator=g), locals_=torch.randn(4, 3, 32, 32, generator=g),
                  masks=masks, num_globals=2, num_locals=2)
    return cfg, model, crops


@pytest.mark.parametrize("method", ["dino", "ibot"])
def test_local_crop_losses_equal_the_official_position_interpolation(method):
    """multicrop.pos_interp = "dino" (the default): DINO's / iBOT's loss with local crops equals the loss of
    their own token path (interpolate_pos_encoding: bicubic, +0.1, no antialias); timm's resampling differs."""
    from slotmim.schedules import Schedules

    losses, grads = {}, {}
    for mode in ("dino", "timm"):
        cfg, model, crops = _local_crop_setup(method, mode)
        schedules = Schedules.from_config(cfg, 10, 100)
        out = model.compute_losses(crops, 50, schedules)
        out["loss"].backward()
        losses[mode], grads[mode] = out["loss"].detach(), model.student.backbone.pos_embed.grad.clone()
    cfg, model, crops = _local_crop_setup(method, "dino")
    temp = Schedules.from_config(cfg, 10, 100).teacher_temp_at(50)
    s, t = model.student, model.teacher
    n = crops.num_globals + crops.num_locals
    if method == "dino":
        s_cls = s.head(torch.cat([_dino_tokens(s.backbone, crops.globals_)[:, 0],
                                  _dino_tokens(s.backbone, crops.locals_)[:, 0]]))
        with torch.no_grad():
            t_cls = t.head(_dino_tokens(t.backbone, crops.globals_)[:, 0])
        official = model.cls_loss(s_cls, t_cls, n, crops.num_globals, temp)
    else:
        tokens = _dino_tokens(s.backbone, crops.globals_, crops.masks, s.mask_token)
        s_cls = s.head(torch.cat([tokens[:, 0], _dino_tokens(s.backbone, crops.locals_)[:, 0]]))
        s_patch = s.head.forward_patches(tokens[:, 1:])
        with torch.no_grad():
            t_tokens = _dino_tokens(t.backbone, crops.globals_)
            t_cls, t_patch = t.head(t_tokens[:, 0]), t.head.forward_patches(t_tokens[:, 1:])
        patch_temp = dataclasses.replace(Schedules.from_config(cfg, 10, 100), teacher_temp_start=
                                         cfg.ibot.warmup_teacher_patch_temp,
                                         teacher_temp=cfg.ibot.teacher_patch_temp).teacher_temp_at(50)
        official = (cfg.ibot.lambda1 * model.cls_loss(s_cls, t_cls, n, crops.num_globals, temp)
                    + cfg.ibot.lambda2 * model.patch_loss(s_patch, t_patch, crops.masks.flatten(1), patch_temp))
    official.backward()
    assert abs(losses["dino"].item() - official.item()) < 1e-6
    assert torch.allclose(grads["dino"], s.backbone.pos_embed.grad, rtol=1e-5, atol=1e-8)
    assert abs(losses["timm"].item() - official.item()) > 1e-4  # timm's antialiased resampling is another table


def test_dino_pos_embed_is_the_table_on_its_own_grid_and_refuses_nothing_else():
    from slotmim.layers import add_pos_embed, dino_pos_embed

    table = torch.randn(1, 1 + 49, 8)
    assert dino_pos_embed(table, 7, 7) is table
    assert dino_pos_embed(table, 3, 3).shape == (1, 10, 8)
    assert torch.equal(dino_pos_embed(table, 3, 3)[:, :1], table[:, :1])
    cfg = load_preset("dino-cpu-smoke").model
    cfg.depth = 1
    vit = create_vit(cfg).eval()
    x = torch.randn(2, 4, 4, vit.embed_dim)
    assert torch.equal(add_pos_embed(vit, x, "timm"), vit._pos_embed(x))
    assert not torch.allclose(add_pos_embed(vit, x, "dino"), vit._pos_embed(x))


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
