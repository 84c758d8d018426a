"""Contracts checked by value, in-process and fast: sampling ranks, shard offsets and headers, the catalog
merge's flush, the resume rules, the MP4 box reader's 64-bit and size-0 boxes and signed offsets, the
loader's deal of shards to (rank, worker) streams, the collectives and Sinkhorn-Knopp's reductions over two
gloo processes.
scripts/mutate.py's mutants are aimed at these (and at the slower end-to-end tests)."""

from __future__ import annotations

import hashlib
import json
import struct
import tarfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from builders import sampling, schemas, shard_task, shards
from builders.records import Record
from builders.runner import Progress


def _rec(i: int | str, source: str = "demo") -> Record:
    rid = f"{source}/{i}"
    return Record(id=rid, source=source, source_split="train", source_path=f"{source}/{i}.jpg")


# ------------------------------------------------------------------------------------------- sampling

def _independent_rank(seed: int, rid: str) -> int:
    """The documented rule, written out again: the first 8 bytes of BLAKE2b keyed by the seed, big-endian."""
    digest = hashlib.blake2b(rid.encode(), digest_size=8, key=str(seed).encode()).digest()
    return sum(b << (8 * (7 - k)) for k, b in enumerate(digest))


def test_select_is_the_n_lowest_blake2b_ranks():
    records = [_rec(i) for i in range(300)]
    seed = 7
    expected = sorted(records, key=lambda r: (_independent_rank(seed, r.id), r.id))
    assert sampling.rank_of(seed, "demo/5") == _independent_rank(seed, "demo/5")
    listed = []
    head, offered = sampling.select(iter(records), seed, 40, on_listed=listed.append)
    assert offered == 300 and sum(listed) == 300
    assert [r.id for r in head.records] == [r.id for r in expected[:40]]
    assert head.ranks.tolist() == [_independent_rank(seed, r.id) for r in expected[:40]]
    every, offered = sampling.select(iter(records), seed, None)
    assert offered == 300 and [r.id for r in every.records] == [r.id for r in expected]
    other, _ = sampling.select(iter(records), 8, 40)
    assert [r.id for r in other.records] != [r.id for r in head.records]  # the seed matters


def test_equal_ranks_are_ordered_by_id_and_a_repeated_id_is_refused():
    a, b, c = _rec("b"), _rec("a"), _rec("c")
    ranked = sampling.order_by_rank(np.array([5, 5, 3], dtype=np.uint64), [a, b, c])
    assert [r.id for r in ranked.records] == ["demo/c", "demo/a", "demo/b"]
    twin = Record(id="demo/a", source="demo", source_split="train", source_path="other/a.jpg")
    with pytest.raises(sampling.DuplicateId, match="two files have the id 'demo/a'"):
        sampling.order_by_rank(np.array([5, 5], dtype=np.uint64), [b, twin])


# --------------------------------------------------------------------------------------------- shards

def test_shard_offsets_point_at_the_image_bytes_and_headers_are_fixed(tmp_path):
    payloads = [(f"{i:09d}", bytes([i]) * (100 + 37 * i), json.dumps({"i": i}).encode()) for i in range(5)]

    def write(path):
        w = shards.ShardWriter(path)
        offsets = [w.add(*p) for p in payloads]
        assert w.count == 5
        return offsets, w.finish()

    offsets, (size, digest) = write(tmp_path / "a.tar")
    data = (tmp_path / "a.tar").read_bytes()
    assert size == len(data) and digest == hashlib.sha256(data).hexdigest()
    for offset, (_, image, _) in zip(offsets, payloads):
        assert data[offset:offset + len(image)] == image
    with tarfile.open(tmp_path / "a.tar") as tar:
        members = tar.getmembers()
    assert [m.name for m in members] == [f"{k}.{ext}" for k, _, _ in payloads for ext in ("jpg", "json")]
    assert {(m.mtime, m.mode, m.uname, m.gname) for m in members} == {(shards.MTIME, 0o644, "", "")}
    assert write(tmp_path / "b.tar")[1] == (size, digest)  # byte-identical
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.tar", "b.tar"]  # no temporary left


