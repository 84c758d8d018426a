"""`slotmim.loader.ResumableLoader`: the one owner of the stream's position (state_dict / load_state_dict), exact
resume from its state across an epoch boundary, and the position as training checkpoints store it."""

import itertools
import logging

import pytest
import torch

from slotmim.config import load_preset
from slotmim.loader import POSITION_KEYS, ResumableLoader, loader_state, open_catalog

torch.set_num_threads(1)


def _cfg(num_workers=0):
    cfg = load_preset("cpu-smoke")
    cfg.train.batch_size = 4
    cfg.train.shuffle_buffer = 16
    cfg.train.num_workers = num_workers
    return cfg


def _take(loader, n):
    """The next n batches, across epochs (each iteration of the loader is the rest of one epoch)."""
    out = []
    while len(out) < n:
        out += list(itertools.islice(iter(loader), n - len(out)))
    return out


@pytest.mark.parametrize("num_workers", [0, 2])
def test_a_loader_restored_from_its_state_yields_the_same_batches(tiny_catalog, num_workers):
    catalog = open_catalog(tiny_catalog)
    cfg = _cfg(num_workers)
    first = ResumableLoader(catalog, cfg, 0, 1)
    spe = first.steps_per_epoch
    assert spe == 10  # 40 images / 4
    whole = _take(first, 2 * spe)  # two whole epochs: the reference
    assert first.step == 2 * spe and first.epoch == 2
    assert not any(key in batch for batch in whole for key in POSITION_KEYS)  # the position stays in the loader
    assert first.corrupt_samples >= 2 * 2  # the fixture's two corrupt samples (or more, once shards are resampled)

    stopped = ResumableLoader(catalog, cfg, 0, 1)
    _take(stopped, spe + 3)  # into the second epoch
    state = stopped.state_dict()
    assert state["step"] == spe + 3 and state["world_size"] == 1 and state["num_workers"] == num_workers
    assert state["corrupt_total"] >= 2  # the first epoch's
    assert sorted(state["cursors"]) == sorted(state["corrupt"]) == list(range(max(1, num_workers)))
    assert sum(state["cursors"].values()) >= 3 * 4

    resumed = ResumableLoader(catalog, cfg, 0, 1)
    resumed.load_state_dict(state)
    rest = _take(resumed, spe - 3)
    assert resumed.state_dict() == first.state_dict()
    assert resumed.corrupt_samples == first.corrupt_samples
    for a, b in zip(whole[spe + 3:], rest):
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), key


def test_the_checkpoint_layout_reads_back_and_a_changed_worker_count_restarts_the_epoch(tiny_catalog, caplog):
    catalog = open_catalog(tiny_catalog)
    ckpt = {"step": 13, "corrupt_total": 2, "world_size": 1, "num_workers": 0,  # as slotmim.train writes it
            "ranks": [{"rng": {}, "cursors": {0: 15}, "corrupt": {0: 1}}]}
    loader = ResumableLoader(catalog, _cfg(0), 0, 1)
    loader.load_state_dict(loader_state(ckpt, rank=0))
    assert loader.state_dict() == {"step": 13, "cursors": {0: 15}, "corrupt": {0: 1}, "corrupt_total": 2,
                                   "world_size": 1, "num_workers": 0}
    assert loader.corrupt_samples == 3
    # a rank the checkpoint has no entry for reads rank 0's
    assert loader_state(ckpt, rank=3) == loader_state(ckpt, rank=0)

    other = ResumableLoader(catalog, _cfg(2), 0, 1)
    with caplog.at_level(logging.WARNING, logger="slotmim.loader"):
        other.load_state_dict(loader_state(ckpt, rank=0))
    assert "resuming with 1 ranks x 2 workers instead of 1 x 0: the data order of this epoch restarts" in caplog.text
    assert other.state_dict()["cursors"] == {} and other.step == 13 and other.corrupt_total == 2
    # the other ranks restart their epoch the same way, and leave the warning to rank 0 (one line per run)
    caplog.clear()
    second = ResumableLoader(catalog, _cfg(0), 1, 2)
    with caplog.at_level(logging.WARNING, logger="slotmim.loader"):
        second.load_state_dict(loader_state(ckpt, rank=1))
    assert caplog.text == "" and second.state_dict()["cursors"] == {} and second.step == 13


@pytest.mark.parametrize("damage, error", [
    ({"ranks": [{"rng": {}}]}, KeyError),  # no cursors in the rank's entry
    ({"ranks": [{"rng": {}, "cursors": 5, "corrupt": {}}]}, TypeError),
    ({"step": "x"}, ValueError),
])
def test_a_damaged_position_raises_before_anything_changes(tiny_catalog, damage, error):
    ckpt = {"step": 13, "corrupt_total": 2, "world_size": 1, "num_workers": 0,
            "ranks": [{"rng": {}, "cursors": {0: 15}, "corrupt": {0: 1}}]} | damage
    loader = ResumableLoader(open_catalog(tiny_catalog), _cfg(0), 0, 1)
    with pytest.raises(error):
        loader.load_state_dict(loader_state(ckpt, rank=0))
    assert loader.state_dict()["step"] == 0 and loader.cursors == {}
