"""Fixtures for the slotmim tests: a tiny hand-made catalog with the contract of a real build (webdataset
tars + catalog.parquet), including corrupt samples. (The real demo catalog, `demo_catalog`, is the session's
`builders build demo` in tests/conftest.py.)

tests/conftest.py registers the fixtures for every test module (`pytest_plugins`); other modules import only
the helpers from here. The builds are cached under pytest's base temp.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

BIN = Path(sys.executable).parent

# keep every subprocess small on a shared 2-core machine
SUBPROCESS_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

# a tiny model: ViT-Tiny width at 64 px with 8 px patches, 2 blocks
TINY = ["--preset", "cpu-smoke", "--set", "model.depth=2", "--set", "train.shuffle_buffer=32"]


def write_catalog(root: Path, num_images: int = 40, per_shard: int = 10, corrupt: tuple[int, ...] = (),
                  size: tuple[int, int] = (96, 80), seed: int = 0) -> Path:
    """OUT/<root>/{catalog.parquet, shards/*.tar}, written with the builders' own shard writer and
    catalog schema (so offsets, sizes and column types are the real contract)."""
    from builders import schemas
    from builders.shards import ShardWriter
    from slotmim_core.catalogs import BuildInfo

    rng = np.random.default_rng(seed)
    shard_dir = root / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    writer = None
    for i in range(num_images):
        if i % per_shard == 0:
            if writer is not None:
                writer.finish()
            shard = f"{i // per_shard:06d}.tar"
            writer = ShardWriter(shard_dir / shard)
        w, h = size
        arr = (rng.random((h, w, 3)) * 60 + np.linspace(0, 190, w)[None, :, None]).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, format="JPEG", quality=90)
        data = buf.getvalue()
        if i in corrupt:
            data = data[:40]  # a truncated JPEG: header only
        key = f"{i:09d}"
        offset = writer.add(key, data, json.dumps({"id": f"fake/{i}"}).encode())
        rows.append({
            "id": f"fake/{i}", "source": "fake", "source_split": "train", "source_path": f"fake/{i}.jpg",
            "orig_width": w, "orig_height": h, "width": w, "height": h,
            "sha256": hashlib.sha256(data).hexdigest(), "shard": shard, "key": key, "offset": offset, "size": len(data),
        })
    writer.finish()
    schemas.write_table(rows, schemas.CATALOG, root / "catalog.parquet")
    BuildInfo(images=len(rows)).write(root)  # a finished build (its build.json, last); no recipe: named by its folder
    return root / "catalog.parquet"


@pytest.fixture(scope="session")
def tiny_catalog(tmp_path_factory) -> Path:
    root = tmp_path_factory.getbasetemp() / "slotmim_tiny" / "tiny"
    if not (root / "catalog.parquet").is_file():
        write_catalog(root, corrupt=(7, 23))
    return root / "catalog.parquet"
