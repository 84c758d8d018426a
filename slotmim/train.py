"""The training loop: it only loops (the `Method` computes the loss and keeps its state, loader.py feeds batches)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn
from torch.nn.parallel import DistributedDataParallel

from slotmim import distributed
from slotmim.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    read_checkpoint,
    rng_state,
    save_atomic,
    set_rng_state,
    sweep_stale_temps,
)
from slotmim.config import Config
from slotmim.errors import SlotMIMError
from slotmim.loader import ResumableLoader, loader_state, open_catalog, steps_per_epoch
from slotmim.methods import build_method
from slotmim.methods.base import Method
from slotmim.metrics import MetricsLog, RunningMean, StepTimer, memory_gb
from slotmim.schedules import Schedules

# Values that may change between a run and its --resume without changing what is computed
# (num_workers does change the data order; the loader then warns and restarts the epoch's stream).
RESUMABLE_CHANGES = {"train.epochs", "train.max_steps", "train.checkpoint_every", "train.log_every",
                     "train.num_workers", "train.compile", "train.threads"}


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS tells it, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def choose_threads(setting: int, num_workers: int, local_ranks: int, cores: int,
                   omp_env: str | None) -> tuple[int, str]:
    """Intra-op threads for one training process, and why: `train.threads` when set, else OMP_NUM_THREADS
    when set, else this process's share of the cores less one per loader worker (each worker runs one
    thread), at least 1, so that threads + workers over all local ranks do not exceed the cores."""
    if setting > 0:
        return setting, "train.threads"
    if omp_env is not None and omp_env.strip().isdigit() and int(omp_env) > 0:
        return int(omp_env), "OMP_NUM_THREADS"
    share = max(1, cores // max(1, local_ranks))
    return max(1, share - num_workers), "auto"


def apply_threads(cfg: Config) -> str:
    """Set torch's intra-op threads for this process; return the sentence the log's first line carries."""
    ranks = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
    cores = available_cores()
    threads, why = choose_threads(cfg.train.threads, cfg.train.num_workers, ranks, cores,
                                  os.environ.get("OMP_NUM_THREADS"))
    torch.set_num_threads(threads)
    workers = cfg.train.num_workers
    per = f" per rank x {ranks} local ranks" if ranks > 1 else ""
    return (f"{threads} intra-op thread{'s' if threads != 1 else ''} + {workers} loader worker"
            f"{'s' if workers != 1 else ''}{per} on {cores} core{'s' if cores != 1 else ''} ({why})")


@dataclass
class TrainState:
    step: int = 0
    skipped_steps: int = 0
    kbar: RunningMean = dataclasses.field(default_factory=RunningMean)


def param_groups(module: nn.Module) -> list[dict[str, Any]]:
    """DINO's rule: no weight decay on biases and 1-d parameters (norms, mask token rows stay 2-d)."""
    decay, no_decay = [], []
    for name, param in module.named_parameters():
        if not param.requires_grad:
            continue
        (no_decay if name.endswith(".bias") or param.ndim == 1 else decay).append(param)
    return [{"params": decay, "apply_wd": True}, {"params": no_decay, "apply_wd": False, "weight_decay": 0.0}]


