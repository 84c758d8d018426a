""""Images like this one": nearest neighbours by cosine similarity of encoder features.

The encoders are the ones given on the command line (`builders serve --encoder SPEC`, any spec that
`slotmim-eval` accepts: `timm:<arch>[@weights]`, `slotmim:<run|export>`); a page never names a file. The
features of a catalog are computed once per (build, encoder) with the evaluations' own code
(:mod:`viewer.features`: the k-NN evaluation's resize/crop and its L2-normalised mean-pooled features, loaded on
the first request), in one background thread, and
cached next to the catalog in `<build>/.cache/serve-embeddings/<digest>.npz` (ids + float32 features,
written through a temporary name and a rename; where the build folder is read-only they stay in memory).
The digest covers the spec and the build's identity, so a rebuilt catalog is computed again. A query is
one matrix product of the image's feature with all features and a top-k: 0.03 ms over the demo's 360
features, and 0.66 s for a flat product + top-24 over 1.28M x 192 float32 on a 2-core box at load 21
(`benchmarks/bench_serve.py --similar`), so no index library is needed at these sizes.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

CACHE_DIR = ".cache/serve-embeddings"


def _features():
    """:mod:`viewer.features`: the encoder and the catalog's features."""
    from viewer import features  # start-up time: torch, timm and evals load only when similarity is asked for

    return features


class Similarity:
    def __init__(self, specs: list[str], *, batch_size: int = 32, threads: int | None = None):
        self.specs = list(dict.fromkeys(specs))
        self.batch_size = batch_size
        self.threads = threads
        self._lock = threading.Lock()
        self._ready: dict[tuple, tuple[list[str], np.ndarray, dict[str, int]]] = {}
        self._jobs: dict[tuple, dict] = {}
        self._encoders: dict[str, object] = {}
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="embeddings")  # one job at a time, in order

    @staticmethod
    def cache_path(build_dir: Path, spec: str, ident: str) -> Path:
        digest = hashlib.sha256(f"{spec}\0{ident}".encode("utf-8", "surrogatepass")).hexdigest()[:24]
        return build_dir / CACHE_DIR / f"{digest}.npz"

    def state(self, catalog: str, ident: str, build_dir: Path, spec: str) -> dict:
        """{"ready": True} once features exist; else the job's progress (started if need be) or its error."""
        key = (catalog, ident, spec)
        with self._lock:
            if key in self._ready:
                return {"ready": True}
            job = self._jobs.get(key)
            if job is None or (job.get("error") and time.monotonic() - job["t0"] > 60):
                path = self.cache_path(build_dir, spec, ident)
                if path.is_file() and self._load(key, path):
                    return {"ready": True}
                job = self._jobs[key] = {"done": 0, "total": None, "error": None, "t0": time.monotonic()}
                self._worker.submit(self._compute, key, build_dir, path, job)
            return {"ready": False, **{k: job[k] for k in ("done", "total", "error")}}

    def _load(self, key, path: Path) -> bool:
        try:
            with np.load(path, allow_pickle=False) as z:
                ids = [str(i) for i in z["ids"].tolist()]
                feats = np.ascontiguousarray(z["features"], dtype=np.float32)
        except (OSError, ValueError, KeyError) as exc:
            log.warning("%s: does not read (%s); computing the features again", path, exc)
            return False
        if feats.ndim != 2 or len(ids) != len(feats):
            return False
        self._ready[key] = (ids, feats, {i: n for n, i in enumerate(ids)})
        return True

    def _encoder(self, spec: str):
        if spec not in self._encoders:
            self._encoders[spec] = _features().encoder(spec)
        return self._encoders[spec]

    def _compute(self, key, build_dir: Path, path: Path, job: dict) -> None:
        _, _, spec = key
        try:
            enc = self._encoder(spec)
            ids, feats = _features().catalog_features(
                enc, build_dir / "catalog.parquet", batch_size=self.batch_size, threads=self.threads,
                on_total=lambda total: job.update(total=total), progress=lambda done, total: job.update(done=done))
            self._save(path, ids, feats)
            with self._lock:
                self._ready[key] = (ids, feats, {i: n for n, i in enumerate(ids)})
                self._jobs.pop(key, None)
        except Exception as exc:  # noqa: BLE001 - shown on the page, the server goes on
            log.warning("features of %s with %s: %s", build_dir, spec, exc)
            job["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"

    @staticmethod
    def _save(path: Path, ids: list[str], feats: np.ndarray) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            with open(tmp, "wb") as f:
                np.savez(f, ids=np.asarray(ids, dtype=str), features=feats)
            os.replace(tmp, path)
        except OSError as exc:
            log.warning("features not cached on disk (%s): kept in memory", exc)

    def neighbours(self, catalog: str, ident: str, spec: str, id_: str, k: int = 24) -> list[tuple[str, float]]:
        """The k images most similar to `id_` (itself left out), most similar first: (id, cosine)."""
        ids, feats, index = self._ready[(catalog, ident, spec)]
        i = index.get(id_)
        if i is None:
            return []
        sims = feats @ feats[i]
        sims[i] = -np.inf
        k = min(k, len(ids) - 1)
        if k <= 0:
            return []
        top = np.argpartition(-sims, k - 1)[:k]
        top = top[np.argsort(-sims[top], kind="stable")]
        return [(ids[j], float(sims[j])) for j in top]