def test_abort_removes_the_temporary_file(tmp_path):
    w = shards.ShardWriter(tmp_path / "x.tar")
    w.add("000000000", b"abc", b"{}")
    assert w.tmp.exists()
    w.abort()
    assert list(tmp_path.iterdir()) == []


class _FailingSource:
    """A reader whose third payload raises (a decoder bug, a vanished disk)."""

    dirname = "demo"

    def load(self, root, records):
        from PIL import Image
        for n, rec in enumerate(records):
            if n == 2:
                raise RuntimeError("disk went away")
            yield rec, Image.new("RGB", (8, 8), (n * 40, 0, 0))


def test_a_worker_exception_aborts_its_shard_and_removes_the_temporary(tmp_path):
    (tmp_path / "shards").mkdir()
    (tmp_path / "parts").mkdir()
    task = shard_task.ShardTask(index=0, name=shard_task.shard_name(0), first_key=0,
                                records=[_rec(i) for i in range(4)], readers={"demo": _FailingSource()},
                                data_root=str(tmp_path), max_side=0, quality=90, decode_check=False,
                                shard_dir=str(tmp_path / "shards"), parts_dir=str(tmp_path / "parts"))
    with pytest.raises(RuntimeError, match="disk went away"):
        shard_task.run_shard(task, Progress())
    assert list((tmp_path / "shards").iterdir()) == [] and list((tmp_path / "parts").iterdir()) == []


# -------------------------------------------------------------------------------------- image stage

def test_target_size_rounds_to_nearest_and_never_upscales():
    from builders.images import target_size

    assert target_size(1003, 600, 512) == (856, 512)  # 855.89 rounds up
    assert target_size(600, 1003, 512) == (512, 856)
    assert target_size(1000, 600, 512) == (853, 512)  # 853.33 rounds down
    assert target_size(400, 300, 512) == (400, 300) and target_size(4000, 3000, 0) == (4000, 3000)


def test_mode_conversions_before_encoding_are_exact():
    """`_to_rgb` (before any JPEG loss): 16-bit / 257, rounded; palette transparency composited on white."""
    from PIL import Image

    from builders.images import _to_rgb

    values = np.array([[0, 128, 257, 32767], [32896, 40000, 65280, 65535]], dtype=np.uint16)
    img16 = Image.fromarray(values)
    assert img16.mode == "I;16"
    got = np.asarray(_to_rgb(img16))
    assert got.shape == (2, 4, 3) and (got == got[..., :1]).all()
    assert got[..., 0].tolist() == np.floor(values / 257.0 + 0.5).astype(int).tolist()
    palette = Image.new("P", (2, 1))
    palette.putpalette([10, 20, 30, 200, 100, 50] + [0] * 762)
    palette.putdata([0, 1])
    palette.info["transparency"] = 0
    assert np.asarray(_to_rgb(palette)).tolist() == [[[255, 255, 255], [200, 100, 50]]]
    palette.info.pop("transparency")
    assert np.asarray(_to_rgb(palette)).tolist() == [[[10, 20, 30], [200, 100, 50]]]


# ------------------------------------------------------------------------------------- catalog merge

def _catalog_part(path: Path, first: int, n: int) -> None:
    rows = [{"id": f"demo/{first + i}", "source": "demo", "source_split": "train",
             "source_path": f"demo/{first + i}.jpg", "shard": "000000.tar", "key": f"{first + i:09d}",
             "offset": 512 * (first + i), "size": 100} for i in range(n)]
    schemas.write_table(schemas.table(rows, schemas.CATALOG), schemas.CATALOG, path)


@pytest.mark.parametrize("flush_at", [4, 7, 1000])
def test_merge_flushes_every_row_group_and_keeps_order_and_count(tmp_path, monkeypatch, flush_at):
    monkeypatch.setattr(schemas, "ROW_GROUP", flush_at)  # the flush's threshold (131,072 rows in a build)
    sizes = [3, 1, 5, 2, 4, 3]
    parts, first = [], 0
    for n, size in enumerate(sizes):
        parts.append(tmp_path / f"{n}.parquet")
        _catalog_part(parts[-1], first, size)
        first += size
    out = tmp_path / "catalog.parquet"
    assert schemas.merge(parts, schemas.CATALOG, out) == sum(sizes)
    ids = pq.read_table(out, columns=["id"]).column("id").to_pylist()
    assert ids == [f"demo/{i}" for i in range(sum(sizes))]