@torch.no_grad()
def clip_gradients(params: list[torch.Tensor], max_norm: float, per_param: bool) -> torch.Tensor:
    """Clip (each parameter's, as DINO/iBOT do, or the global) gradient norm; return the global norm before.

    Everything stays on the device (the norm comes back as a 0-d tensor), so nothing waits for it.
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    norms = torch._foreach_norm(grads)
    total = torch.linalg.vector_norm(torch.stack(norms))
    if max_norm > 0:
        if per_param:
            coefs = [torch.clamp(max_norm / (n + 1e-6), max=1.0) for n in norms]
            torch._foreach_mul_(grads, coefs)
        else:
            torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))
    return total


def config_differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        name = f"{prefix}{key}"
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_differences(va, vb, name + ".")
        elif (list(va) if isinstance(va, tuple) else va) != (list(vb) if isinstance(vb, tuple) else vb):
            out.append(name)
    return out


def autocasts(cfg: Config, device: torch.device) -> bool:
    """Whether the step runs under autocast: on CUDA in bf16/fp16, on CPU only with train.autocast_cpu."""
    if cfg.train.precision == "fp32":
        return False
    return device.type == "cuda" or (device.type == "cpu" and cfg.train.autocast_cpu)


def autocast_for(cfg: Config, device: torch.device):
    if not autocasts(cfg, device):
        return contextlib.nullcontext()  # CPU trains in fp32 unless train.autocast_cpu
    dtype = torch.bfloat16 if cfg.train.precision == "bf16" else torch.float16
    return torch.autocast(device.type, dtype=dtype)


def _restore(ckpt: dict, ckpt_path: Path, model: Method, optimizer, scaler, rank: int, world: int,
             cfg: Config) -> tuple["TrainState", dict]:
    """Load a resumed run's state; an entry that does not fit this run (a tensor of another shape, no rank
    states, optimizer groups of another model, a K-bar state of other fields, a negative step) is one line
    naming it, before anything is written."""
    for key in ("step", "skipped_steps", "corrupt_total"):  # corrupt_total: the loader's (ResumableLoader)
        if ckpt[key] < 0:
            raise SlotMIMError(f"--resume: checkpoint {ckpt_path} is damaged: its {key!r} is {ckpt[key]}, expected a "
                               "count of 0 or more; resume from another checkpoint")
    if not ckpt["ranks"]:
        raise SlotMIMError(f"--resume: checkpoint {ckpt_path} is damaged: it holds no rank state (ranks = []); "
                           "resume from another checkpoint")
    entry = "model"
    try:
        model.load_state_dict(ckpt["model"])
        entry = "optimizer"
        optimizer.load_state_dict(ckpt["optimizer"])
        for param, slots in optimizer.state.items():  # a moment of another shape fails only at the first step
            for name, value in slots.items():
                if isinstance(value, torch.Tensor) and value.dim() and value.shape != param.shape:
                    raise ValueError(f"state {name!r} has shape {tuple(value.shape)} for a parameter of shape "
                                     f"{tuple(param.shape)}")
        entry = "scaler"
        scaler.load_state_dict(ckpt["scaler"])
        entry = "ranks"
        saved = ckpt["ranks"][rank] if rank < len(ckpt["ranks"]) else ckpt["ranks"][0]
        set_rng_state(saved["rng"])
        entry = "kbar"
        kbar = RunningMean(**ckpt["kbar"])
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vars(kbar).values()):
            raise TypeError(f"values {vars(kbar)}")
        entry = "method state"
        state = TrainState(step=ckpt["step"], skipped_steps=ckpt["skipped_steps"],
                           kbar=kbar)
        model.load_train_state(ckpt)  # the method's own entries (SlotMIM's slot lists)
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise SlotMIMError(f"--resume: checkpoint {ckpt_path} is damaged: its {entry!r} entry does not fit this run "
                           f"({type(exc).__name__}: {first[:200]}); resume from another checkpoint") from None
    return state, saved


def train(cfg: Config, catalog_arg: str, out_dir: Path, resume: bool = False, stop_at: int | None = None,
          allow_other_catalog: bool = False) -> dict[str, Any]:
    """Train (or continue) a run in `out_dir`; returns a summary of the last step."""
    device = distributed.setup()
    threads_before = torch.get_num_threads()  # train() sets its own (apply_threads); a caller gets theirs back
    try:
        return _train(cfg, catalog_arg, Path(out_dir), resume, stop_at, device, allow_other_catalog)
    finally:
        torch.set_num_threads(threads_before)
        distributed.teardown()


def _train(cfg: Config, catalog_arg: str, out_dir: Path, resume: bool, stop_at: int | None,
           device: torch.device, allow_other_catalog: bool = False) -> dict[str, Any]:
    rank, world = distributed.rank(), distributed.world_size()
    if cfg.train.batch_size % world:
        raise SlotMIMError(f"batch size {cfg.train.batch_size} is not divisible by the {world} processes; "
                           "pick a multiple")
    catalog = open_catalog(catalog_arg)
    ckpt_path = out_dir / "checkpoints" / "last.pt"
    ckpt = None
    if resume:
        if not ckpt_path.is_file():
            raise SlotMIMError(f"--resume: no checkpoint at {ckpt_path}; start without --resume "
                               "or point --out at the run")
        ckpt = read_checkpoint(ckpt_path, map_location="cpu", for_resume=True)
        # through Config, so that a run saved before a config key existed compares with that key's default
        saved = Config.from_dict(ckpt["config"], f"{ckpt_path} config").to_dict()
        changed = [d for d in config_differences(saved, cfg.to_dict())
                   if d not in RESUMABLE_CHANGES | {"description"}]
        if changed:
            raise SlotMIMError(f"--resume: the run in {out_dir} used other settings ({', '.join(changed)}); "
                               "pass the same preset and --set values")
        pretrain_dataset = resumed_pretrain_dataset(ckpt, catalog, out_dir, allow_other_catalog)
    elif ckpt_path.is_file():
        raise SlotMIMError(f"{out_dir} already holds a run ({ckpt_path}); pass --resume to continue it "
                           "or choose another --out")
    else:
        pretrain_dataset = catalog.recipe

    threads = apply_threads(cfg)  # before the model exists, so every op runs with it
    spe = steps_per_epoch(catalog, cfg.train.batch_size)
    total_steps = cfg.train.max_steps or max(1, round(cfg.train.epochs * spe))
    schedules = Schedules.from_config(cfg, spe, total_steps)

    torch.manual_seed(cfg.train.seed)  # identical init on every rank
    # cfg.method: slotmim, mae, dino or ibot. Built on the CPU first: parameters, gradients and Adam's two
    # moments must fit there (a factor of 2.5 over student + teacher), then on the device.
    model = build_method(cfg, "--preset/--set", memory_factor=2.5,
                         device=device if device.type == "cuda" else "cpu").to(device)
    student: nn.Module = model.student
    if world > 1:
        student = DistributedDataParallel(model.student, device_ids=[device.index] if device.type == "cuda" else None)
    if cfg.train.compile:
        model.compile_()
    optimizer, scaler = build_optimizer(model, cfg, device)

    state = TrainState()
    # per-rank randomness (drop-path); restored exactly on resume
    torch.manual_seed(cfg.train.seed + 1000 * (rank + 1))
    random.seed(cfg.train.seed + rank)
    np.random.seed(cfg.train.seed + rank)
    if ckpt is not None:
        state, _ = _restore(ckpt, ckpt_path, model, optimizer, scaler, rank, world, cfg)
    loader = ResumableLoader(catalog, cfg, rank, world, stream=model.stream)  # the one owner of the stream's position
    if ckpt is not None:
        try:
            loader.load_state_dict(loader_state(ckpt, rank))
        except (KeyError, TypeError, ValueError) as exc:
            raise SlotMIMError(f"--resume: checkpoint {ckpt_path} is damaged: its loader positions do not read "
                               f"({type(exc).__name__}: {exc}); resume from another checkpoint") from None

    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
        sweep_stale_temps(ckpt_path.parent)  # temp files of a run killed while writing its checkpoint
        (out_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    log = MetricsLog(out_dir, rank == 0, total_steps, state.step, cfg.train.log_every)
    log.message(f"{cfg.preset or 'config'}: {catalog.num_rows} images in {len(catalog.shards)} shards, "
                f"{spe} steps/epoch, {total_steps} steps, batch {cfg.train.batch_size} on {world} x {device.type}, "
                f"{threads}")
    end = min(total_steps, stop_at) if stop_at is not None else total_steps
    record: dict[str, Any] = {}
    model.train()

    def redo(batch: dict[str, torch.Tensor], step: int) -> dict[str, Any]:
        return train_step(model, student, optimizer, scaler, schedules, state, batch, device, cfg, redo_of=step)

    window = StepWindow(model, state, cfg, device, log, redo)
    try:
        while state.step < end:
            if state.step % spe == 0:  # a new epoch: a fresh K-bar (and, in the loader, fresh stream positions)
                state.kbar = RunningMean()
            timer = StepTimer()
            for batch in loader:  # the rest of this epoch
                data_s = timer.lap()
                if state.step == 0:  # a fresh run (SlotMIM sizes its slot lists on the first batch)
                    model.first_batch(batch, device, lambda: autocast_for(cfg, device))
                step_record = train_step(model, student, optimizer, scaler, schedules, state, batch, device, cfg)
                step_record.update(epoch=state.step / spe, data_s=data_s,
                                   corrupt_samples=loader.corrupt_samples)
                window.add(step_record)
                timer.lap()
                checkpoint = state.step % cfg.train.checkpoint_every == 0 and state.step < end
                if state.step % cfg.train.log_every == 0 or checkpoint or state.step >= end:
                    record = window.flush() or record  # the only host synchronisation: every log_every steps
                if checkpoint:
                    _save(out_dir, model, optimizer, scaler, state, cfg, catalog, pretrain_dataset, loader)
                if state.step >= end:
                    break
            record = window.flush() or record  # the epoch's K-bar is complete before it resets
        _save(out_dir, model, optimizer, scaler, state, cfg, catalog, pretrain_dataset, loader)  # this invocation ends
    finally:
        log.close()
    return record


def step_stats(model: Method) -> tuple[str, ...]:
    """The names of a step's "stats" tensor entries: the loss, the method's metrics, then the loop's own."""
    return ("loss", *model.metrics, "grad_norm", "skipped")


