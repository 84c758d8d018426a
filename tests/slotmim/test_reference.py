"""The training defaults against the reference code's formulation (CVMI-Lab/SlotMIM), term by term.

Each test recomputes a term the way the reference code does it, in slow per-element loops written
from its description (docs/training.md, "Defaults and where they come from"), and compares it with
what `slotmim` computes, gradients included. The networks (backbone, projector, prototypes,
predictor) are shared: what is under test is the loss, the pairing, the schedules and the init.

Rows refer to the audit's table (issue 11): 1 loss weights, 2 slot query mask, 3 within-view mean,
4 teacher-temperature warm-up, 5 backbone init, 6 predictor width, 7 the 4M setting, 8 Sinkhorn per view.
The last section tests slotmim/reference.py itself: the CVMI-Lab file format and its one-line refusals.
"""

import math
import random

import pytest
import torch
import torch.nn.functional as F
from torchvision.ops import roi_align

from slotmim.config import load_preset
from slotmim.errors import SlotMIMError
from slotmim.layers import mlp
from slotmim.methods.slotmim import SlotMIM, Views, patch_tokens
from slotmim.reference import _create_vit, infer_vit, projector_from_state, reference_teacher
from slotmim.schedules import Schedules
from tests.helpers import one_line_error
from tests.helpers.reference_formats import cvmi_slotmim, vit

torch.set_num_threads(1)

# (within, cross, slot) weight per term of each direction, slot already including the 2 tau factor
EXPECTED_WEIGHTS = {
    "slotmim-vitb16-coco-plus": (0.25, 0.25, 0.25 * 2 * 0.2),  # reference: group_loss_weight 0.5 -> 0.1 per slot term
    "slotmim-vitb16-coco-plus-sinkhorn": (0.25, 0.25, 0.25 * 2 * 0.2),
    "slotmim-vitb16-coco-plus-papertext": (0.5, 0.5, 1.0),  # Sec. 4.2: lambda_1 = 0.5, lambda_2 = 1
}


def tiny_config(preset: str):
    cfg = load_preset(preset)
    m = cfg.model
    m.arch, m.img_size, m.patch_size, m.depth = "vit_tiny_patch16_224", 32, 8, 1
    m.drop_path_rate, m.projector_hidden_dim, m.out_dim, m.num_prototypes = 0.0, 48, 24, 12
    m.predictor_hidden_dim = 40
    cfg.mask.min_patches = 2
    cfg.train.batch_size = 3
    return cfg


def random_views(batch: int, size: int, grid: int, seed: int = 0) -> Views:
    rng = random.Random(seed)
    g = torch.Generator().manual_seed(seed)
    crops = []
    for _ in range(2 * batch):
        w, h = rng.uniform(0.4, 0.8), rng.uniform(0.4, 0.8)
        x0, y0 = rng.uniform(0, 1 - w), rng.uniform(0, 1 - h)
        crops.append([x0, y0, x0 + w, y0 + h])
    masks = torch.rand(2 * batch, grid, grid, generator=g) < 0.4
    masks[:, 0, 0] = True  # at least one masked patch per image
    return Views(images=torch.randn(2 * batch, 3, size, size, generator=g), masks=masks,
                 crops=torch.tensor(crops), flips=torch.tensor([rng.random() < 0.5 for _ in range(2 * batch)]))


def prepared_model(cfg, seed: int = 0) -> SlotMIM:
    torch.manual_seed(seed)
    model = SlotMIM(cfg).train()
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():  # a teacher that is not the student, and a center that is not zero
        for p in model.teacher.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.02)
        model.center.copy_(torch.randn(model.center.shape, generator=g) * 0.05)
    return model


# ------------------------------------------------------------------------------------------------
# The reference's formulation, slow: python loops over images, patches, cells and slots (float64).


def softmax_list(values: torch.Tensor, temp: float) -> torch.Tensor:
    exps = torch.stack([torch.exp(v / temp) for v in values])
    return exps / exps.sum()


