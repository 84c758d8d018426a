"""Pre-training methods as named entries of one registry, looked up from the preset's `method`.

Every method is a `Method` (an nn.Module holding its student, teacher and loss state) with the same
interface, so the training loop, checkpoints, resume, torchrun and export never branch on the method:

    method = build_method(cfg)                   # cfg.method in ("slotmim", "mae", "dino", "ibot")
    method.stream                                # the loader's stream class (two views or multi-crop)
    inputs = method.inputs(batch, device)        # loader batch -> device tensors (photometric ops here)
    out = method.compute_losses(inputs, step, schedules, student=ddp_student)  # {"loss", *method.metrics}
    method.frozen_parameters()                   # gradients dropped while schedules.prototypes_frozen
    method.after_step(out, momentum)             # EMA teacher, centers
    method.export_backbone()                     # the timm ViT that `slotmim-train export` writes

One module per method (DINOv2's layout), each registering its class in `base.METHODS` (the core's
`Registry`): `slotmim.py`, `mae.py`, `dino.py`, `ibot.py`; losses in `loss_*.py`, heads in `heads.py`,
SlotMIM's cross-view alignment in `alignment.py`; the blocks they share in `slotmim.layers`. Adding a
method: its module (imported below) and its torch-free config module (`slotmim.method_config.<name>`: its
section(s) and settings check, registered there; docs/methods.md "Adding a method").
"""

from __future__ import annotations

import os
import resource

import torch

from slotmim.config import Config
from slotmim.errors import SlotMIMError

# the method modules register their classes in METHODS when imported (here, at the package's top)
from slotmim.methods import dino, ibot, mae, slotmim  # noqa: F401
from slotmim.methods.base import METHODS, Method


def method_names() -> list[str]:
    return sorted(METHODS.names())


def method_class(name: str) -> type[Method]:
    if name not in METHODS:
        raise SlotMIMError(f"unknown method {name!r}; expected one of {', '.join(method_names())}")
    return METHODS.get(name)


def build_method(cfg: Config, where: str = "config", memory_factor: float = 1.0,
                 device: torch.device | str = "cpu") -> Method:
    """The method of `cfg`, after checking that `memory_factor` times its parameters fit (see `check_fits`)."""
    check_fits(cfg, where, memory_factor, device)
    return method_class(cfg.method)(cfg)


def parameter_count(cfg: Config) -> int:
    """Parameters and buffers of the method `cfg` builds (student and teacher), counted on PyTorch's meta
    device: shapes only, no memory, whatever the sizes."""
    with torch.device("meta"):
        method = method_class(cfg.method)(cfg)
    return sum(t.numel() for t in method.parameters()) + sum(t.numel() for t in method.buffers())


def _meminfo_bytes(key: str, path: str = "/proc/meminfo") -> int | None:
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024  # kB
    except (OSError, ValueError, IndexError):
        pass
    return None


def available_memory(device: torch.device | str) -> tuple[int | None, str]:
    """(bytes a new model may take, what that is) on `device`: the GPU's free memory, or the host's available
    memory, lowered to what is left under this process's address-space limit (`ulimit -v`) when there is one."""
    device = torch.device(device)
    if device.type == "cuda":  # pragma: no cover - CUDA only
        free, _ = torch.cuda.mem_get_info(device)
        return free, f"free on {device}"
    if device.type != "cpu":
        return None, ""
    have, what = _meminfo_bytes("MemAvailable"), "available on this machine"
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        used = _meminfo_bytes("VmSize", f"/proc/{os.getpid()}/status") or 0
        left = max(soft - used, 0)
        if have is None or left < have:
            have, what = left, "left under this process's address-space limit (ulimit -v)"
    return have, what


def check_fits(cfg: Config, where: str, memory_factor: float, device: torch.device | str = "cpu") -> None:
    """A one-line SlotMIMError when `memory_factor` x 4 bytes x the method's parameter count exceeds the memory
    `device` has (training holds the parameters, their gradients and two Adam moments: about 2.5 x student +
    teacher). Refused before anything is allocated, instead of an allocator traceback or the OOM killer."""
    count = parameter_count(cfg)
    need = int(count * 4 * memory_factor)
    have, what = available_memory(device)
    if have is not None and need > have:
        m = cfg.model
        raise SlotMIMError(
            f"{where}: the {cfg.method} model ({m.arch}, depth {m.depth or 'default'}, img_size {m.img_size}, "
            f"num_prototypes {m.num_prototypes}) has {count / 1e6:,.0f}M parameters and needs about "
            f"{need / 2**30:,.1f} GiB, but only {have / 2**30:,.1f} GiB is {what}; pick a smaller model.arch "
            "or model.depth (or fewer prototypes / head dimensions)")