class StepWindow:
    """The steps since the last log step: their metrics stay on the device until `flush`.

    `flush` reduces them over the ranks (two all-reduces), copies them to the host in one transfer (the
    only host synchronisation of the loop), updates the skipped-step count and K-bar, hands the method its
    log-step hook (`Method.log_step`), and writes one record per step. images/s is the window's mean, as the
    host runs ahead of the device.

    A step the method flagged with its `redo_metric` was skipped on the device (nothing moved); `flush` lets
    the method prepare (`Method.redo_steps`: SlotMIM grows its slot lists for the window's most keys) and
    redoes those steps on their own batches (kept until then) with `redo` (their step's schedules).
    """

    def __init__(self, model: Method, state: TrainState, cfg: Config, device: torch.device, log: MetricsLog | None,
                 redo=None):
        self.model, self.state, self.cfg, self.device, self.log = model, state, cfg, device, log
        self.redo = redo  # (batch, step) -> the redone step's record, or None: overflowed steps stay skipped
        self.records: list[dict[str, Any]] = []
        self.started = time.perf_counter()

    def add(self, record: dict[str, Any]) -> None:
        self.records.append(record)

    def flush(self) -> dict[str, Any]:
        """Write the pending records; return the last one ({} when there were none)."""
        records = self.flush_all()
        return records[-1] if records else {}

    def flush_all(self) -> list[dict[str, Any]]:
        """Write the pending records and return them all."""
        if not self.records:
            return []
        records, self.records = self.records, []
        rows, most = self._to_host(records)
        now = time.perf_counter()
        images_per_s = len(records) * self.cfg.train.batch_size / max(now - self.started, 1e-9)
        self.started = now
        state, model, kbar = self.state, self.model, self.model.kbar_metric
        names, redo_metric = step_stats(model), model.redo_metric
        redone = [i for i, row in enumerate(rows)
                  if redo_metric is not None and dict(zip(names, row)).get(redo_metric, 0.0) > 0]
        if redone and self.redo is not None:  # the method prepares (SlotMIM: longer slot lists), then the redo
            message = model.redo_steps(most, len(redone), state.step)
            again = [self.redo(records[i]["batch"], records[i]["step"] - 1) for i in redone]
            for i, record, row in zip(redone, again, self._to_host(again)[0]):
                records[i], rows[i] = {**records[i], **record, "slot_redone": True}, row  # keeps epoch, data_s
            if self.log is not None:
                self.log.message(message)
        hidden = model.hidden_metrics()
        for record, row in zip(records, rows):
            record.pop("batch", None)
            values = dict(zip(names, row))
            skipped = values.pop("skipped") > 0
            if redo_metric is not None:
                values.pop(redo_metric, None)
            state.skipped_steps += int(skipped)
            if kbar and not skipped:
                state.kbar.add(values[kbar])
            for key in hidden:
                values.pop(key, None)
            record.update(values, skipped_steps=state.skipped_steps, images_per_s=images_per_s,
                          memory_gb=memory_gb(self.device))
            if kbar:  # SlotMIM's objects per image
                record["kbar"] = state.kbar.value
            record.update(model.log_fields())
            if self.log is not None:
                self.log.step(record)
        model.log_step(most, state.step % self.cfg.train.log_every == 0)
        return records

    def _to_host(self, records: list[dict[str, Any]]) -> tuple[list[list[float]], float]:
        """The records' stats (reduced over the ranks) and the most of their `peak_metric`, in one device-to-host
        copy."""
        stats = distributed.all_reduce_mean(torch.stack([r.pop("stats") for r in records]))
        most = distributed.all_reduce_max(torch.stack([r.pop("peak") for r in records]).max())
        host = torch.cat([stats.flatten(), most.reshape(1).to(stats.dtype)]).cpu()
        return host[:-1].view_as(stats).tolist(), float(host[-1])