def test_merge_across_the_real_flush_threshold(tmp_path):
    """Two parts of 70,000 rows: the first flush happens after the second part (140,000 >= 131,072)."""
    n = 70_000
    for k in range(2):
        ids = pa.array([f"demo/{k * n + i}" for i in range(n)])
        cols = {f.name: pa.nulls(n, f.type) for f in schemas.CATALOG}
        cols.update(id=ids, source=pa.array(["demo"] * n), source_split=pa.array(["train"] * n),
                    source_path=ids, shard=pa.array(["000000.tar"] * n), key=ids,
                    offset=pa.array(np.arange(n, dtype=np.int64)), size=pa.array(np.full(n, 100, dtype=np.int64)))
        table = pa.table({f.name: cols[f.name].cast(f.type) for f in schemas.CATALOG}, schema=schemas.CATALOG)
        pq.write_table(table, tmp_path / f"{k}.parquet")
    out = tmp_path / "catalog.parquet"
    assert schemas.merge([tmp_path / "0.parquet", tmp_path / "1.parquet"], schemas.CATALOG, out) == 2 * n
    meta = pq.read_metadata(out)
    assert meta.num_rows == 2 * n
    ids = pq.read_table(out, columns=["id"]).column("id")
    assert [ids[i].as_py() for i in (0, n, 2 * n - 1)] == ["demo/0", f"demo/{n}", f"demo/{2 * n - 1}"]


# --------------------------------------------------------------------------------------------- resume

def _finished_shard(tmp_path: Path) -> tuple[Path, Path, shard_task.ShardResult]:
    shard_dir, parts_dir = tmp_path / "shards", tmp_path / "parts"
    shard_dir.mkdir(exist_ok=True)
    parts_dir.mkdir(exist_ok=True)
    w = shards.ShardWriter(shard_dir / shard_task.shard_name(3))
    w.add("000000000", b"x" * 1000, b"{}")
    size, digest = w.finish()
    result = shard_task.ShardResult(3, shard_task.shard_name(3), 1, size, digest, {}, 0, inputs="abc")
    schemas.write_table([], schemas.REJECTS, shard_task.part_path(parts_dir, 3, "rejects"))
    _catalog_part(shard_task.part_path(parts_dir, 3), 0, 1)
    table = pq.read_table(shard_task.part_path(parts_dir, 3))
    schemas.write_table(table, schemas.CATALOG, shard_task.part_path(parts_dir, 3),
                        metadata={"shard": json.dumps(result.meta())})
    return shard_dir, parts_dir, result


def test_resume_trusts_a_shard_only_when_part_rejects_inputs_and_tar_agree(tmp_path):
    shard_dir, parts_dir, result = _finished_shard(tmp_path)
    name = shard_task.shard_name(3)
    done = shard_task.completed_shard(parts_dir, shard_dir, 3, name, inputs="abc")
    assert done is not None and done.skipped and (done.count, done.bytes, done.sha256) == (1, result.bytes,
                                                                                           result.sha256)
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name, inputs="changed") is None
    tar = shard_dir / name
    with open(tar, "ab") as f:
        f.write(b"\0" * 512)  # wrong size
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name, inputs="abc") is None
    tar.unlink()  # missing tar
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name, inputs="abc") is None


def test_resume_redoes_a_shard_with_a_damaged_or_missing_part(tmp_path):
    shard_dir, parts_dir, _ = _finished_shard(tmp_path)
    name = shard_task.shard_name(3)
    shard_task.part_path(parts_dir, 3, "rejects").unlink()
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name) is None
    shard_dir, parts_dir, _ = _finished_shard(tmp_path)
    shard_task.part_path(parts_dir, 3).write_bytes(b"PAR1 not really parquet")
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name) is None
    shard_dir, parts_dir, _ = _finished_shard(tmp_path)
    _catalog_part(shard_task.part_path(parts_dir, 3), 0, 1)  # no shard metadata: an older version's part
    assert shard_task.completed_shard(parts_dir, shard_dir, 3, name) is None


# ------------------------------------------------------------------------------------------ MP4 boxes

CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts", b"dinf", b"udta"}


def _parse(buf: bytes, start: int = 0, end: int | None = None) -> list:
    end = len(buf) if end is None else end
    out, pos = [], start
    while pos + 8 <= end:
        size, kind = struct.unpack_from(">I4s", buf, pos)
        assert size >= 8, "the encoder's file uses plain 32-bit sizes"
        payload = (pos + 8, pos + size)
        out.append((kind, _parse(buf, *payload) if kind in CONTAINERS else bytes(buf[payload[0]:payload[1]])))
        pos += size
    return out


def _write(boxes: list, large: bool, zero_last: bool) -> bytes:
    """Boxes with 64-bit sizes (size 1 + largesize) or, for each container's last child, size 0."""
    out = b""
    for n, (kind, body) in enumerate(boxes):
        payload = _write(body, large, zero_last) if isinstance(body, list) else body
        if zero_last and n == len(boxes) - 1:
            out += struct.pack(">I4s", 0, kind) + payload
        elif large:
            out += struct.pack(">I4sQ", 1, kind, 16 + len(payload)) + payload
        else:
            out += struct.pack(">I4s", 8 + len(payload), kind) + payload
    return out


def _shift_ctts(boxes: list, by: int) -> list:
    """Version-1 ctts with every offset lowered by `by` (negative offsets, as FFmpeg reads them signed)."""
    out = []
    for kind, body in boxes:
        if isinstance(body, list):
            out.append((kind, _shift_ctts(body, by)))
        elif kind == b"ctts":
            (entries,) = struct.unpack_from(">I", body, 4)
            runs = np.frombuffer(body, ">i4", entries * 2, 8).reshape(-1, 2).copy()
            runs[:, 1] -= by
            out.append((kind, b"\x01\0\0\0" + struct.pack(">I", entries) + runs.astype(">i4").tobytes()))
        else:
            out.append((kind, body))
    return out


@pytest.fixture(scope="module")
def bframe_video(tmp_path_factory) -> Path:
    pytest.importorskip("av")
    from synthetic_video import VideoSpec, write_video

    path = tmp_path_factory.mktemp("mp4") / "b.mp4"
    write_video(path, VideoSpec("b", num_frames=40, gop=10, bframes=2, width=64, height=48))
    return path


def test_mp4_64bit_and_size0_boxes_and_signed_offsets(bframe_video, tmp_path):
    import av

    from builders.sources.ego4d.mp4 import NotPlainMP4, composition_offsets
    with av.open(str(bframe_video)) as c:
        track = c.streams.video[0].id
    reference = composition_offsets(bframe_video, track)
    assert len(reference) == 40 and len(set(reference.tolist())) > 1  # B-frames: offsets vary
    boxes = _parse(bframe_video.read_bytes())
    moov = [b for b in boxes if b[0] == b"moov"]
    others = [b for b in boxes if b[0] not in (b"moov", b"mdat")]
    variants = {
        "64-bit sizes everywhere": _write(others + moov, large=True, zero_last=False),
        "size 0: moov last in the file, and every container's last child": _write(others + moov, False, True),
    }
    for what, data in variants.items():
        (tmp_path / "v.mp4").write_bytes(data)
        assert composition_offsets(tmp_path / "v.mp4", track).tolist() == reference.tolist(), what
    (tmp_path / "neg.mp4").write_bytes(_write(others + _shift_ctts(moov, 5000), large=False, zero_last=False))
    shifted = composition_offsets(tmp_path / "neg.mp4", track)
    assert shifted.tolist() == (reference - 5000).tolist() and shifted.min() < 0
    (tmp_path / "frag.mp4").write_bytes(_write(others + [(b"moof", b"\0" * 8)] + moov, large=False, zero_last=False))
    with pytest.raises(NotPlainMP4, match="no readable moov"):
        composition_offsets(tmp_path / "frag.mp4", track)
    with pytest.raises(NotPlainMP4, match="no track 99"):
        composition_offsets(bframe_video, 99)


# -------------------------------------------------------------------------------------------- loader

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


# ------------------------------------------------------------------------------------ collectives

