"""The image stage of the build: the core's image codec (:mod:`slotmim_core.images`), which the evaluations'
rollout frames share. Stored images' contract (RGB JPEG, shorter side at most ``max_side``, EXIF orientation
applied, pass-through of small upright RGB JPEGs, Rejects instead of exceptions) is documented there."""

from __future__ import annotations

from slotmim_core.images import (  # noqa: F401 - the stage's names, as the builder's modules and tests use them
    EXIF_ORIENTATION,
    Payload,
    Reject,
    Stored,
    _encode,
    _orientation,
    _process_bytes,
    _to_rgb,
    has_end_marker,
    process,
    scan_start,
    strict_jpeg_check,
    target_size,
)