def ce(target: torch.Tensor, scores: torch.Tensor, temp: float) -> torch.Tensor:
    """-sum_c target_c log softmax(scores / temp)_c, one element at a time."""
    log_norm = torch.log(sum(torch.exp(s / temp) for s in scores))
    return -sum(t * (s / temp - log_norm) for t, s in zip(target, scores))


def sinkhorn_slow(rows: list[torch.Tensor], temp: float, iters: int) -> list[torch.Tensor]:
    """SwAV/DINOv2 Sinkhorn-Knopp over exactly these rows (one rank)."""
    count, protos = len(rows), len(rows[0])
    q = [[math.exp(float(rows[m][c]) / temp) for m in range(count)] for c in range(protos)]  # C x M
    total = sum(map(sum, q))
    q = [[v / total for v in row] for row in q]
    for _ in range(iters):
        q = [[v / sum(row) / protos for v in row] for row in q]
        cols = [sum(q[c][m] for c in range(protos)) for m in range(count)]
        q = [[q[c][m] / cols[m] / count for m in range(count)] for c in range(protos)]
    return [torch.tensor([q[c][m] * count for c in range(protos)], dtype=torch.float64) for m in range(count)]


def targets_slow(rows: list[torch.Tensor], center: torch.Tensor, temp: float, assign: str, iters: int):
    if assign == "sinkhorn":  # the reference balances each call's rows: one view's masked patches or aligned cells
        return sinkhorn_slow(rows, temp, iters)
    return [softmax_list(r - center, temp) for r in rows]


def reference_coords(crop, other, flipped) -> list[float]:
    """The reference loader's box: the crops' intersection in this view's [0, 1] coordinates, mirrored if flipped."""
    x0, y0 = max(crop[0], other[0]), max(crop[1], other[1])
    x1, y1 = max(min(crop[2], other[2]), x0), max(min(crop[3], other[3]), y0)
    w, h = crop[2] - crop[0], crop[3] - crop[1]
    box = [(x0 - crop[0]) / w, (y0 - crop[1]) / h, (x1 - crop[0]) / w, (y1 - crop[1]) / h]
    if flipped:
        box = [1 - box[2], box[1], 1 - box[0], box[3]]
    return box


def aligned_cells(score_map: torch.Tensor, box: list[float], flipped: bool) -> list[torch.Tensor]:
    """One image's [C, H, W] map pooled over its box to H x W cells, flipped back; cells in row-major order."""
    _, height, width = score_map.shape
    roi = torch.tensor([[0.0, box[0] * width, box[1] * height, box[2] * width, box[3] * height]], dtype=score_map.dtype)
    out = roi_align(score_map[None], roi, (height, width), aligned=True)[0]
    if flipped:
        out = out.flip(-1)
    return [out[:, i, j] for i in range(height) for j in range(width)]


def pool_slot(features: torch.Tensor, scores: torch.Tensor, c: int, temp: float, eps: float = 1e-6) -> torch.Tensor:
    """Slot c of one image: patch features weighted by softmax over prototypes (+eps), normalised over patches."""
    weights = torch.stack([softmax_list(scores[n], temp)[c] + eps for n in range(len(scores))])
    weights = weights / weights.sum()
    return sum(w * f for w, f in zip(weights, features))


def present(scores: torch.Tensor) -> set[int]:
    return {int(torch.argmax(scores[n])) for n in range(len(scores))}


