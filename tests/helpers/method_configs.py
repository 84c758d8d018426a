"""Small configs of each method's cpu-smoke preset (32 px, one block, small heads) for unit tests."""

from __future__ import annotations

from slotmim.config import load_preset


def method_cfg(method: str, **sections):
    cfg = load_preset(f"{method}-cpu-smoke")
    cfg.model.img_size, cfg.model.depth = 32, 1
    if method != "mae":
        cfg.multicrop.local_crops, cfg.multicrop.local_size = 2, 16
        cfg.head.out_dim, cfg.head.hidden_dim, cfg.head.bottleneck_dim = 32, 32, 16
    else:
        cfg.mae.decoder_dim, cfg.mae.decoder_depth, cfg.mae.decoder_heads = 32, 1, 2
    cfg.update(sections, "cfg")
    return cfg
