"""The encoder kinds live in the core's one registry mechanism (`slotmim_core.registry.Registry`): a kind added with
`register_encoder_kind` resolves through `load_encoder`, in registration order, with the same one-line errors."""

import pytest
import torch.nn as nn

import evals.encoders as encoders
from evals.encoder import Encoder
from evals.errors import EvalInputError
from slotmim_core.registry import Registry


@pytest.fixture
def kinds(monkeypatch):
    """A copy of the registry, so a test's own kind does not outlive it."""
    fresh = Registry("encoder kind", error=EvalInputError)
    for name in encoders.ENCODER_KINDS:
        fresh.add(name, encoders.ENCODER_KINDS.get(name), encoders.ENCODER_KINDS.describe(name))
    monkeypatch.setattr(encoders, "ENCODER_KINDS", fresh)
    return fresh


def test_the_registry_is_the_core_mechanism_in_registration_order():
    assert isinstance(encoders.ENCODER_KINDS, Registry)
    assert list(encoders.list_encoder_kinds()) == ["timm", "slotmim"]


def test_a_registered_kind_resolves_and_errors_stay_one_line(kinds):
    seen = {}

    @encoders.register_encoder_kind("toy", "toy:<width> a one-layer patch embedding")
    def load_toy(spec, rest, *, img_size, seed):
        seen.update(spec=spec, rest=rest, img_size=img_size, seed=seed)
        backbone = nn.Conv2d(3, int(rest), 8, 8)
        backbone.num_features = int(rest)
        return Encoder(backbone, spec=spec, kind="toy", arch="toy", weights=None, img_size=img_size)

    assert encoders.list_encoder_kinds()["toy"] == "toy:<width> a one-layer patch embedding"
    enc = encoders.load_encoder("toy:16", img_size=32, seed=3)
    assert isinstance(enc, Encoder) and seen == {"spec": "toy:16", "rest": "16", "img_size": 32, "seed": 3}
    with pytest.raises(ValueError, match="encoder kind 'toy' is registered twice"):
        encoders.register_encoder_kind("toy", "again")(load_toy)
    with pytest.raises(EvalInputError) as info:
        encoders.load_encoder("nosuch:x")
    assert str(info.value) == "bad encoder spec 'nosuch:x': unknown kind 'nosuch'; known kinds: slotmim, timm, toy"
    with pytest.raises(EvalInputError, match=r"expected one of timm:\.\.\., slotmim:\.\.\., toy:\.\.\."):
        encoders.load_encoder("no colon")