def _collectives_worker(rank: int, world: int, init: str, out: str) -> None:
    import torch
    import torch.distributed as dist

    from slotmim import distributed

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        rows = torch.arange(3 * 2, dtype=torch.float32).reshape(3, 2) + 100 * rank
        flags = torch.tensor([rank == 0, True, False])
        result = {
            "gather": distributed.gather_fixed(rows).tolist(),
            "gather_bool": distributed.gather_fixed(flags).tolist(),
            "mean": distributed.all_reduce_mean(torch.tensor([float(rank + 1)])).item(),
            "max": distributed.all_reduce_max(torch.tensor([float(rank * 10 - 5)])).item(),
            "min": distributed.all_reduce_min(torch.tensor([float(rank * 10 - 5)])).item(),
            "world": distributed.world_size(), "rank": distributed.rank(),
        }
        Path(out, f"{rank}.json").write_text(json.dumps(result))
        _sinkhorn_on_rank(rank, out)
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def gloo_ranks(tmp_path_factory) -> Path:
    """Two gloo processes (one spawn for the module's tests): their collectives' and Sinkhorn's results."""
    import torch.multiprocessing as mp

    out = tmp_path_factory.mktemp("gloo")
    mp.spawn(_collectives_worker, args=(2, f"file://{out / 'rendezvous'}", str(out)), nprocs=2)
    return out


def test_collectives_gather_every_rank_in_rank_order(gloo_ranks):
    world, tmp_path = 2, gloo_ranks
    own = [[[float(2 * i + 100 * r), float(2 * i + 1 + 100 * r)] for i in range(3)] for r in range(world)]
    for rank in range(world):
        got = json.loads((tmp_path / f"{rank}.json").read_text())
        assert got["gather"] == own[0] + own[1]  # the union of the ranks' rows, rank 0 first
        assert got["gather_bool"] == [True, True, False, False, True, False]
        assert got["mean"] == 1.5 and got["max"] == 5.0 and got["min"] == -5.0
        assert (got["world"], got["rank"]) == (world, rank)


def test_collectives_are_identities_without_a_process_group():
    import torch

    from slotmim import distributed

    t = torch.tensor([1.0, 2.0])
    assert distributed.gather_fixed(t) is t and distributed.all_reduce_mean(t) is t
    assert (distributed.world_size(), distributed.rank()) == (1, 0)



def _sinkhorn_inputs(rank: int):
    """Rank r's [M, C] scores (rank 1's lean towards prototype 0, so the ranks' own balances differ) and weights."""
    import torch

    g = torch.Generator().manual_seed(10 + rank)
    scores = torch.rand(12, 5, generator=g) * 2 - 1
    if rank == 1:
        scores[:, 0] += 0.5
    weights = (torch.rand(12, generator=g) < 0.6).float()
    return scores, weights


def _sinkhorn_on_rank(rank: int, out: str) -> None:
    import torch

    from slotmim.methods.loss_slotmim import sinkhorn_knopp

    scores, weights = _sinkhorn_inputs(rank)
    torch.save({"plain": sinkhorn_knopp(scores, 0.1, 3), "weighted": sinkhorn_knopp(scores, 0.1, 3, weights)},
               Path(out, f"sk{rank}.pt"))


def test_sinkhorn_over_two_gloo_ranks_equals_one_process_on_both_ranks_rows(gloo_ranks):
    import torch

    from slotmim.methods.loss_slotmim import sinkhorn_knopp

    world = 2
    got = [torch.load(gloo_ranks / f"sk{r}.pt", weights_only=True) for r in range(world)]
    inputs = [_sinkhorn_inputs(r) for r in range(world)]
    scores, weights = torch.cat([s for s, _ in inputs]), torch.cat([w for _, w in inputs])
    for key, expected in (("plain", sinkhorn_knopp(scores, 0.1, 3)),
                          ("weighted", sinkhorn_knopp(scores, 0.1, 3, weights))):
        both = torch.cat([g[key] for g in got])
        assert torch.allclose(both, expected, rtol=1e-5, atol=1e-7), key
        # and not what each rank would get alone: the reductions did cross the ranks
        alone = torch.cat([sinkhorn_knopp(s, 0.1, 3, w if key == "weighted" else None) for s, w in inputs])
        assert not torch.allclose(both, alone, rtol=1e-3, atol=1e-5), key
