"""Catalog-driven loader: shard list from the catalog, shards streamed with webdataset.

Epoch length comes from the catalog's row count: steps_per_epoch = rows // global_batch. Each
rank's DataLoader workers play *roles*; role r of rank k produces the batches of steps r, r+W,
r+2W, ... of the epoch (W workers; DataLoader takes batches from its workers in turn). Per epoch the
shard list is shuffled with (seed, epoch) and dealt out over all (rank, role) streams; a stream
whose shards run out before its quota resamples shards at random, so every rank sees the same
number of steps. Samples pass a seeded shuffle buffer; corrupt ones are skipped and counted.

Exact resume: each batch of a stream reports, per role, how many samples the role has consumed.
`ResumableLoader` (the model: mosaicml streaming's `StreamingDataLoader`) is the one owner of that
position: it takes the counts off each batch, and its `state_dict()` / `load_state_dict()` are what a
checkpoint keeps and a resumed run starts from. On resume role r skips that many raw samples (no
decoding) and the augmentation of a batch depends only on (seed, epoch, rank, step), so the resumed
run sees bit-identical batches as long as world size and worker count are unchanged.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import random
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import webdataset as wds
from PIL import Image
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from slotmim.config import Config
from slotmim.errors import SlotMIMError
from slotmim.masking import BlockMasking
from slotmim.method_config import model_patch_size
from slotmim.views import TwoViewTransform
from slotmim_core.catalogs import Catalog

logger = logging.getLogger(__name__)

AUTO_OPEN_SHARDS = 16  # train.open_shards = 0 on a grouped catalog (benchmarks/bench_ego4d.py --case mixing)


# ---------------------------------------------------------------------------------------------
# Catalog: the core's (slotmim_core.catalogs.Catalog: the finished-build rule, the shard containment rule)


def open_catalog(arg: str | os.PathLike) -> Catalog:
    """The finished build ``arg`` names, its shard list read and checked (every shard inside its ``shards/``
    folder, every shard file there, at least one row); the core's one-line errors pass through as they are."""
    catalog = Catalog.open(arg)
    catalog.shards  # noqa: B018 - read and checked here, before any worker starts
    if not catalog.num_rows:
        raise SlotMIMError(f"catalog {catalog.path} has no rows (empty shard list); nothing to train on")
    return catalog


# ---------------------------------------------------------------------------------------------
# Stream


@dataclass
class StreamPlan:
    """Where a rank's stream starts: the epoch, the step in it, and per-role consumed samples."""

    epoch: int = 0
    start_step: int = 0
    cursors: dict[int, int] = field(default_factory=dict)  # role -> raw samples consumed this epoch
    corrupt: dict[int, int] = field(default_factory=dict)  # role -> corrupt samples this epoch


def _seed(*parts: Any) -> str:
    return "-".join(str(p) for p in parts)


class _Skipped(Exception):
    pass


