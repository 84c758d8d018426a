"""The catalog-driven loader: resolution and errors, equal steps per rank, corrupt samples, exact resume."""


import random

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from slotmim.config import load_preset
from slotmim.errors import SlotMIMError
from slotmim.loader import StreamPlan, make_loader, open_catalog, steps_per_epoch
from slotmim_core.catalogs import BadCatalog, BuildInfo, shard_path
from slotmim_core.errors import UserError
from tests.helpers.slotmim_catalogs import write_catalog

torch.set_num_threads(1)


def _cfg(batch_size=8):
    cfg = load_preset("cpu-smoke")
    cfg.train.batch_size = batch_size
    cfg.train.shuffle_buffer = 16
    return cfg


def test_resolve_catalog_by_path_folder_and_recipe_name(tiny_catalog, monkeypatch):
    assert open_catalog(tiny_catalog).path == tiny_catalog
    assert open_catalog(tiny_catalog.parent).path == tiny_catalog
    monkeypatch.setenv("SLOTMIM_CATALOGS", str(tiny_catalog.parent.parent))
    assert open_catalog("tiny").path == tiny_catalog


def test_missing_catalog_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOTMIM_CATALOGS", str(tmp_path))
    with pytest.raises(UserError, match="catalog nope not found.*builders build nope"):
        open_catalog("nope")


def test_empty_and_broken_catalogs_are_errors(tmp_path, tiny_catalog):
    table = pq.read_table(tiny_catalog)
    (tmp_path / "empty").mkdir()
    pq.write_table(table.slice(0, 0), tmp_path / "empty" / "catalog.parquet")
    for folder in (tmp_path / "empty", tmp_path / "noshards", tmp_path):  # finished builds: build.json written
        folder.mkdir(exist_ok=True)
        BuildInfo(recipe=folder.name).write(folder)
    with pytest.raises(SlotMIMError, match="no rows"):
        open_catalog(tmp_path / "empty")
    pq.write_table(table, tmp_path / "noshards" / "catalog.parquet")
    with pytest.raises(UserError, match="4 of 4 shards missing"):
        open_catalog(tmp_path / "noshards")
    (tmp_path / "junk.parquet").write_text("not parquet")
    with pytest.raises(UserError, match="could not be read"):
        open_catalog(tmp_path / "junk.parquet")
    with pytest.raises(SlotMIMError, match="fewer than one global batch"):
        steps_per_epoch(open_catalog(tiny_catalog), 64)


def test_catalog_shards_come_from_the_catalog(demo_catalog):
    catalog = open_catalog(demo_catalog)
    assert catalog.num_rows == sum(n for _, n in catalog.shards) == pq.read_metadata(demo_catalog).num_rows
    assert len(catalog.shards) > 1


@pytest.mark.parametrize("num_workers", [0, 2])
def test_every_rank_gets_the_same_number_of_full_batches(tiny_catalog, num_workers):
    cfg = _cfg(batch_size=6)
    catalog = open_catalog(tiny_catalog)
    world = 3  # 4 shards over 3 ranks (x workers): some streams must resample
    per_rank = []
    for rank in range(world):
        batches = list(make_loader(catalog, cfg, rank, world, StreamPlan(epoch=0), num_workers=num_workers))
        per_rank.append(len(batches))
        steps = [int(b["step"]) for b in batches]
        assert steps == list(range(len(batches)))  # DataLoader order is step order
        for b in batches:
            assert b["view1"].shape == (2, 3, 64, 64)
            assert b["view1"].dtype == torch.uint8 and b["mask1"].shape[1:] == (8, 8)
    assert per_rank == [steps_per_epoch(catalog, 6)] * world == [6] * world


def test_corrupt_samples_are_skipped_and_counted(tiny_catalog):
    cfg = _cfg(batch_size=8)
    catalog = open_catalog(tiny_catalog)
    batches = list(make_loader(catalog, cfg, 0, 1, StreamPlan(epoch=0), num_workers=0))
    # 40 rows = 5 full batches; the two truncated JPEGs were read, skipped and counted
    assert len(batches) == 5 and all(b["view1"].shape[0] == 8 for b in batches)
    assert int(batches[-1]["corrupt"]) >= 2
    assert int(batches[-1]["cursor"]) == 40 + int(batches[-1]["corrupt"])


