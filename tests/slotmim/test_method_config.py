"""slotmim.method_config: the MAE / DINO / iBOT sections' checks, one message each."""

from __future__ import annotations

import pytest

from slotmim.errors import SlotMIMError
from tests.helpers.method_configs import method_cfg as _method_cfg


@pytest.mark.parametrize("method, sections, message", [
    ("dino", {"multicrop": {"global_crops": 1}},
     "cfg: multicrop.global_crops must be >= 2 for dino (the teacher's views)"),
    ("ibot", {"multicrop": {"blur_p": [1.0, 0.1]}},
     "cfg: multicrop.blur_p needs 3 values (global crop 1, global crop 2, local crops), got [1.0, 0.1]"),
    ("dino", {"multicrop": {"photometric": False}}, "cfg: dino needs multicrop.photometric = true (its augmentations)"),
    ("mae", {"mae": {"decoder_dim": 30, "decoder_heads": 4}},
     "cfg: mae.decoder_dim 30 is not a multiple of mae.decoder_heads 4"),
    ("mae", {"mae": {"mask_ratio": 1.0}}, "cfg: mae.mask_ratio must be a finite number in (0, 1), got 1.0"),
    ("dino", {"multicrop": {"local_crops": -1}},
     "cfg: multicrop.local_crops must be a finite number in [0, 64], got -1"),
    ("ibot", {"ibot": {"pred_ratio": [0.6], "pred_ratio_var": [0.5]}},
     "cfg: each ibot.pred_ratio r needs 0 <= var <= r and r + var < 1"),
])
def test_method_config_errors(method, sections, message):
    with pytest.raises(SlotMIMError) as info:
        _method_cfg(method, **sections)
    assert str(info.value) == message