def fused_adamw_supported(device: torch.device) -> bool:
    from torch.utils._foreach_utils import _get_fused_kernels_supported_devices

    return device.type in _get_fused_kernels_supported_devices()


def build_optimizer(model: Method, cfg: Config, device: torch.device):
    """AdamW over the student (lr and wd are set every step) and the fp16 grad scaler (off otherwise).

    Fused AdamW (CUDA, and CPU): one kernel for the update, and it takes the skip flag as a device
    tensor (`found_inf`), so a skipped step needs no host decision.
    """
    fused = fused_adamw_supported(device)
    optimizer = torch.optim.AdamW(param_groups(model.student), lr=0.0, betas=cfg.optim.betas,
                                  **({"fused": True} if fused else {}))
    scaler = torch.amp.GradScaler(device.type, enabled=autocasts(cfg, device) and cfg.train.precision == "fp16")
    return optimizer, scaler


def train_step(model: Method, student: nn.Module, optimizer, scaler, schedules: Schedules, state: TrainState,
               batch: dict[str, torch.Tensor], device: torch.device, cfg: Config,
               redo_of: int | None = None) -> dict[str, Any]:
    """One optimisation step on one batch from the loader, without waiting for the device.

    Returns the step's schedule values (host floats) and its metrics as device tensors ("stats" in
    the order of `step_stats(model)`, "peak": the method's `peak_metric`); `StepWindow.flush` brings those to
    the host.
    A step whose loss is not finite on some rank, or whose fp16 gradients overflow, is skipped on every
    rank on the device: the fused AdamW kernel gets the flag as `found_inf`, and the method's
    `after_step` leaves its EMA teacher and centers as they are (momentum 1, centers kept). So is a step
    the method flags with its `redo_metric` on some rank (SlotMIM: present keys overflowing the slot lists);
    its record keeps the batch, and `StepWindow.flush` redoes it (`redo_of`: the step redone; its schedules,
    and `state.step` stays).
    """
    step = state.step if redo_of is None else redo_of
    trainable = [p for p in model.student.parameters() if p.requires_grad]
    lr, wd = schedules.lr(step), schedules.weight_decay_at(step)
    for group in optimizer.param_groups:
        group["lr"] = lr
        if group["apply_wd"]:
            group["weight_decay"] = wd
    teacher_temp = schedules.teacher_temp_at(step)
    # the EMA that makes step+1's teacher uses m(step+1), as the reference's update at the start of a step does
    momentum = schedules.momentum(step + 1)
    frozen = schedules.prototypes_frozen(step)

    inputs = model.inputs(batch, device)
    with autocast_for(cfg, device):
        out = model.compute_losses(inputs, step, schedules, student=student)
    loss = out["loss"]
    # 1.0 where the loss is not finite, or the method flags a redo, on some rank: every rank agrees, so a
    # skipped step skips everywhere (one all-reduce carries both: 2 = not finite)
    finite = torch.isfinite(loss.detach()).float()
    zeros = torch.zeros((), device=finite.device)
    overflow = (out.get(model.redo_metric, zeros) if model.redo_metric is not None else zeros).float()
    worst = distributed.all_reduce_max(torch.maximum(2.0 * (1.0 - finite), overflow))
    skip, not_finite = (worst > 0).float(), (worst > 1).float()
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    if scaler.is_enabled():
        scaler.unscale_(optimizer)
    grad_norm = clip_gradients(trainable, cfg.optim.clip_grad, cfg.optim.clip_per_param)
    if frozen:
        for p in model.frozen_parameters():
            p.grad = None
    if scaler.is_enabled():  # the scaler's own overflow flag, joined with the skip flag, goes to the fused kernel
        found = scaler._found_inf_per_device(optimizer)
        own = {d: flag.clone() for d, flag in found.items()}
        for flag in found.values():
            flag.copy_(torch.maximum(flag, skip.to(flag.device)))
        skip = torch.maximum(skip, sum(flag.to(skip.device) for flag in found.values()).clamp(max=1.0)).reshape(())
        _optimizer_step(optimizer, None, lambda: scaler.step(optimizer))
        for d, flag in found.items():  # the scale backs off for inf gradients or loss, not for a slot-list overflow
            flag.copy_(torch.maximum(own[d], not_finite.to(flag.device)))
        scaler.update()
    else:
        _optimizer_step(optimizer, skip, optimizer.step)
    model.after_step(out, momentum, skip)  # EMA teacher, centers: device-side, kept on a skipped step
    if redo_of is None:
        state.step += 1
    zero = loss.new_zeros((), dtype=torch.float32)
    stats = torch.stack([loss.detach().float(), *(out.get(k, zero).detach().float() for k in model.metrics),
                         grad_norm.to(zero.device).float(), skip.float()])
    record = {
        "step": step + 1, "stats": stats,
        "peak": out.get(model.peak_metric, zero) if model.peak_metric is not None else zero,
        "lr": lr, "weight_decay": wd, "momentum": momentum, "teacher_temp": teacher_temp,
        "prototypes_frozen": frozen,
    }
    if model.redo_metric is not None:
        record["batch"] = batch  # for a redo, should the method flag one (the host copy is kept)
    return record


