"""evals.manipulation.policy: head counts, pooling widths and the policy MLP kinds."""

from __future__ import annotations

import pytest
import torch

from evals.manipulation.policy import (
    AttentivePolicy,
    AttentivePooling,
    MAPPooling,
    default_num_heads,
    orthogonal_init,
)


@pytest.fixture(autouse=True)
def one_torch_thread():
    from evals.encoder import torch_threads

    with torch_threads(1):
        yield


@pytest.mark.parametrize("embed_dim, encoder_heads, heads", [
    (192, 3, 3), (192, 5, 8), (36, 0, 4), (6, 0, 2), (7, 0, 1), (7, 7, 7)])
def test_default_num_heads(embed_dim, encoder_heads, heads):
    assert default_num_heads(embed_dim, encoder_heads) == heads


def test_pooling_widths_must_divide():
    with pytest.raises(ValueError) as info:
        AttentivePooling(10, 3)
    assert str(info.value) == "embed_dim 10 is not divisible by num_heads 3"
    with pytest.raises(ValueError) as info:
        MAPPooling(10, 3)
    assert str(info.value) == "embed_dim 10 is not divisible by 2 x num_heads = 6"


def test_policy_kinds():
    with pytest.raises(ValueError) as info:
        AttentivePolicy(16, pool_head="cls")
    assert str(info.value) == "pool_head 'cls': expected one of map, mha"
    with pytest.raises(ValueError) as info:
        AttentivePolicy(16, mlp="deep")
    assert str(info.value) == "mlp 'deep': expected one of hu, plain"
    torch.manual_seed(0)
    plain = AttentivePolicy(16, action_dim=3, num_heads=2, hidden=(8,), pool_head="mha", mlp="plain")
    assert [type(m).__name__ for m in plain.mlp] == ["Linear", "ReLU", "Linear"]  # no LayerNorm, no tanh
    with torch.no_grad():
        plain.mlp[-1].bias.fill_(5.0)
    actions = plain(torch.randn(2, 5, 16))
    assert actions.shape == (2, 3) and actions.max() > 1.0  # unbounded, unlike hu's tanh
    linear = torch.nn.Linear(4, 4, bias=False)
    orthogonal_init(linear)
    torch.testing.assert_close(linear.weight @ linear.weight.T, torch.eye(4), atol=1e-5, rtol=0)