class TwoViewStream(IterableDataset):
    """Yields this rank's batches of one epoch (from `plan.start_step` on), as dicts of tensors."""

    def __init__(self, shards: list[str], cfg: Config, steps_per_epoch: int, batch_size: int,
                 rank: int, world_size: int, plan: StreamPlan):
        self.shards = shards
        self.steps_per_epoch = steps_per_epoch
        self.batch_size = batch_size
        self.rank, self.world_size = rank, world_size
        self.plan = plan
        self.seed = cfg.train.seed
        self.shuffle_buffer = cfg.train.shuffle_buffer
        self.open_shards = cfg.train.open_shards or 1
        grid = cfg.model.img_size // model_patch_size(cfg.model)
        masking = None
        if cfg.mask.enabled:
            masking = BlockMasking((grid, grid), cfg.mask.ratio_min, cfg.mask.ratio_max, cfg.mask.min_patches,
                                   cfg.mask.aspect_min)
        self.grid = grid
        self.transform = TwoViewTransform(cfg.views, cfg.model.img_size, masking)

    # -- which shards and steps a role owns
    def _role(self) -> tuple[int, int]:
        info = get_worker_info()
        num_workers = info.num_workers if info is not None else 1
        worker = info.id if info is not None else 0
        # the DataLoader asks worker 0 first, so worker 0 must own the resume step
        return (worker + self.plan.start_step) % num_workers, num_workers

    def _raw_samples(self, role: int, num_workers: int) -> Iterator[dict]:
        epoch = self.plan.epoch
        order = list(self.shards)
        random.Random(_seed(self.seed, "shards", epoch)).shuffle(order)
        streams = self.world_size * num_workers
        own = order[self.rank * num_workers + role:: streams]
        rng = random.Random(_seed(self.seed, "stream", epoch, self.rank, role))
        # Up to `open_shards` of the stream's shards are read at once, each sample taken from one of them
        # at random (seeded; a spent shard is replaced by the next). A shard of a video source holds a
        # few hundred videos (the builder groups frames by video, each shard written in a shuffled
        # order), so one shard at a time would give the shuffle buffer only those videos.
        mix = random.Random(_seed(self.seed, "mix", epoch, self.rank, role))

        def next_shard() -> list:
            shard = own.pop(0) if own else rng.choice(self.shards)  # resample once own shards are spent
            return [shard, iter(wds.tarfile_to_samples(handler=self._tar_error)(iter([{"url": shard}]))), False]

        # [shard, its samples, yielded any]; no more lanes than own shards (no shard read twice at once)
        lanes = [next_shard() for _ in range(max(1, min(self.open_shards, len(own))))]
        empty_in_a_row = 0
        while True:
            lane = lanes[mix.randrange(len(lanes))] if len(lanes) > 1 else lanes[0]
            sample = next(lane[1], None)
            if sample is None:
                if not lane[2]:
                    empty_in_a_row += 1
                    if empty_in_a_row > 2 * len(self.shards) + 10:
                        raise SlotMIMError(f"no samples could be read from the shards under {Path(lane[0]).parent} "
                                           f"(last: {lane[0]})")
                lane[:] = next_shard()
                continue
            lane[2] = True
            empty_in_a_row = 0
            yield sample

    def _tar_error(self, exc: Exception) -> bool:
        warnings.warn(f"skipping unreadable shard data: {exc}")
        self._tar_errors += 1
        return True

    def _shuffled(self, samples: Iterator[dict], rng: random.Random) -> Iterator[dict]:
        buffer: list[dict] = []
        for sample in samples:
            if len(buffer) < self.shuffle_buffer:  # filling: the sample that fills it is swapped in by the next one
                buffer.append(sample)
                continue
            index = rng.randrange(len(buffer))
            buffer[index], sample = sample, buffer[index]
            yield sample
        # the stream is infinite; this point is not reached

    def _decode(self, sample: dict, rng: random.Random):
        jpeg = sample.get("jpg") or sample.get("jpeg")
        if not jpeg:
            raise _Skipped()
        try:
            return self.transform(jpeg, rng)
        except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:  # corrupt or truncated JPEG
            raise _Skipped() from exc

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        role, num_workers = self._role()
        self._tar_errors = 0
        epoch = self.plan.epoch
        cursor = self.plan.cursors.get(role, 0)
        corrupt = self.plan.corrupt.get(role, 0)
        stream = self._shuffled(self._raw_samples(role, num_workers),
                                random.Random(_seed(self.seed, "shuffle", epoch, self.rank, role)))
        for _ in range(cursor):  # exact resume: skip what this role already consumed, without decoding
            next(stream)
        self._tar_errors = 0  # those were counted before the checkpoint
        first = self.plan.start_step - (self.plan.start_step % num_workers) + role
        if first < self.plan.start_step:
            first += num_workers
        for step in range(first, self.steps_per_epoch, num_workers):
            items = []
            failed_in_a_row = 0
            while len(items) < self.batch_size:
                sample = next(stream)
                cursor += 1
                rng = random.Random(_seed(self.seed, "aug", epoch, self.rank, step, len(items)))
                try:
                    items.append(self._decode(sample, rng))
                    failed_in_a_row = 0
                except _Skipped:
                    corrupt += 1
                    failed_in_a_row += 1
                    if failed_in_a_row > 1000:
                        raise SlotMIMError(
                            f"1000 samples in a row failed to decode (last: {sample.get('__url__')} "
                            f"key {sample.get('__key__')}); are the shards JPEG webdataset tars?") from None
            yield self._collate(items, step, role, cursor, corrupt + self._tar_errors)

    def _collate(self, items, step: int, role: int, cursor: int, corrupt: int) -> dict[str, torch.Tensor]:
        batch = {
            "view1": torch.stack([it.views[0] for it in items]),
            "view2": torch.stack([it.views[1] for it in items]),
            "crop1": torch.tensor([it.crops[0] for it in items], dtype=torch.float32),
            "crop2": torch.tensor([it.crops[1] for it in items], dtype=torch.float32),
            "flip1": torch.tensor([it.flips[0] for it in items]),
            "flip2": torch.tensor([it.flips[1] for it in items]),
            "photometric1": torch.tensor([it.photometric[0] for it in items], dtype=torch.float32),
            "photometric2": torch.tensor([it.photometric[1] for it in items], dtype=torch.float32),
            "step": torch.tensor(step),
            "role": torch.tensor(role),
            "cursor": torch.tensor(cursor),
            "corrupt": torch.tensor(corrupt),
        }
        if items[0].masks is not None:
            batch["mask1"] = torch.from_numpy(np.stack([it.masks[0] for it in items]))
            batch["mask2"] = torch.from_numpy(np.stack([it.masks[1] for it in items]))
        return batch