def _optimizer_step(optimizer, skip: torch.Tensor | None, step) -> None:
    """Run `step` with the skip flag handed to a fused optimizer; other optimizers decide on the host."""
    if skip is None:
        step()
    elif optimizer.defaults.get("fused"):
        optimizer.found_inf = skip.reshape(())
        try:
            step()
        finally:
            del optimizer.found_inf
    elif not bool(skip > 0):  # no fused kernel on this device: the one place that waits for the device
        step()


def resumed_pretrain_dataset(ckpt: dict[str, Any], catalog, out_dir: Path, allow_other: bool) -> str:
    """The pre-training dataset label of a resumed run; another catalog than the run's is refused unless
    `allow_other` (then the label names both, e.g. 'coco-plus+inet-241k', so evaluations do not credit
    the run to the second catalog alone)."""
    old_path, old_digest = ckpt.get("catalog"), ckpt.get("catalog_digest")
    old_label = str(ckpt.get("pretrain_dataset") or "")
    same_path = old_path is not None and Path(old_path).resolve() == Path(catalog.path).resolve()
    same_build = old_digest is not None and old_digest == catalog.digest
    if same_path or same_build or old_path is None:
        return old_label or catalog.recipe
    if not allow_other:
        raise SlotMIMError(f"--resume: the run in {out_dir} trained on {old_path}, not {catalog.path}; pass "
                           "the run's catalog, or --allow-other-catalog to continue it on this one (its "
                           f"pre-training dataset is then labelled {old_label or '?'}+{catalog.recipe})")
    parts = old_label.split("+") if old_label else []
    return "+".join(parts + ([catalog.recipe] if catalog.recipe not in parts else []))


