"""slotmim.layers: the sin-cos position embeddings and the init helpers on ViTs without the usual parts."""

from __future__ import annotations

import pytest
import torch

from slotmim.layers import sincos_grid as grid_sincos
from slotmim.layers import sincos_pos_embed


def test_sincos_position_embeddings():
    with pytest.raises(ValueError) as info:
        grid_sincos(6, 2, 2)
    assert str(info.value) == "a 2-D sin-cos position embedding needs a width divisible by 4, got 6"
    with_cls, without = sincos_pos_embed(8, 2), sincos_pos_embed(8, 2, cls_token=False)
    assert with_cls.shape == (1, 5, 8) and without.shape == (1, 4, 8)
    torch.testing.assert_close(with_cls[:, 1:], without)
    assert with_cls[0, 0].abs().sum() == 0


def test_init_helpers_on_a_vit_without_cls_token_position_embedding_or_biases():
    from timm.models.vision_transformer import VisionTransformer

    from slotmim.layers import mae_init_
    from slotmim.layers import xavier_init_ as _xavier_  # what MAE's decoder init calls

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


def test_an_arch_that_builds_but_is_no_vision_transformer_is_one_line():
    """MLP-Mixer takes img_size, so timm builds it, but it has no patch embedding to train on."""
    from slotmim.config import load_preset
    from slotmim.errors import SlotMIMError
    from slotmim.methods import build_method

    cfg = load_preset("cpu-smoke")
    cfg.model.arch, cfg.model.patch_size = "mixer_s16_224", None  # the name fixes its patch size
    with pytest.raises(SlotMIMError) as info:
        build_method(cfg)
    assert str(info.value) == ("model.arch 'mixer_s16_224' is not a timm VisionTransformer (no patch_embed/blocks); "
                               "use e.g. vit_small_patch16_224")