def steps_per_epoch(catalog: Catalog, global_batch: int) -> int:
    steps = catalog.num_rows // global_batch
    if steps == 0:
        raise SlotMIMError(
            f"catalog {catalog.path} has {catalog.num_rows} rows, fewer than one global batch of {global_batch}; "
            f"lower --batch-size"
        )
    return steps


def make_loader(catalog: Catalog, cfg: Config, rank: int, world_size: int, plan: StreamPlan,
                num_workers: int | None = None, stream: type[TwoViewStream] = TwoViewStream) -> DataLoader:
    """The DataLoader over one epoch of this rank's batches, from `plan.start_step` on; `stream`: the method's
    (`Method.stream`: two views, or multi-crop)."""
    per_rank = cfg.train.batch_size // world_size
    if cfg.train.open_shards == 0:  # auto
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, open_shards=AUTO_OPEN_SHARDS
                                                                 if catalog.grouped else 1))
    dataset = stream([s for s, _ in catalog.shards], cfg, steps_per_epoch(catalog, cfg.train.batch_size),
                     per_rank, rank, world_size, plan)
    workers = cfg.train.num_workers if num_workers is None else num_workers
    return DataLoader(
        dataset,
        batch_size=None,
        num_workers=workers,
        pin_memory=torch.cuda.is_available(),
        prefetch_factor=2 if workers > 0 else None,
        persistent_workers=False,
        # a private generator, so creating the loader never draws from the training RNG
        generator=torch.Generator().manual_seed(cfg.train.seed),
    )


# The entries of a batch that carry the stream's position from a loader worker to `ResumableLoader`.
POSITION_KEYS = ("role", "cursor", "corrupt")


