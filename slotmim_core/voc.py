"""The Pascal VOC colour map: the one definition the sample tree (`builders.sample_data`, which writes
VOC-style palette PNGs) and the objectness evaluation (`evals.voc`, which reads them) share."""

from __future__ import annotations


def voc_palette() -> list[int]:
    """The standard Pascal VOC colour map (bit-interleaved), 256 entries as a flat [r, g, b, ...] list;
    index 255 (void) is (224, 224, 192)."""
    palette = []
    for i in range(256):
        r = g = b = 0
        c = i
        for j in range(8):
            r |= ((c >> 0) & 1) << (7 - j)
            g |= ((c >> 1) & 1) << (7 - j)
            b |= ((c >> 2) & 1) << (7 - j)
            c >>= 3
        palette += [r, g, b]
    return palette
