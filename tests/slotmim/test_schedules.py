"""Schedules (lr, wd, momentum, teacher temperature, prototype freezing), EMA, clipping, presets."""


import pytest
import torch

from slotmim.config import Config, list_presets, load_preset, parse_override
from slotmim.errors import SlotMIMError
from slotmim.layers import ema_update
from slotmim.schedules import Schedules
from slotmim.train import clip_gradients, param_groups
from slotmim_core.errors import UserError

torch.set_num_threads(1)


def _paper_schedules():
    cfg = load_preset("slotmim-vitb16-coco-plus")
    steps_per_epoch = 236  # 241,690 // 1024
    return cfg, Schedules.from_config(cfg, steps_per_epoch, 800 * steps_per_epoch)


def test_lr_warms_up_linearly_then_follows_a_cosine():
    cfg, s = _paper_schedules()
    peak = 1.5e-4 * 1024 / 256
    assert s.peak_lr == pytest.approx(peak)
    assert s.lr(0) == 0.0
    warmup = 10 * 236
    for step in (1, 5 * 236, warmup - 1):  # linspace(0, peak, warmup): both ends included
        assert s.lr(step) == pytest.approx(peak * step / (warmup - 1))
    assert s.lr(warmup) == pytest.approx(peak)
    mid = 10 * 236 + (s.total_steps - 10 * 236) // 2
    assert s.lr(mid) == pytest.approx((peak + cfg.optim.min_lr) / 2, rel=1e-3)
    assert s.lr(s.total_steps) == pytest.approx(cfg.optim.min_lr)
    assert all(s.lr(i) >= s.lr(i + 1000) for i in range(10 * 236, s.total_steps - 1000, 5000))


def test_weight_decay_momentum_and_teacher_temperature():
    _, s = _paper_schedules()
    assert s.weight_decay_at(0) == pytest.approx(0.04)
    assert s.weight_decay_at(s.total_steps // 2) == pytest.approx(0.22)
    assert s.weight_decay_at(s.total_steps) == pytest.approx(0.4)
    assert s.momentum(0) == pytest.approx(0.996)
    assert s.momentum(s.total_steps) == pytest.approx(1.0)
    assert s.teacher_temp_at(0) == pytest.approx(0.04)
    assert s.teacher_temp_at(7 * 236 + 100) == pytest.approx(0.04 + 0.03 * 7 / 49)  # epoch 7 of 0..49
    assert s.teacher_temp_at(236 - 1) == pytest.approx(0.04)  # constant within an epoch
    assert s.teacher_temp_at(49 * 236) == s.teacher_temp_at(s.total_steps) == pytest.approx(0.07)
    assert s.prototypes_frozen(3 * 236 - 1) and not s.prototypes_frozen(3 * 236)


def test_ema_update():
    student = torch.nn.Linear(3, 2)
    teacher = torch.nn.Linear(3, 2)
    before = [p.detach().clone() for p in teacher.parameters()]
    ema_update(teacher, student, 0.9)
    for t, t0, s in zip(teacher.parameters(), before, student.parameters()):
        assert torch.allclose(t, 0.9 * t0 + 0.1 * s)
    frozen = [p.detach().clone() for p in teacher.parameters()]
    ema_update(teacher, student, 1.0)  # momentum 1 (end of training): frozen, bit for bit
    assert all(torch.equal(t, f) for t, f in zip(teacher.parameters(), frozen))
    ema_update(teacher, student, 0.5, skip=torch.tensor(1.0))  # a skipped step: momentum 1 whatever the schedule
    assert all(torch.equal(t, f) for t, f in zip(teacher.parameters(), frozen))
    ema_update(teacher, student, 0.5, skip=torch.tensor(0.0))  # not skipped: the schedule's momentum
    for t, f, s in zip(teacher.parameters(), frozen, student.parameters()):
        assert torch.allclose(t, 0.5 * f + 0.5 * s)
    ema_update(teacher, student, 0.0)  # momentum 0: a copy
    assert all(torch.equal(t, s) for t, s in zip(teacher.parameters(), student.parameters()))


def test_clipping_per_parameter_and_global():
    a, b = torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(4))
    a.grad, b.grad = torch.tensor([3.0, 4.0, 0.0]), torch.tensor([0.1, 0.0, 0.0, 0.0])
    total = clip_gradients([a, b], 0.3, per_param=True)
    assert total == pytest.approx((25 + 0.01) ** 0.5)
    assert a.grad.norm().item() == pytest.approx(0.3, rel=1e-4)
    assert b.grad.norm().item() == pytest.approx(0.1)  # below the threshold: untouched
    a.grad, b.grad = torch.tensor([3.0, 4.0, 0.0]), torch.tensor([0.0, 0.0, 0.0, 12.0])
    clip_gradients([a, b], 1.3, per_param=False)
    assert torch.cat([a.grad, b.grad]).norm().item() == pytest.approx(1.3, rel=1e-4)


def test_no_weight_decay_on_biases_and_norms():
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4))
    decay, no_decay = param_groups(model)
    assert [p.shape for p in decay["params"]] == [torch.Size([4, 3])]
    assert len(no_decay["params"]) == 3 and no_decay["weight_decay"] == 0.0


def test_every_preset_loads_and_states_its_values():
    presets = list_presets()
    for name in ("slotmim-vitb16-coco-plus", "slotmim-vitb16-241k", "slotmim-vitb16-1.28m", "slotmim-vitb16-4m",
                 "ibot-vitb16-coco-plus", "cpu-smoke", "ablation-row1-cross", "ablation-row2-mask-cross",
                 "ablation-row3-mask-within", "ablation-row4-mask-cross-slot"):
        assert name in presets and presets[name]
    for name in presets:
        load_preset(name)
    assert load_preset("slotmim-vitb16-coco-plus").model.num_prototypes == 512
    assert load_preset("slotmim-vitb16-241k").model.num_prototypes == 1024
    assert load_preset("slotmim-vitb16-4m").train.epochs == 200
    ibot = load_preset("ibot-vitb16-coco-plus")
    assert ibot.model.num_prototypes == 8192 and not ibot.slotmim.use_slot and not ibot.slotmim.use_cross
    assert not load_preset("ablation-row1-cross").mask.enabled


def test_config_errors_name_the_problem():
    with pytest.raises(UserError, match="unknown preset 'nope'"):
        load_preset("nope")
    cfg = Config()
    with pytest.raises(UserError, match="unknown key 'img_sise' \\(did you mean 'img_size'\\?\\)"):
        cfg.update(parse_override("model.img_sise=96"), "--set")
    with pytest.raises(SlotMIMError, match="must be int"):
        cfg.update(parse_override("model.img_size=big"), "--set")
    with pytest.raises(SlotMIMError, match="SECTION.KEY=VALUE"):
        parse_override("img_size")
    with pytest.raises(SlotMIMError, match="needs mask.enabled"):
        cfg.update({"mask": {"enabled": False}}, "--set")
    cfg = Config()
    cfg.update(parse_override("views.blur_p=[0.5, 0.5]"), "--set")
    assert cfg.views.blur_p == (0.5, 0.5)


def test_teacher_temperature_with_one_warmup_epoch():
    cfg = load_preset("cpu-smoke")
    cfg.loss.warmup_teacher_temp_epochs = 1
    schedules = Schedules.from_config(cfg, steps_per_epoch=10, total_steps=100)
    assert schedules.teacher_temp_at(0) == schedules.teacher_temp_at(9) == cfg.loss.warmup_teacher_temp
    assert schedules.teacher_temp_at(10) == cfg.loss.teacher_temp