@pytest.mark.parametrize("num_workers", [0, 2])
def test_stream_resumes_exactly(tiny_catalog, num_workers):
    cfg = _cfg(batch_size=4)
    catalog = open_catalog(tiny_catalog)
    full = list(make_loader(catalog, cfg, 0, 1, StreamPlan(epoch=1), num_workers=num_workers))
    resume_at = 5
    cursors, corrupt = {}, {}
    for b in full[:resume_at]:
        cursors[int(b["role"])] = int(b["cursor"])
        corrupt[int(b["role"])] = int(b["corrupt"])
    rest = list(make_loader(catalog, cfg, 0, 1, StreamPlan(1, resume_at, cursors, corrupt), num_workers=num_workers))
    assert [int(b["step"]) for b in rest] == list(range(resume_at, len(full)))
    for a, b in zip(full[resume_at:], rest):
        for key in ("view1", "view2", "mask1", "mask2", "crop1", "crop2", "flip1", "flip2", "cursor", "corrupt"):
            assert torch.equal(a[key], b[key]), key


def test_epochs_differ(tiny_catalog):
    cfg = _cfg(batch_size=8)
    catalog = open_catalog(tiny_catalog)
    e0 = next(iter(make_loader(catalog, cfg, 0, 1, StreamPlan(epoch=0), num_workers=0)))
    e1 = next(iter(make_loader(catalog, cfg, 0, 1, StreamPlan(epoch=1), num_workers=0)))
    assert not torch.equal(e0["view1"], e1["view1"])


def test_shards_without_samples_are_an_error_not_a_hang(tmp_path, tiny_catalog):
    import tarfile

    table = pq.read_table(tiny_catalog)
    (tmp_path / "shards").mkdir()
    for name in set(table.column("shard").to_pylist()):
        tarfile.open(tmp_path / "shards" / name, "w").close()  # valid but empty tars
    pq.write_table(table, tmp_path / "catalog.parquet")
    BuildInfo(recipe="empty-tars").write(tmp_path)
    loader = make_loader(open_catalog(tmp_path), _cfg(), 0, 1, StreamPlan(), num_workers=0)
    with pytest.raises(SlotMIMError, match="no samples could be read"):
        next(iter(loader))


def test_open_shards_interleave_and_resume_exactly(tiny_catalog):
    from slotmim.loader import TwoViewStream

    cfg = _cfg(batch_size=4)
    catalog = open_catalog(tiny_catalog)
    shards = [s for s, _ in catalog.shards]
    urls = {}
    for k in (1, 3):
        cfg.train.open_shards = k
        stream = TwoViewStream(shards, cfg, 10, 4, 0, 1, StreamPlan(epoch=0))
        stream._tar_errors = 0
        raw = stream._raw_samples(0, 1)
        urls[k] = [next(raw)["__url__"] for _ in range(30)]
    runs = lambda u: 1 + sum(a != b for a, b in zip(u, u[1:]))  # noqa: E731
    assert runs(urls[1]) <= 4 < runs(urls[3])  # one shard after another vs. interleaved
    assert sorted(set(urls[3])) == sorted(set(shards))
    full = list(make_loader(catalog, cfg, 0, 1, StreamPlan(epoch=1), num_workers=0))
    cursors = {int(full[3]["role"]): int(full[3]["cursor"])}
    corrupt = {int(full[3]["role"]): int(full[3]["corrupt"])}
    rest = list(make_loader(catalog, cfg, 0, 1, StreamPlan(1, 4, cursors, corrupt), num_workers=0))
    for a, b in zip(full[4:], rest, strict=True):
        assert torch.equal(a["view1"], b["view1"]) and torch.equal(a["cursor"], b["cursor"])
    cfg.train.open_shards = -1
    with pytest.raises(SlotMIMError, match=r"open_shards must be a finite number in \[0, 4096\], got -1"):
        cfg.validate("test")


def _own_shards(monkeypatch, shards_list, rank, world, role, workers, epoch):
    """The shards stream (rank, role) reads before it starts resampling."""
    import webdataset as wds

    from slotmim.config import load_preset
    from slotmim.loader import StreamPlan, TwoViewStream

    monkeypatch.setattr(wds, "tarfile_to_samples", lambda handler: (lambda urls: iter([{"url": next(urls)["url"]}])))
    cfg = load_preset("cpu-smoke")
    stream = TwoViewStream(shards_list, cfg, 10, 2, rank, world, StreamPlan(epoch=epoch))
    per_stream = len(shards_list) // (world * workers)
    samples = stream._raw_samples(role, workers)
    return [next(samples)["url"] for _ in range(per_stream)]


