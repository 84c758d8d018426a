"""The features behind "images like this one" (:mod:`viewer.similar`): an evaluation encoder and the k-NN
evaluation's L2-normalised mean-pooled features of a build's catalog, computed with the evaluations' own code
(`evals.encoders.load_encoder`, `evals.catalogs.CatalogImages`, `evals.knn.extract_features`).

This module imports torch, timm and the evaluations at the top; :mod:`viewer.similar` imports it only when a
page first asks for similar images, so `builders serve` starts without them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from evals.catalogs import CatalogImages, read_catalog
from evals.encoders import load_encoder
from evals.knn import extract_features


def encoder(spec: str):
    """The encoder ``spec`` names (any spec `slotmim-eval` accepts), on the CPU."""
    return load_encoder(spec, "cpu")


def catalog_features(enc, catalog: Path, *, batch_size: int, threads: Optional[int],
                     on_total: Callable[[int], None], progress: Callable[[int, int], None]
                     ) -> tuple[list[str], np.ndarray]:
    """(ids, float32 features) of every row of ``catalog`` (a catalog.parquet), in its order; ``on_total`` gets
    the row count before the first batch, ``progress(done, total)`` after each."""
    if threads:
        torch.set_num_threads(threads)
    rows = read_catalog(catalog)
    on_total(len(rows.ids))
    ds = CatalogImages(rows, img_size=enc.img_size)
    feats, _ = extract_features(enc, ds, pool="mean", batch_size=batch_size, progress=progress)
    return list(rows.ids), feats.numpy().astype(np.float32)