def reference_loss(model: SlotMIM, views: Views, teacher_temp: float) -> dict[str, torch.Tensor]:
    """The symmetrised loss as the reference code forms it, from the same networks, in float64 loops."""
    cfg = model.cfg
    student, teacher = model.student, model.teacher
    batch = views.batch
    grid = views.images.shape[-1] // teacher.patch_size
    ts, tt, iters, assign = cfg.loss.student_temp, teacher_temp, cfg.slotmim.sinkhorn_iters, cfg.slotmim.teacher_assign
    with torch.no_grad():
        t_feat, t_scores = teacher.heads(views.images)
    t_feat, t_scores = t_feat.double(), t_scores.double()
    features = student.projector(patch_tokens(student.backbone, views.images, views.masks, student.mask_token))
    s_scores = student.prototype_layer(features).double()
    features = features.double()
    center = model.center.double()
    view_images = (range(batch), range(batch, 2 * batch))

    within = []
    for images in view_images:  # one mean over every masked patch of the view's batch
        cells = [(b, n) for b in images for n in range(grid * grid) if views.masks[b].flatten()[n]]
        q = targets_slow([t_scores[b, n] for b, n in cells], center, tt, assign, iters)
        within.append(sum(ce(q[i], s_scores[b, n], ts) for i, (b, n) in enumerate(cells)) / len(cells))

    cross = []
    for images, others in ((view_images[0], view_images[1]), (view_images[1], view_images[0])):
        s_cells, t_cells = [], []
        for b, o in zip(images, others):  # student view b against the teacher's other view o
            crop_b, crop_o = views.crops[b].tolist(), views.crops[o].tolist()
            box_b = reference_coords(crop_b, crop_o, bool(views.flips[b]))
            box_o = reference_coords(crop_o, crop_b, bool(views.flips[o]))
            s_cells += aligned_cells(s_scores[b].t().reshape(-1, grid, grid), box_b, bool(views.flips[b]))
            t_cells += aligned_cells(t_scores[o].t().reshape(-1, grid, grid), box_o, bool(views.flips[o]))
        q = targets_slow(t_cells, center, tt, assign, iters)  # per view: that view's aligned cells
        cross.append(sum(ce(qi, si, ts) for qi, si in zip(q, s_cells)) / len(s_cells))

    slot = []
    num_prototypes = cfg.model.num_prototypes
    for images, others in ((view_images[0], view_images[1]), (view_images[1], view_images[0])):
        keys, key_ids = [], []
        for o in others:  # every present teacher slot of the other view, in (image, prototype) order
            for c in sorted(present(t_scores[o])):
                keys.append(pool_slot(t_feat[o], t_scores[o], c, tt))
                key_ids.append((o, c))
        terms = []
        for b, o in zip(images, others):
            for c in range(num_prototypes):
                # a query slot exists where the STUDENT's masked-view argmax picks c, and the key exists
                if c in present(s_scores[b]) and (o, c) in key_ids:
                    query = student.predictor(pool_slot(features[b], s_scores[b], c, tt).float()[None])[0].double()
                    logits = [F.cosine_similarity(query, k, dim=0) / cfg.slotmim.slot_temp for k in keys]
                    positive = key_ids.index((o, c))
                    terms.append(-logits[positive] + torch.log(sum(torch.exp(v) for v in logits)))
        slot.append(sum(terms) / len(terms))  # the InfoNCE itself; its weights are the test's
    return {"within": within[0] + within[1], "cross": cross[0] + cross[1], "slot": slot[0] + slot[1]}


def grads(loss: torch.Tensor, model: SlotMIM) -> torch.Tensor:
    params = [p for p in model.student.parameters() if p.requires_grad]
    found = torch.autograd.grad(loss, params, allow_unused=True)  # the within loss does not reach the predictor
    return torch.cat([(torch.zeros_like(p) if g is None else g).flatten() for p, g in zip(params, found)])


