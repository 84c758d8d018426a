"""Training checkpoints: `<out>/checkpoints/last.pt`, written via a temporary file and an atomic rename.

They hold the model (student, teacher, center), optimizer, grad scaler, step, RNG states, the loader's
stream position (`slotmim.loader.ResumableLoader`) and meters, so that `--resume` continues exactly.

Checkpoints are data, never code: everything in them is a tensor, a plain container, a number or a
string (the config as a dict, RNG states as tensors), so they load with `torch.load(weights_only=True)`
(`slotmim.safeload.load_weights_only`). `load_backbone` gives the evaluated backbone of any method's
checkpoint; `slotmim.teacher.load_teacher` a SlotMIM teacher from any of the files it reads, and
`slotmim.export` writes exports.
"""

from __future__ import annotations

import hashlib
import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from slotmim.config import Config, layout_before_moves
from slotmim.errors import SlotMIMError
from slotmim.methods import build_method
from slotmim.reference import is_reference_checkpoint
from slotmim.safeload import first_line, key_prefixes, load_weights_only
from slotmim_core.atomic import atomic_path
from slotmim_core.atomic import sweep_stale_temps as sweep_temps
from slotmim_core.errors import require_file

CHECKPOINT_FORMAT = "slotmim-train-checkpoint"
CHECKPOINT_VERSION = 2  # 2: RNG states as tensors (1: as lists; both load with weights_only=True)


# what read_checkpoint needs, and the type each entry must have
_REQUIRED = {"config": dict, "model": dict, "step": int}
_RESUME_REQUIRED = {"optimizer": dict, "scaler": dict, "ranks": list, "skipped_steps": int, "corrupt_total": int,
                    "kbar": dict, "world_size": int, "num_workers": int}


def save_atomic(obj: dict[str, Any], path: Path) -> None:
    """torch.save to a temporary name in the same folder, fsync, then rename over `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def sweep_stale_temps(folder: Path) -> list[Path]:
    """Remove checkpoint temp files (`.last.pt.tmp-PID`) left by processes that no longer run."""
    return sweep_temps(folder, ".*.tmp-*")


def rng_state() -> dict[str, Any]:
    """This process's Python, NumPy and torch RNG states as tensors and plain numbers (weights-only loadable)."""
    version, internal, gauss_next = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": {"version": int(version), "state": torch.tensor(internal, dtype=torch.int64),
                   "gauss_next": gauss_next},
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():  # pragma: no cover - a CUDA generator exists only with a GPU
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what rng_state() saved (also the version-1 layout: the same states as nested lists)."""
    py, npy = state["python"], state["numpy"]
    if isinstance(py, dict):
        random.setstate((py["version"], tuple(int(x) for x in py["state"].tolist()), py["gauss_next"]))
    else:
        random.setstate(_as_tuple(py))
    if isinstance(npy, dict):
        np.random.set_state((npy["kind"], npy["keys"].numpy().astype(np.uint32), npy["pos"], npy["has_gauss"],
                             npy["cached_gaussian"]))
    else:
        kind, keys, pos, has_gauss, cached = npy
        np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():  # pragma: no cover - restoring it needs a GPU
        torch.cuda.set_rng_state(state["cuda"])


def _as_tuple(x: Any) -> Any:
    return tuple(_as_tuple(i) for i in x) if isinstance(x, (list, tuple)) else x


def check_checkpoint(ckpt: Any, path: Path | str, for_resume: bool = False) -> dict[str, Any]:
    """A loaded object checked for the entries of a slotmim-train checkpoint that its users read."""
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        if is_reference_checkpoint(ckpt):
            raise SlotMIMError(f"{path} is a CVMI-Lab SlotMIM checkpoint, not a slotmim-train checkpoint: "
                               f"evaluate it as slotmim:{path} or convert it with `slotmim-eval convert {path} OUT`")
        raise SlotMIMError(f"{path} is not a slotmim-train checkpoint (no format={CHECKPOINT_FORMAT!r} entry; "
                           f"it holds {key_prefixes(ckpt)})")
    required = {**_REQUIRED, **(_RESUME_REQUIRED if for_resume else {})}
    for key, kind in required.items():
        if not isinstance(ckpt.get(key), kind) or isinstance(ckpt.get(key), bool):
            found = "missing" if key not in ckpt else f"a {type(ckpt[key]).__name__}"
            raise SlotMIMError(f"checkpoint {path} is incomplete: its {key!r} entry is {found}, expected a "
                               f"{kind.__name__}; pass a checkpoint written by slotmim-train")
    if ckpt["step"] < 0:
        raise SlotMIMError(f"checkpoint {path} is damaged: its step is {ckpt['step']}, expected 0 or more; "
                           "pass a checkpoint written by slotmim-train")
    return ckpt


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    for_resume: bool = False) -> dict[str, Any]:
    """A slotmim-train checkpoint, loaded weights-only and checked for the entries its users read."""
    path = Path(path)
    require_file(path, "checkpoint", "pass a file written by slotmim-train (e.g. OUT/checkpoints/last.pt)",
                 SlotMIMError)
    return check_checkpoint(load_weights_only(path, map_location, "checkpoint"), path, for_resume)


def config_digest(config: dict[str, Any]) -> str:
    """Digest of a training config without its seed: runs of one recipe that differ only in the seed share it."""
    plain = json.loads(json.dumps(layout_before_moves(config), default=str))  # the same for either layout
    if isinstance(plain.get("train"), dict):
        plain["train"].pop("seed", None)
    return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()[:16]


def method_from_checkpoint(ckpt: dict[str, Any], where: str = "checkpoint"):
    """(config, the trained method module in eval mode) of a training checkpoint, for any method."""
    cfg = Config.from_dict(ckpt["config"], f"{where} config")
    method = build_method(cfg, f"{where} config")
    try:
        method.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise SlotMIMError(f"{where}: its weights do not fit its own {cfg.method} config ({first_line(exc)}); "
                           "the file is damaged or was edited") from None
    method.requires_grad_(False)
    return cfg, method.eval()


def load_backbone(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict[str, Any]]:
    """The evaluated backbone (timm ViT, eval mode, no grad) of a training checkpoint of any method, and
    {"method", "pretrain_dataset", "step", "run_config"}."""
    ckpt = read_checkpoint(path, "cpu")
    cfg, method = method_from_checkpoint(ckpt, f"checkpoint {path}")
    info = {"method": cfg.method, "pretrain_dataset": ckpt.get("pretrain_dataset"), "step": ckpt["step"],
            "run_config": config_digest(ckpt["config"])}
    return method.export_backbone().eval().to(map_location), info