def _save(out_dir: Path, model: Method, optimizer, scaler, state: TrainState, cfg: Config, catalog,
          pretrain_dataset: str, loader: ResumableLoader) -> None:
    """Every rank contributes its RNG and stream position; rank 0 writes the file."""
    model.apply_pending()  # centers queued by the last step
    position = loader.state_dict()
    mine = {"rng": rng_state(), "cursors": position["cursors"], "corrupt": position["corrupt"]}
    if distributed.world_size() > 1:
        ranks: list[Any] = [None] * distributed.world_size()
        torch.distributed.all_gather_object(ranks, mine)
    else:
        ranks = [mine]
    if distributed.rank() == 0:
        save_atomic({
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": cfg.to_dict(),
            "pretrain_dataset": pretrain_dataset,
            "catalog": str(catalog.path),
            "catalog_digest": catalog.digest,
            "step": state.step,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scaler": scaler.state_dict(),
            "skipped_steps": state.skipped_steps,
            "corrupt_total": position["corrupt_total"],
            "kbar": state.kbar.state(),
            "world_size": position["world_size"],  # the loader's, which owns the stream
            "num_workers": position["num_workers"],
            **model.train_state(),  # the method's own entries (SlotMIM: slot_capacity, slot_keys_max, ...)
            "ranks": ranks,
        }, out_dir / "checkpoints" / "last.pt")
    if distributed.world_size() > 1:
        torch.distributed.barrier()
