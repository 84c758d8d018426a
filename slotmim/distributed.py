"""Process-group helpers: torchrun setup, and the collectives the losses and loop need."""

from __future__ import annotations

import datetime
import os

import torch
import torch.distributed as dist


def is_on() -> bool:
    return dist.is_available() and dist.is_initialized()


def rank() -> int:
    return dist.get_rank() if is_on() else 0


def world_size() -> int:
    return dist.get_world_size() if is_on() else 1


def setup() -> torch.device:
    """Join the torchrun process group when launched by torchrun; pick this rank's device."""
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1:
        if torch.cuda.is_available():  # pragma: no cover - NCCL ranks need GPUs (the CPU path is gloo)
            local_rank = int(os.environ.get("LOCAL_RANK", 0))
            torch.cuda.set_device(local_rank)
            dist.init_process_group("nccl", timeout=datetime.timedelta(minutes=30))
            return torch.device("cuda", local_rank)
        dist.init_process_group("gloo", timeout=datetime.timedelta(minutes=30))
        return torch.device("cpu")
    return torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")


def teardown() -> None:
    if is_on():
        dist.barrier()
        dist.destroy_process_group()


def all_reduce_mean(tensor: torch.Tensor) -> torch.Tensor:
    if is_on() and world_size() > 1:
        tensor = tensor.clone()
        dist.all_reduce(tensor)
        tensor /= world_size()
    return tensor


def all_reduce_max(tensor: torch.Tensor) -> torch.Tensor:
    if is_on() and world_size() > 1:
        tensor = tensor.clone()
        dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
    return tensor


def all_reduce_min(tensor: torch.Tensor) -> torch.Tensor:
    if is_on() and world_size() > 1:
        tensor = tensor.clone()
        dist.all_reduce(tensor, op=dist.ReduceOp.MIN)
    return tensor


@torch.no_grad()
def gather_fixed(rows: torch.Tensor) -> torch.Tensor:
    """Concatenate every rank's [n, ...] tensor (the same n everywhere) in rank order; no sizes exchanged."""
    if not is_on() or world_size() == 1:
        return rows
    flag = rows.dtype == torch.bool  # gloo has no bool all_gather
    send = rows.to(torch.uint8) if flag else rows.contiguous()
    gathered = [torch.empty_like(send) for _ in range(world_size())]
    dist.all_gather(gathered, send)
    out = torch.cat(gathered, dim=0)
    return out.bool() if flag else out