class ResumableLoader:
    """This rank's batches, epoch after epoch, and the one owner of where its stream stands.

    Iterating yields the batches from the current step to the end of its epoch (one DataLoader per
    epoch, as `make_loader` builds it); the next iteration goes on where the last batch taken left
    off, in the next epoch once one is spent. The position entries (`POSITION_KEYS`) are taken off
    each batch. `state_dict()` is the position after the last batch taken:

        {"step": global step of the next batch, "cursors": {role: raw samples consumed this epoch},
         "corrupt": {role: corrupt samples this epoch}, "corrupt_total": corrupt samples of finished
         epochs, "world_size": ranks, "num_workers": loader workers per rank}

    and `load_state_dict(state)` continues from one. A state saved with another world size or worker
    count keeps its step and corrupt count but restarts the epoch's data order (with a warning on rank 0).
    """

    def __init__(self, catalog: Catalog, cfg: Config, rank: int, world_size: int, num_workers: int | None = None,
                 stream: type[TwoViewStream] = TwoViewStream):
        self.catalog, self.cfg, self.rank, self.world_size = catalog, cfg, rank, world_size
        self.stream = stream  # the method's (`Method.stream`)
        self.num_workers = cfg.train.num_workers if num_workers is None else num_workers
        self.steps_per_epoch = steps_per_epoch(catalog, cfg.train.batch_size)
        self.step = 0
        self.cursors: dict[int, int] = {}
        self.corrupt: dict[int, int] = {}
        self.corrupt_total = 0

    @property
    def epoch(self) -> int:
        return self.step // self.steps_per_epoch

    @property
    def corrupt_samples(self) -> int:
        """Corrupt samples passed over so far, in all epochs."""
        return self.corrupt_total + sum(self.corrupt.values())

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        epoch, start = divmod(self.step, self.steps_per_epoch)
        if start == 0:  # a new epoch: fresh stream positions
            self.corrupt_total += sum(self.corrupt.values())
            self.cursors, self.corrupt = {}, {}
        plan = StreamPlan(epoch=epoch, start_step=start, cursors=dict(self.cursors), corrupt=dict(self.corrupt))
        for batch in make_loader(self.catalog, self.cfg, self.rank, self.world_size, plan, self.num_workers,
                                 self.stream):
            role = int(batch.pop("role"))
            self.cursors[role] = int(batch.pop("cursor"))
            self.corrupt[role] = int(batch.pop("corrupt"))
            self.step += 1
            yield batch

    def state_dict(self) -> dict[str, Any]:
        return {"step": self.step, "cursors": dict(self.cursors), "corrupt": dict(self.corrupt),
                "corrupt_total": self.corrupt_total, "world_size": self.world_size, "num_workers": self.num_workers}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from `state` (as `state_dict` gives it); a malformed one raises KeyError, TypeError or
        ValueError before anything changes."""
        step, corrupt_total = int(state["step"]), int(state["corrupt_total"])
        if (state["world_size"], state["num_workers"]) == (self.world_size, self.num_workers):
            cursors, corrupt = dict(state["cursors"]), dict(state["corrupt"])
        else:
            if self.rank == 0:
                logger.warning("resuming with %d ranks x %d workers instead of %d x %d: the data order of this "
                               "epoch restarts", self.world_size, self.num_workers, state["world_size"],
                               state["num_workers"])
            cursors, corrupt = {}, {}
        self.step, self.corrupt_total, self.cursors, self.corrupt = step, corrupt_total, cursors, corrupt


def loader_state(ckpt: dict[str, Any], rank: int) -> dict[str, Any]:
    """A training checkpoint's loader position for `rank`, as `ResumableLoader.load_state_dict` takes it.

    The checkpoint keeps it split as it always has (so every checkpoint written so far reads the same): the
    step, `corrupt_total`, `world_size` and `num_workers` at the top, each rank's `cursors` and `corrupt`
    in its entry of `ranks` (rank 0's for a rank the checkpoint has no entry for)."""
    saved = ckpt["ranks"][rank] if rank < len(ckpt["ranks"]) else ckpt["ranks"][0]
    state = {key: ckpt[key] for key in ("step", "corrupt_total", "world_size", "num_workers")}
    state.update({key: saved[key] for key in ("cursors", "corrupt") if key in saved})  # read only if they apply
    return state