def test_every_rank_and_worker_reads_its_own_shards(monkeypatch):
    names = [f"/c/shards/{i:06d}.tar" for i in range(12)]
    world, workers = 2, 3
    deals = {}
    for epoch in (0, 1):
        deal = {(r, w): _own_shards(monkeypatch, names, r, world, w, workers, epoch)
                for r in range(world) for w in range(workers)}
        flat = [s for own in deal.values() for s in own]
        assert len(flat) == len(set(flat)) == 12 and set(flat) == set(names), deal  # disjoint, complete
        deals[epoch] = deal
    assert deals[0] != deals[1]  # reshuffled per epoch
    assert _own_shards(monkeypatch, names, 1, world, 2, workers, 0) == deals[0][(1, 2)]  # deterministic


def test_loader_without_masks(tiny_catalog):
    cfg = load_preset("cpu-smoke")
    cfg.update({"mask": {"enabled": False}, "loss": {"use_within": False}, "train": {"batch_size": 8,
                                                                                   "shuffle_buffer": 16}}, "cfg")
    batches = list(make_loader(open_catalog(tiny_catalog), cfg, 0, 1, StreamPlan(epoch=0), num_workers=0))
    assert len(batches) == 5
    assert all("mask1" not in b and "mask2" not in b and b["view1"].shape == (8, 3, 64, 64) for b in batches)


def test_loader_stops_when_nothing_decodes(tmp_path):
    catalog = write_catalog(tmp_path / "broken", num_images=1004, per_shard=1004, corrupt=tuple(range(1004)),
                            size=(8, 8))
    cfg = load_preset("cpu-smoke")
    cfg.train.batch_size, cfg.train.shuffle_buffer = 4, 1
    loader = make_loader(open_catalog(catalog), cfg, 0, 1, StreamPlan(epoch=0), num_workers=0)
    with pytest.raises(SlotMIMError) as info:
        next(iter(loader))
    text = str(info.value)
    assert text.startswith("1000 samples in a row failed to decode (last: ")
    assert text.endswith("); are the shards JPEG webdataset tars?") and "000000.tar" in text


@pytest.mark.parametrize("name", [3, "", "a\x00b", "a\\b"])
def test_shard_names_that_are_not_file_names(name, tmp_path):
    with pytest.raises(BadCatalog) as info:  # the core's one containment rule, which the loader applies
        shard_path(tmp_path, name)
    assert str(info.value) == (f"catalog {tmp_path}: shard {name!r} is not a file name under "
                               "shards/; rebuild it with `builders build`")


def test_catalog_rows_without_a_shard(tmp_path):
    path = tmp_path / "catalog.parquet"
    pq.write_table(pa.table({"shard": pa.array(["000000.tar", None], pa.string())}), path)
    BuildInfo(recipe="holes").write(tmp_path)  # a finished build whose catalog has a row without a shard
    with pytest.raises(BadCatalog) as info:
        open_catalog(path)
    assert str(info.value) == f"catalog {path} has rows without a shard; rebuild it with `builders build`"


def test_samples_without_an_image_are_skipped_and_counted(tmp_path):
    import io
    import tarfile

    catalog = write_catalog(tmp_path / "c", num_images=8, per_shard=8, size=(40, 40))
    shard = catalog.parent / "shards" / "000000.tar"
    with tarfile.open(shard) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    with tarfile.open(shard, "w") as tar:  # a sample holding only a caption comes first
        info = tarfile.TarInfo("caption-only.txt")
        info.size = 5
        tar.addfile(info, io.BytesIO(b"hello"))
        for member, data in members:
            tar.addfile(member, io.BytesIO(data))
    cfg = load_preset("cpu-smoke")
    cfg.train.batch_size, cfg.train.shuffle_buffer = 4, 1
    batches = list(make_loader(open_catalog(catalog), cfg, 0, 1, StreamPlan(epoch=0), num_workers=0))
    assert len(batches) == 2 and [int(b["corrupt"]) for b in batches] == [1, 1]
    assert [int(b["cursor"]) for b in batches] == [5, 9]  # the caption sample was read, then passed over


@pytest.mark.parametrize("buffer_size", [1, 3, 8])
def test_shuffle_buffer_yields_each_sample_once(buffer_size, tiny_catalog):
    from slotmim.loader import TwoViewStream

    cfg = load_preset("cpu-smoke")
    cfg.train.shuffle_buffer = buffer_size
    stream = TwoViewStream([], cfg, steps_per_epoch=1, batch_size=1, rank=0, world_size=1, plan=StreamPlan(0))
    out = list(stream._shuffled(iter(range(20)), random.Random(0)))
    # the buffer's last `buffer_size` samples stay in it when a finite stream ends (the real one is infinite)
    assert len(out) == 20 - buffer_size and len(set(out)) == len(out)
    if buffer_size == 1:
        assert out == list(range(19))  # a one-sample buffer keeps the order
