"""Each SlotMIM loss against a slow, loop-based computation on tiny tensors."""

import math

import pytest
import torch

from slotmim.methods.loss_slotmim import (
    attentive_pool,
    compact_indices,
    cross_view_loss,
    present_prototypes,
    sinkhorn_knopp,
    slot_contrastive_loss,
    slot_pairs,
    teacher_assignments,
    within_view_loss,
)

torch.set_num_threads(1)


def _softmax(values, temp):
    exps = [math.exp(v / temp) for v in values]
    total = sum(exps)
    return [e / total for e in exps]


def _ce(target, scores, temp):
    p = _softmax(scores, temp)
    return -sum(t * math.log(pi) for t, pi in zip(target, p))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


def test_teacher_assignments_center_and_sharpen(gen):
    scores = torch.rand(3, 5, generator=gen) * 2 - 1
    center = torch.rand(5, generator=gen) * 0.1
    q = teacher_assignments(scores, center, 0.04)
    for i in range(3):
        ref = _softmax([scores[i, c].item() - center[c].item() for c in range(5)], 0.04)
        assert q[i].tolist() == pytest.approx(ref, rel=1e-5, abs=1e-7)


def test_within_view_loss_matches_loop(gen):
    B, N, C, ts = 3, 6, 4, 0.1
    s = torch.rand(B, N, C, generator=gen) * 2 - 1
    t = torch.softmax(torch.randn(B, N, C, generator=gen), -1)
    mask = torch.rand(B, N, generator=gen) < 0.5
    mask[2] = False  # an image without masked patches contributes 0 (iBOT clamps the count at 1)
    got = within_view_loss(s, t, mask, ts, mean="image")
    per_image = []
    for b in range(B):
        terms = [_ce(t[b, n].tolist(), s[b, n].tolist(), ts) for n in range(N) if mask[b, n]]
        per_image.append(sum(terms) / max(len(terms), 1))
    assert got.item() == pytest.approx(sum(per_image) / B, rel=1e-5)


def test_within_view_loss_batch_mean_and_its_gradient_match_loop(gen):
    """The reference's normalisation: one mean over every masked patch of the view's batch."""
    B, N, C, ts = 3, 6, 4, 0.1
    s = (torch.rand(B, N, C, generator=gen, dtype=torch.float64) * 2 - 1).requires_grad_()
    t = torch.softmax(torch.randn(B, N, C, generator=gen, dtype=torch.float64), -1)
    mask = torch.rand(B, N, generator=gen) < 0.5
    mask[2] = False
    got = within_view_loss(s, t, mask, ts)
    (grad,) = torch.autograd.grad(got, s)
    cells = [(b, n) for b in range(B) for n in range(N) if mask[b, n]]
    ref = sum(_ce(t[b, n].tolist(), s[b, n].tolist(), ts) for b, n in cells) / len(cells)
    assert got.item() == pytest.approx(ref, rel=1e-5)
    for b in range(B):  # d/ds of CE(q, softmax(s / ts)) / M = (p - q) / (ts M) on masked cells, 0 elsewhere
        for n in range(N):
            p = _softmax(s[b, n].tolist(), ts)
            expected = [(p[c] - t[b, n, c].item()) / (ts * len(cells)) if mask[b, n] else 0.0 for c in range(C)]
            assert grad[b, n].tolist() == pytest.approx(expected, rel=1e-5, abs=1e-12)


def test_cross_view_loss_matches_loop(gen):
    M, C, ts = 7, 5, 0.1
    s = torch.rand(2, M, C, generator=gen)
    t = torch.softmax(torch.randn(2, M, C, generator=gen), -1)
    got = cross_view_loss(s, t, ts)
    ref = sum(_ce(t[i, m].tolist(), s[i, m].tolist(), ts) for i in range(2) for m in range(M)) / (2 * M)
    assert got.item() == pytest.approx(ref, rel=1e-5)


def test_attentive_pool_matches_loop(gen):
    B, N, C, D, temp = 2, 5, 3, 4, 0.07
    feats = torch.randn(B, N, D, generator=gen)
    scores = torch.rand(B, N, C, generator=gen) * 2 - 1
    got = attentive_pool(feats, scores, temp, eps=0.0)
    for b in range(B):
        attn = [_softmax(scores[b, n].tolist(), temp) for n in range(N)]  # softmax over prototypes
        for c in range(C):
            weights = [attn[n][c] for n in range(N)]
            total = sum(weights)
            ref = [sum(weights[n] * feats[b, n, d].item() for n in range(N)) / total for d in range(D)]
            assert got[b, c].tolist() == pytest.approx(ref, rel=1e-4, abs=1e-6)