@pytest.mark.parametrize("preset", sorted(EXPECTED_WEIGHTS))
def test_total_loss_and_gradients_equal_the_reference_formulation(preset):
    """Rows 1, 2, 3, 8: weights, student query side, batch mean of the within loss, Sinkhorn per view."""
    cfg = tiny_config(preset)
    model = prepared_model(cfg)
    grid = cfg.model.img_size // cfg.model.patch_size
    views = random_views(cfg.train.batch_size, cfg.model.img_size, grid)
    ours = model.losses(views, teacher_temp=0.05)
    ref = reference_loss(model, views, teacher_temp=0.05)
    w_within, w_cross, w_slot = EXPECTED_WEIGHTS[preset]
    ref_total = w_within * ref["within"] + w_cross * ref["cross"] + w_slot * ref["slot"]
    for name in ("within", "cross"):
        assert ours[f"loss_{name}"].item() == pytest.approx(ref[name].item(), rel=1e-5), name
    assert (cfg.slotmim.slot_weight * ours["loss_slot"]).item() == pytest.approx(w_slot * ref["slot"].item(), rel=1e-5)
    assert ours["loss"].item() == pytest.approx(ref_total.item(), rel=1e-5)
    # gradients of the within and slot terms alone, and of the total, over every student parameter
    loss_cfg = model.cfg.slotmim
    for name, weight in (("within", w_within), ("slot", w_slot)):
        loss_cfg.use_within, loss_cfg.use_cross, loss_cfg.use_slot = name == "within", False, name == "slot"
        g_ours = grads(model.losses(views, teacher_temp=0.05)["loss"], model)
        g_ref = grads(weight * reference_loss(model, views, teacher_temp=0.05)[name], model)
        assert torch.linalg.vector_norm(g_ours - g_ref) <= 1e-5 * torch.linalg.vector_norm(g_ref), name
    loss_cfg.use_within = loss_cfg.use_cross = loss_cfg.use_slot = True
    g_ours = grads(model.losses(views, teacher_temp=0.05)["loss"], model)
    g_ref = grads(w_within * ref["within"] + w_cross * ref["cross"] + w_slot * ref["slot"], model)
    assert torch.linalg.vector_norm(g_ours - g_ref) <= 1e-5 * torch.linalg.vector_norm(g_ref)


