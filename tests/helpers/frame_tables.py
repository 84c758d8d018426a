"""Frame tables (`builders.sources.ego4d.frames.FrameTable`) written by hand for the decoder and frame tests."""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from builders.sources.ego4d.frames import FrameTable


def frame_table(pts, decode_pos=None, dts=None, keys=(0,), origin="container index", end=None):
    pts = np.array(pts, np.int64)
    decode_pos = np.arange(len(pts)) if decode_pos is None else np.array(decode_pos, np.int64)
    dts = pts.copy() if dts is None else np.array(dts, np.int64)
    keys = np.array(keys, np.int64)
    return FrameTable(Fraction(1, 30), pts, decode_pos, dts, end, keys, pts[keys], origin)