def test_present_prototypes_is_argmax_of_some_patch():
    scores = torch.tensor([[[0.9, 0.1, 0.0], [0.8, 0.2, 0.1]], [[0.1, 0.2, 0.7], [0.3, 0.9, 0.0]]])
    assert present_prototypes(scores).tolist() == [[True, False, False], [False, True, True]]


def test_compact_indices_is_nonzero_in_a_fixed_length(gen):
    mask = torch.rand(5, 7, generator=gen) < 0.3
    expected = mask.flatten().nonzero().squeeze(1).tolist()
    for capacity in (len(expected) + 4, len(expected), max(1, len(expected) - 3)):
        index, valid, count = compact_indices(mask, capacity)
        assert index.shape == valid.shape == (capacity,) and count.item() == len(expected)
        assert index[valid].tolist() == expected[:capacity] and int(valid.sum()) == min(capacity, len(expected))
        assert index[~valid].eq(0).all()


@pytest.mark.parametrize("capacity", [12, 5])  # 12: every slot fits (exact); 5: the lists overflow
def test_slot_pairs_and_contrastive_loss_match_loop(gen, capacity):
    B, C, D, temp = 3, 4, 5, 0.2
    present_q = torch.rand(B, C, generator=gen) < 0.7
    present_k = torch.rand(B, C, generator=gen) < 0.7
    present_q[0, 0] = present_k[0, 0] = True
    queries_all = torch.randn(B, C, D, generator=gen)
    keys_all = torch.randn(B, C, D, generator=gen)
    # another rank's block (padded to the capacity, 3 real keys) comes first in the gathered list
    other_keys = torch.randn(capacity, D, generator=gen)
    other_valid = torch.arange(capacity) < 3
    query_index, query_valid, positive = slot_pairs(present_q, present_k, capacity)
    key_index, key_valid, _ = compact_indices(present_k, capacity)
    keys = torch.cat([other_keys, keys_all.flatten(0, 1)[key_index]])
    got = slot_contrastive_loss(queries_all.flatten(0, 1)[query_index], keys, positive + capacity, temp,
                                query_valid=query_valid, key_valid=torch.cat([other_valid, key_valid]))

    # loop: every (b, i) present in both views; positive = key of (b, i); negatives = every key that fits
    key_list = [other_keys[j] for j in range(3)]
    key_ids = [None] * 3
    for b in range(B):
        for c in range(C):
            if present_k[b, c] and len(key_ids) - 3 < capacity:
                key_list.append(keys_all[b, c])
                key_ids.append((b, c))
    losses = []
    for b in range(B):
        for c in range(C):
            if present_q[b, c] and present_k[b, c] and (b, c) in key_ids and len(losses) < capacity:
                q = queries_all[b, c] / queries_all[b, c].norm()
                logits = [(q @ (k / k.norm())).item() / temp for k in key_list]
                pos = key_ids.index((b, c))
                losses.append(-logits[pos] + math.log(sum(math.exp(v) for v in logits)))
    assert int(query_valid.sum()) == len(losses)
    assert got.item() == pytest.approx(sum(losses) / len(losses), rel=1e-5)
    again = slot_contrastive_loss(queries_all.flatten(0, 1)[query_index], keys, positive + capacity, temp,
                                  scale_2tau=True, query_valid=query_valid,
                                  key_valid=torch.cat([other_valid, key_valid]))
    assert again.item() == pytest.approx(got.item() * 2 * temp, rel=1e-6)


def test_slot_loss_without_pairs_is_zero_with_a_graph():
    queries = torch.zeros(0, 4, requires_grad=True)
    loss = slot_contrastive_loss(queries, torch.randn(3, 4), torch.zeros(0, dtype=torch.long), 0.2)
    assert loss.item() == 0.0
    loss.backward()


def test_sinkhorn_matches_loop(gen):
    M, C, temp, iters = 6, 3, 0.05, 3
    scores = torch.rand(M, C, generator=gen)
    got = sinkhorn_knopp(scores, temp, iters)
    q = [[math.exp(scores[m, c].item() / temp) for m in range(M)] for c in range(C)]  # C x M
    total = sum(map(sum, q))
    q = [[v / total for v in row] for row in q]
    for _ in range(iters):
        q = [[v / sum(row) / C for v in row] for row in q]
        cols = [sum(q[c][m] for c in range(C)) for m in range(M)]
        q = [[q[c][m] / cols[m] / M for m in range(M)] for c in range(C)]
    ref = [[q[c][m] * M for c in range(C)] for m in range(M)]
    for m in range(M):
        assert got[m].tolist() == pytest.approx(ref[m], rel=1e-4)
    assert got.sum(1).tolist() == pytest.approx([1.0] * M, rel=1e-5)
