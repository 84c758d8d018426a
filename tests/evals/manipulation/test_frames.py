"""evals.manipulation.frames: the frame codec."""

from __future__ import annotations

import numpy as np
import pytest

from evals.manipulation.frames import FrameCodec


@pytest.fixture(autouse=True)
def one_torch_thread():
    from evals.encoder import torch_threads

    with torch_threads(1):
        yield


def test_frame_codec(monkeypatch):
    frame = np.zeros((32, 32, 3), dtype=np.uint8)
    frame[:, 16:] = 200
    codec = FrameCodec(max_side=64, quality=95)
    data = codec.encode(frame)
    same = codec.decode(data, 32)  # stored at its own size: no resize
    assert same.shape == (32, 32, 3) and abs(int(same[0, 0, 0]) - 0) < 8 and abs(int(same[0, 31, 0]) - 200) < 8
    assert codec.decode(data, 16).shape == (16, 16, 3)
    import slotmim_core.images
    from slotmim_core.images import Reject

    monkeypatch.setattr(slotmim_core.images, "process", lambda *a, **k: Reject("corrupt image", "bad"))
    with pytest.raises(RuntimeError) as info:
        codec.encode(frame)
    assert str(info.value).startswith("the image stage rejected a rendered frame: Reject(")
