"""slotmim.distributed: the collectives over two gloo ranks (rank order) and without a process group, and
Sinkhorn-Knopp's reductions over two ranks against one process holding both ranks' rows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


def _collectives_worker(rank: int, world: int, init: str, out: str) -> None:
    import torch
    import torch.distributed as dist

    from slotmim import distributed

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        rows = torch.arange(3 * 2, dtype=torch.float32).reshape(3, 2) + 100 * rank
        flags = torch.tensor([rank == 0, True, False])
        result = {
            "gather": distributed.gather_fixed(rows).tolist(),
            "gather_bool": distributed.gather_fixed(flags).tolist(),
            "mean": distributed.all_reduce_mean(torch.tensor([float(rank + 1)])).item(),
            "max": distributed.all_reduce_max(torch.tensor([float(rank * 10 - 5)])).item(),
            "min": distributed.all_reduce_min(torch.tensor([float(rank * 10 - 5)])).item(),
            "world": distributed.world_size(), "rank": distributed.rank(),
        }
        Path(out, f"{rank}.json").write_text(json.dumps(result))
        _sinkhorn_on_rank(rank, out)
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def gloo_ranks(tmp_path_factory) -> Path:
    """Two gloo processes (one spawn for the module's tests): their collectives' and Sinkhorn's results."""
    import torch.multiprocessing as mp

    out = tmp_path_factory.mktemp("gloo")
    mp.spawn(_collectives_worker, args=(2, f"file://{out / 'rendezvous'}", str(out)), nprocs=2)
    return out


def test_collectives_gather_every_rank_in_rank_order(gloo_ranks):
    world, tmp_path = 2, gloo_ranks
    own = [[[float(2 * i + 100 * r), float(2 * i + 1 + 100 * r)] for i in range(3)] for r in range(world)]
    for rank in range(world):
        got = json.loads((tmp_path / f"{rank}.json").read_text())
        assert got["gather"] == own[0] + own[1]  # the union of the ranks' rows, rank 0 first
        assert got["gather_bool"] == [True, True, False, False, True, False]
        assert got["mean"] == 1.5 and got["max"] == 5.0 and got["min"] == -5.0
        assert (got["world"], got["rank"]) == (world, rank)


def test_collectives_are_identities_without_a_process_group():
    import torch

    from slotmim import distributed

    t = torch.tensor([1.0, 2.0])
    assert distributed.gather_fixed(t) is t and distributed.all_reduce_mean(t) is t
    assert distributed.all_reduce_max(t) is t and distributed.all_reduce_min(t) is t
    assert (distributed.world_size(), distributed.rank()) == (1, 0)


def _sinkhorn_inputs(rank: int):
    """Rank r's [M, C] scores (rank 1's lean towards prototype 0, so the ranks' own balances differ) and weights."""
    import torch

    g = torch.Generator().manual_seed(10 + rank)
    scores = torch.rand(12, 5, generator=g) * 2 - 1
    if rank == 1:
        scores[:, 0] += 0.5
    weights = (torch.rand(12, generator=g) < 0.6).float()
    return scores, weights


def _sinkhorn_on_rank(rank: int, out: str) -> None:
    import torch

    from slotmim.methods.loss_slotmim import sinkhorn_knopp

    scores, weights = _sinkhorn_inputs(rank)
    torch.save({"plain": sinkhorn_knopp(scores, 0.1, 3), "weighted": sinkhorn_knopp(scores, 0.1, 3, weights)},
               Path(out, f"sk{rank}.pt"))


def test_sinkhorn_over_two_gloo_ranks_equals_one_process_on_both_ranks_rows(gloo_ranks):
    import torch

    from slotmim.methods.loss_slotmim import sinkhorn_knopp

    world = 2
    got = [torch.load(gloo_ranks / f"sk{r}.pt", weights_only=True) for r in range(world)]
    inputs = [_sinkhorn_inputs(r) for r in range(world)]
    scores, weights = torch.cat([s for s, _ in inputs]), torch.cat([w for _, w in inputs])
    for key, expected in (("plain", sinkhorn_knopp(scores, 0.1, 3)),
                          ("weighted", sinkhorn_knopp(scores, 0.1, 3, weights))):
        both = torch.cat([g[key] for g in got])
        assert torch.allclose(both, expected, rtol=1e-5, atol=1e-7), key
        # and not what each rank would get alone: the reductions did cross the ranks
        alone = torch.cat([sinkhorn_knopp(s, 0.1, 3, w if key == "weighted" else None) for s, w in inputs])
        assert not torch.allclose(both, alone, rtol=1e-3, atol=1e-5), key
