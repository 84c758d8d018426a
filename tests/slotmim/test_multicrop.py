"""slotmim.multicrop: the multi-crop transform's parts and iBOT's masking."""

from __future__ import annotations

import random

import pytest

from tests.helpers.method_configs import method_cfg as _method_cfg


def test_multicrop_parts():
    import io

    from PIL import Image

    from slotmim.method_config import IBOTConfig
    from slotmim.multicrop import IBOTMasking, MultiCropTransform

    with pytest.raises(ValueError) as info:
        IBOTMasking((4, 4), IBOTConfig(pred_ratio=(0.3,), pred_ratio_var=(0.1, 0.2)))
    assert str(info.value) == "ibot.pred_ratio and ibot.pred_ratio_var need the same length"
    cfg = _method_cfg("dino")
    buf = io.BytesIO()
    Image.new("RGB", (80, 60), (200, 40, 40)).save(buf, format="PNG")  # not a JPEG: no draft decoding
    crops = MultiCropTransform(cfg.multicrop, 32)(buf.getvalue(), random.Random(0))
    assert [tuple(v.shape) for v in crops.globals_] == [(3, 32, 32)] * 2
    assert [tuple(v.shape) for v in crops.locals_] == [(3, 16, 16)] * 2 and crops.masks is None
