"""The encoder registry: spec parsing, random init, local weight files in their usual wrappings, attention."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from evals.encoders import list_encoder_kinds, load_encoder
from evals.errors import EvalInputError
from evals.weights import unwrap_state_dict

torch.set_num_threads(2)
ARCH = "vit_tiny_patch16_224"


@pytest.fixture(scope="module")
def tiny():
    return load_encoder(f"timm:{ARCH}", img_size=64)


@pytest.fixture(scope="module")
def images():
    return torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))


def test_registry_lists_kinds():
    kinds = list_encoder_kinds()
    assert {"timm", "slotmim"} <= set(kinds)


@pytest.mark.parametrize(
    "spec, message",
    [
        ("vit_small_patch16_224", "bad encoder spec"),
        ("dino:vit", "unknown kind 'dino'"),
        ("timm:", "nothing after 'timm:'"),
        ("timm:not_a_model_xyz", "timm has no architecture"),
        (f"timm:{ARCH}@", "nothing after '@'"),
        (f"timm:{ARCH}@/no/such/file.pth", "does not exist"),
        ("slotmim:/no/such/run", "does not exist"),
    ],
)
def test_bad_specs_raise_one_line(spec, message):
    with pytest.raises(EvalInputError, match=message) as info:
        load_encoder(spec)
    assert "\n" not in str(info.value)


def test_random_init_is_seeded_and_frozen(tiny, images):
    again = load_encoder(f"timm:{ARCH}", img_size=64)
    other = load_encoder(f"timm:{ARCH}", img_size=64, seed=1)
    torch.testing.assert_close(tiny.forward_tokens(images), again.forward_tokens(images))
    assert not torch.allclose(tiny.forward_tokens(images), other.forward_tokens(images))
    assert all(not p.requires_grad for p in tiny.parameters())
    tiny.train()
    assert not tiny.training
    assert (tiny.embed_dim, tiny.patch_size, tiny.num_prefix_tokens, tiny.num_heads, tiny.grid_size) == \
        (192, 16, 1, 3, (4, 4))
    assert tiny.mean == (0.485, 0.456, 0.406)


def test_tokens_attention_and_pooling(tiny, images):
    tokens, attention = tiny.tokens_and_attention(images)
    assert tokens.shape == (2, 1 + 16, 192) and attention.shape == (2, 3, 16)
    assert torch.all(attention.sum(-1) < 1.0) and torch.all(attention >= 0)
    # same numbers as timm's own (non-fused) attention softmax of the last block
    attn = tiny.backbone.blocks[-1].attn
    captured = {}
    attn.fused_attn = False
    handle = attn.attn_drop.register_forward_hook(lambda m, i, o: captured.setdefault("a", o))
    try:
        tiny.forward_tokens(images)
    finally:
        handle.remove()
        attn.fused_attn = True
    torch.testing.assert_close(captured["a"][:, :, 0, 1:], attention)
    torch.testing.assert_close(tiny.pooled(images, "cls"), tokens[:, 0])
    mean = tiny.pooled(images, "mean")
    assert mean.shape == (2, 192) and not torch.allclose(mean, tokens[:, 0])
    with pytest.raises(ValueError, match="built for 64×64"):
        tiny.forward_tokens(torch.rand(1, 3, 32, 32))


@pytest.mark.parametrize("wrapping", ["plain-safetensors", "dino-teacher", "mae-model", "ddp-module"])
def test_local_weights_in_common_wrappings(tmp_path, tiny, images, wrapping):
    state = tiny.backbone.state_dict()
    if wrapping == "plain-safetensors":
        path = tmp_path / "w.safetensors"
        save_file({k: v.contiguous() for k, v in state.items()}, path)
    else:
        path = tmp_path / "w.pth"
        if wrapping == "dino-teacher":  # DINO: student/teacher with backbone./head. keys and pickled args
            import argparse

            head = {"head.mlp.0.weight": torch.zeros(4, 192), "head.last_layer.weight": torch.zeros(8, 4)}
            payload = {"teacher": {**{f"backbone.{k}": v for k, v in state.items()}, **head},
                       "student": {}, "args": argparse.Namespace(arch="vit_tiny"), "epoch": 3}
        elif wrapping == "mae-model":  # MAE: {"model": ..., plus decoder keys that the encoder ignores}
            payload = {"model": {**state, "decoder_embed.weight": torch.zeros(8, 192)}, "epoch": 1}
        else:
            payload = {"state_dict": {f"module.{k}": v for k, v in state.items()}}
        torch.save(payload, path)
    loaded = load_encoder(f"timm:{ARCH}@{path}", img_size=64, seed=123)
    torch.testing.assert_close(loaded.forward_tokens(images), tiny.forward_tokens(images))
    assert loaded.info["init"] == "weights" and loaded.weights == str(path)


def test_weights_for_another_arch_or_size(tmp_path, tiny, images):
    path = tmp_path / "w.safetensors"
    save_file({k: v.contiguous() for k, v in tiny.backbone.state_dict().items()}, path)
    with pytest.raises(EvalInputError, match="does not match the architecture"):
        load_encoder(f"timm:vit_small_patch16_224@{path}", img_size=64)
    bigger = load_encoder(f"timm:{ARCH}@{path}", img_size=96)  # position embeddings resampled 4x4 -> 6x6
    assert bigger.forward_tokens(torch.rand(1, 3, 96, 96)).shape == (1, 37, 192)
    partial = {k: v for k, v in tiny.backbone.state_dict().items() if not k.startswith("blocks.11.")}
    save_file({k: v.contiguous() for k, v in partial.items()}, tmp_path / "partial.safetensors")
    with pytest.raises(EvalInputError, match="lacks .* backbone tensors"):
        load_encoder(f"timm:{ARCH}@{tmp_path / 'partial.safetensors'}", img_size=64)
    (tmp_path / "w.txt").write_text("x")
    with pytest.raises(EvalInputError, match="suffix .txt"):
        load_encoder(f"timm:{ARCH}@{tmp_path / 'w.txt'}")


def test_unwrap_nested_and_errors():
    nested = {"model": {"module.backbone.a": torch.ones(1), "module.backbone.b": torch.ones(1)}}
    assert set(unwrap_state_dict(nested)) == {"a", "b"}
    with pytest.raises(EvalInputError, match="no tensor state dict"):
        unwrap_state_dict({"epoch": 3})


def test_non_vit_has_tokens_but_no_attention():
    cnn = load_encoder("timm:resnet18", img_size=64)
    assert cnn.forward_tokens(torch.rand(1, 3, 64, 64)).shape == (1, 4, 512)
    assert cnn.pooled(torch.rand(1, 3, 64, 64), "mean").shape == (1, 512)
    with pytest.raises(EvalInputError, match="no CLS self-attention"):
        cnn.last_attention(torch.rand(1, 3, 64, 64))
    with pytest.raises(EvalInputError, match="no prototypes"):
        cnn.prototype_scores(torch.rand(1, 3, 64, 64))