def test_query_slots_come_from_the_students_masked_view():
    """Row 2: a query slot exists where the student's own (masked-view) argmax picks the prototype."""
    cfg = tiny_config("slotmim-vitb16-coco-plus")
    model = prepared_model(cfg, seed=3)
    grid = cfg.model.img_size // cfg.model.patch_size
    views = random_views(cfg.train.batch_size, cfg.model.img_size, grid, seed=3)
    batch = views.batch
    with torch.no_grad():
        _, t_scores = model.teacher.heads(views.images)
        key_present = torch.zeros(2 * batch, cfg.model.num_prototypes, dtype=torch.bool)
        key_present[:, ::2] = True  # keys for every even prototype
        out = model.student(views.images, views.masks, key_present, 0.05, capacity=batch * cfg.model.num_prototypes)
    assert not torch.equal(out["scores"].argmax(-1), t_scores.argmax(-1))  # the two sides differ here
    for name, offset in (("1", 0), ("2", batch)):
        index, valid = out[f"query_index_{name}"], out[f"query_valid_{name}"]
        expected = []
        for b in range(batch):
            student_present = present(out["scores"][offset + b])
            expected += [b * cfg.model.num_prototypes + c for c in sorted(student_present) if c % 2 == 0]
        assert index[valid].tolist() == expected, name
        # positives: each query's rank among the other view's present keys (every even prototype)
        keys_per_image = (cfg.model.num_prototypes + 1) // 2
        num = cfg.model.num_prototypes
        ranks = [(i // num) * keys_per_image + (i % num) // 2 for i in expected]
        assert out[f"positive_{name}"][valid].tolist() == ranks


def test_teacher_temperature_is_stepped_per_epoch_over_the_reference_warmup():
    """Row 4: linspace(0.04, 0.07, W) indexed by the epoch, W = 50 (30 for 4M and the paper's text)."""
    for preset, warmup in (("slotmim-vitb16-coco-plus", 50), ("slotmim-vitb16-4m", 30),
                           ("slotmim-vitb16-coco-plus-papertext", 30), ("slotmim-vitb16-1.28m", 50)):
        cfg = load_preset(preset)
        spe = 7
        s = Schedules.from_config(cfg, spe, int(cfg.train.epochs) * spe)
        schedule = [0.04 + (0.07 - 0.04) * e / (warmup - 1) for e in range(warmup)]
        schedule += [0.07] * (int(cfg.train.epochs) - warmup)
        for step in range(0, (warmup + 3) * spe):
            assert s.teacher_temp_at(step) == pytest.approx(schedule[step // spe], abs=1e-12), (preset, step)


def test_backbone_init_is_sincos_pos_embed_and_a_zero_mask_token():
    """Row 5: 2-D sin-cos pos_embed (cls row zero, learnable), zero mask token; the teacher starts equal."""
    cfg = tiny_config("slotmim-vitb16-coco-plus")
    model = SlotMIM(cfg)
    assert model.student.backbone.pos_embed.requires_grad  # learnable, as in the reference
    pos = model.student.backbone.pos_embed.detach()
    dim, grid = pos.shape[-1], cfg.model.img_size // cfg.model.patch_size
    assert pos.shape[1] == 1 + grid * grid
    assert torch.count_nonzero(pos[0, 0]) == 0
    quarter = dim // 4
    for i in range(grid):
        for j in range(grid):
            row = pos[0, 1 + i * grid + j]
            for k in range(quarter):
                omega = 1.0 / 10000 ** (k / quarter)
                # first half encodes the column (w), second half the row (h); each half [sin..., cos...]
                expected = (math.sin(j * omega), math.cos(j * omega), math.sin(i * omega), math.cos(i * omega))
                got = (row[k], row[quarter + k], row[2 * quarter + k], row[3 * quarter + k])
                assert [float(v) for v in got] == pytest.approx(expected, abs=1e-6)
    assert torch.count_nonzero(model.student.mask_token) == 0
    assert torch.equal(model.teacher.backbone.pos_embed, pos)


def test_predictor_width_follows_the_reference_and_the_paper_variant():
    """Row 6: predictor h hidden 2048 (the reference's --dim-hidden); the paper-text preset keeps 4096."""
    for preset, hidden in (("slotmim-vitb16-coco-plus", 2048), ("slotmim-vitb16-4m", 2048),
                           ("slotmim-vitb16-coco-plus-papertext", 4096)):
        cfg = load_preset(preset)
        cfg.model.arch, cfg.model.img_size, cfg.model.depth = "vit_tiny_patch16_224", 32, 1
        student = SlotMIM(cfg).student
        assert student.predictor[0].out_features == hidden and student.predictor[-1].out_features == 256, preset
        assert student.projector[0].out_features == 2048


def test_the_4m_setting_is_the_reference_scripts():
    """Row 7: lr warm-up 5 epochs, prototypes frozen 1 epoch, tau_t warm-up 30 epochs, 200 epochs, C=1024."""
    cfg = load_preset("slotmim-vitb16-4m")
    spe = 3906  # 4M // 1024
    s = Schedules.from_config(cfg, spe, 200 * spe)
    assert (s.warmup_steps, s.freeze_prototypes_steps, s.teacher_temp_warmup_epochs) == (5 * spe, spe, 30)
    assert s.prototypes_frozen(spe - 1) and not s.prototypes_frozen(spe)
    assert s.lr(5 * spe) == pytest.approx(1.5e-4 * 4)
    assert (cfg.model.num_prototypes, cfg.train.epochs) == (1024, 200)
    for preset in ("slotmim-vitb16-coco-plus", "slotmim-vitb16-241k", "slotmim-vitb16-1.28m"):
        other = load_preset(preset)
        assert (other.optim.warmup_epochs, other.optim.freeze_prototypes_epochs) == (10, 3), preset


def test_sinkhorn_targets_are_balanced_per_view_over_its_masked_patches():
    """Row 8: the within-view targets of the -sinkhorn preset: SK over one view's masked patches only."""
    cfg = tiny_config("slotmim-vitb16-coco-plus-sinkhorn")
    model = prepared_model(cfg, seed=5)
    grid = cfg.model.img_size // cfg.model.patch_size
    views = random_views(cfg.train.batch_size, cfg.model.img_size, grid, seed=5)
    batch = views.batch
    with torch.no_grad():
        _, t_scores = model.teacher.heads(views.images)
    t_scores = t_scores.float()
    masks = views.masks.flatten(1)
    for half in (slice(0, batch), slice(batch, 2 * batch)):
        got = model._assign(t_scores[half].flatten(0, 1), 0.05, masks[half].flatten())
        flat, chosen = t_scores[half].flatten(0, 1), masks[half].flatten()
        rows = [(i, flat[i].double()) for i in range(batch * grid * grid) if chosen[i]]
        expected = sinkhorn_slow([r for _, r in rows], 0.05, cfg.slotmim.sinkhorn_iters)
        for (i, _), q in zip(rows, expected):
            assert got[i].tolist() == pytest.approx(q.tolist(), rel=1e-5, abs=1e-9)
        unmasked = ~masks[half].flatten()
        assert torch.count_nonzero(got[unmasked]) == 0


# ------------------------------------------------------------------------------------- slotmim/reference.py
# The CVMI-Lab file format: a damaged or edited file is one line naming what does not fit.


def _tiny_state(**kwargs) -> dict[str, torch.Tensor]:
    return vit("vit_tiny_patch16_224", img_size=64, depth=2, **kwargs).state_dict()


def test_infer_vit_names_the_timm_vit_and_refuses_what_is_not_one():
    assert infer_vit(_tiny_state(), "x") == ("vit_tiny_patch16_224", {"img_size": 64, "patch_size": 16, "depth": 2})
    # a patch size timm has no registered name for: the family's patch-16 name with the patch size passed
    assert infer_vit(_tiny_state(patch_size=8), "x", "vit_tiny") == (
        "vit_tiny_patch16_224", {"img_size": 64, "patch_size": 8, "depth": 2})
    assert "its arguments say 'vit_small' but its tensors are a ViT-tiny (width 192)" in one_line_error(
        SlotMIMError, infer_vit, _tiny_state(), "f.pth", "vit_small")
    odd = vit("vit_tiny_patch16_224", img_size=64, depth=1, embed_dim=96, num_heads=3).state_dict()
    assert "a ViT of width 96, 17 position embeddings and MLP ratio 4 is not one of timm's standard ViTs" in \
        one_line_error(SlotMIMError, infer_vit, odd, "f.pth")
    wide = vit("vit_tiny_patch16_224", img_size=64, depth=1, mlp_ratio=2.0).state_dict()
    assert "MLP ratio 2 is not one of timm's standard ViTs" in one_line_error(SlotMIMError, infer_vit, wide, "f.pth")


def test_projector_tensors_that_are_not_one_linear_gelu_stack_are_refused():
    good = mlp(192, 64, 32, 3).state_dict()
    assert projector_from_state(good, "f.pth")[-1].out_features == 32
    skipped = {k: v for k, v in good.items() if not k.startswith("2.")}  # layers 0 and 4: a gap in the stack
    assert "are not a Linear-GELU stack" in one_line_error(SlotMIMError, projector_from_state, skipped, "f.pth")
    assert "projector tensors (none) are not" in one_line_error(SlotMIMError, projector_from_state, {}, "f.pth")
    mismatched = {**good, "2.weight": torch.zeros(64, 50)}
    assert "its projector tensors do not form one MLP (" in one_line_error(
        SlotMIMError, projector_from_state, mismatched, "f.pth")


def test_a_teacher_whose_prototypes_do_not_fit_its_projector_is_refused(tmp_path):
    path = cvmi_slotmim(tmp_path / "ckpt_epoch_800.pth")
    ckpt = torch.load(path, weights_only=False)  # our own test file: trusted
    teacher, info = reference_teacher(ckpt, "f.pth")
    assert info["timm_model"] == "vit_tiny_patch16_224" and teacher.prototype_layer.weight.shape == (16, 32)
    ckpt["model"]["grouping_k.prototypes_patch.weight"] = torch.zeros(16, 31)
    assert "grouping_k.prototypes_patch.weight has shape (16, 31), its projector gives 32-d features" in \
        one_line_error(SlotMIMError, reference_teacher, ckpt, "f.pth")
    assert "timm cannot build vit_tiny_patch16_224 with {'nope': 1} (TypeError: " in one_line_error(
        SlotMIMError, _create_vit, "vit_tiny_patch16_224", {"nope": 1}, "f.pth")
