"""Conceptual 12M as img2dataset writes it with `--output_format webdataset`: `cc12m/NNNNN.tar` holding
`<key>.jpg`, `<key>.txt` (caption) and `<key>.json` per downloaded sample, and `cc12m/NNNNN.parquet`
with one row per URL of the shard (`key`, `url`, `caption`, `status`, `error_message`, ...). Only rows
with status "success" are images; the others (failed_to_download, failed_to_resize) are skipped.

Nothing is downloaded again: enumeration reads each shard's parquet and the tar headers (a 512-byte
read per member, no image bytes), and `load` reads each image's bytes at its offset in the tar. The
caption and url are kept in `Record.meta`. A tar without its parquet is an unfinished img2dataset shard
(img2dataset writes the parquet last) and is skipped; build.json lists such shards.

The member index (image member name -> data offset, size) of each tar is cached when the reader is given
an `index_dir` (a build gives it `<out>/.source-index/cc12m-<data root digest>/`, next to the catalogs):
one `<tar name>.parquet` per tar, valid while the tar's (size, mtime_ns) are those it records. A tar that
changed, or is new, is indexed again from its headers, and only it. At full CC12M scale (~1,250 tars,
~30M members) reading the headers is minutes per plan; the cached index is seconds.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from pathlib import Path

from slotmim_core.atomic import atomic_path

from .base import LayoutError, Payload, Record, Reject, Source, register

MEMBER_EXTS = (".jpg", ".jpeg", ".png", ".webp")
INDEX_VERSION = "1"  # bump when what an index file holds changes: older files are then rebuilt

log = logging.getLogger(__name__)


def image_members(path: Path) -> dict[str, tuple[str, int, int]]:
    """key (member name without extension) -> (member name, data offset, size) of the image members."""
    members = {}
    for name, offset, size in tar_members(path):
        stem, dot, ext = name.rpartition(".")
        if dot and f".{ext.lower()}" in MEMBER_EXTS:
            members[stem] = (name, offset, size)
    return members


def cached_image_members(tar: Path, index_dir: Path | None, stats: dict | None = None
                         ) -> dict[str, tuple[str, int, int]]:
    """`image_members(tar)`, from `index_dir/<tar name>.parquet` when that file was written for a tar of
    the same (size, mtime_ns); otherwise read from the headers and (with an index_dir) stored there."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    stats = stats if stats is not None else {}
    if index_dir is None:
        stats["indexed"] = stats.get("indexed", 0) + 1
        return image_members(tar)
    st = tar.stat()
    stamp = {b"version": INDEX_VERSION.encode(), b"tar_size": str(st.st_size).encode(),
             b"tar_mtime_ns": str(st.st_mtime_ns).encode()}
    path = Path(index_dir) / f"{tar.name}.parquet"
    try:
        meta = pq.read_schema(path).metadata or {}
        if all(meta.get(k) == v for k, v in stamp.items()):
            cols = pq.read_table(path).to_pydict()
            stats["cached"] = stats.get("cached", 0) + 1
            return {n.rpartition(".")[0]: (n, o, z) for n, o, z in zip(cols["name"], cols["offset"], cols["size"])}
    except FileNotFoundError:
        pass
    except (OSError, KeyError, ValueError, pa.ArrowException) as exc:
        log.warning("cc12m: index %s unreadable (%s); indexing %s again", path, str(exc).splitlines()[0], tar.name)
    members = image_members(tar)
    stats["indexed"] = stats.get("indexed", 0) + 1
    rows = sorted(members.values(), key=lambda m: m[1])
    table = pa.table({"name": pa.array([m[0] for m in rows], pa.string()),
                      "offset": pa.array([m[1] for m in rows], pa.int64()),
                      "size": pa.array([m[2] for m in rows], pa.int64())}).replace_schema_metadata(stamp)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path, fsync=False) as tmp:
            pq.write_table(table, tmp)
    except OSError as exc:  # a read-only output folder only makes the next plan slower
        log.warning("cc12m: cannot write the tar index %s (%s)", path, exc.strerror or exc)
    return members


def tar_members(path: Path) -> Iterator[tuple[str, int, int]]:
    """(name, data offset, size) of every regular file in an uncompressed tar, reading only headers.
    Handles ustar prefixes, GNU long names and pax path/size records; stops at a truncated member."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        end = f.tell()
        pos = 0
        long_name: str | None = None
        pax: dict[str, str] = {}
        while pos + 512 <= end:
            f.seek(pos)
            header = f.read(512)
            if header == b"\0" * 512:
                break
            name = header[:100].split(b"\0", 1)[0].decode("utf-8", "replace")
            if header[257:262] == b"ustar":
                prefix = header[345:500].split(b"\0", 1)[0].decode("utf-8", "replace")
                if prefix:
                    name = f"{prefix}/{name}"
            raw_size = header[124:136]
            if raw_size[0] & 0x80:  # GNU base-256
                size = int.from_bytes(raw_size[1:], "big")
            else:
                size = int(raw_size.split(b"\0", 1)[0].strip() or b"0", 8)
            kind = header[156:157]
            data = pos + 512
            if kind in (b"x", b"g", b"L"):
                f.seek(data)
                body = f.read(size)
                if kind == b"L":
                    long_name = body.split(b"\0", 1)[0].decode("utf-8", "replace")
                elif kind == b"x":
                    pax = _pax_records(body)
            else:
                if "size" in pax:
                    size = int(pax["size"])
                name = pax.get("path") or long_name or name
                long_name, pax = None, {}
                if kind in (b"0", b"\0", b"7"):
                    if data + size > end:
                        break
                    yield name, data, size
            pos = data + (size + 511) // 512 * 512


def _pax_records(body: bytes) -> dict[str, str]:
    out, i = {}, 0
    while i < len(body):
        sp = body.find(b" ", i)
        if sp < 0:
            break
        length = int(body[i:sp])
        key, _, value = body[sp + 1:i + length - 1].partition(b"=")
        out[key.decode()] = value.decode("utf-8", "replace")
        i += length
    return out


@register
class CC12M(Source):
    name = "cc12m"
    dirname = "cc12m"
    splits = ("train",)
    default_splits = ("train",)
    layout = "cc12m/NNNNN.tar (<key>.jpg/.txt/.json) + cc12m/NNNNN.parquet per shard (img2dataset webdataset output)"
    kind = "Web"
    payload_kind = "bytes"  # load() yields the member bytes: dedup and the leakage check hash them

    def check(self, root: Path, splits: Iterable[str]) -> None:
        super().check(root, splits)
        tars = sorted(root.glob("*.tar"))
        parquets = sorted(root.glob("*.parquet"))
        if not tars:
            raise LayoutError(f"source 'cc12m': no img2dataset shards (*.tar) in {root}; download with "
                              "img2dataset --output_format webdataset --output_folder <data-root>/cc12m")
        if not parquets:
            raise LayoutError(f"source 'cc12m': no per-shard *.parquet next to the {len(tars)} tars in {root}; "
                              "they hold each sample's status, caption and url (img2dataset writes NNNNN.parquet "
                              "when a shard completes)")
        for pq_path in parquets:
            if not pq_path.with_suffix(".tar").is_file():
                raise LayoutError(f"source 'cc12m': {pq_path.with_suffix('.tar')} is missing (its table "
                                  f"{pq_path.name} exists); copy the tar back or delete the table")

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        import pyarrow.parquet as pq

        self.details = {"shards": 0, "incomplete_shards": [], "failed_downloads": 0}
        index_stats: dict[str, int] = {"cached": 0, "indexed": 0}
        index_dir = self.index_dir
        for tar in sorted(root.glob("*.tar")):
            table_path = tar.with_suffix(".parquet")
            if not table_path.is_file():
                self.details["incomplete_shards"].append(tar.name)
                continue
            try:
                names = set(pq.read_schema(table_path).names)
                cols = [c for c in ("key", "status", "url", "caption") if c in names]
                if "key" not in names or "status" not in names:
                    raise ValueError("no key/status columns")
                table = pq.read_table(table_path, columns=cols).to_pydict()
            except Exception as exc:
                raise LayoutError(f"source 'cc12m': {table_path} is not an img2dataset shard table "
                                  f"({str(exc).splitlines()[0]})") from None
            members = cached_image_members(tar, index_dir, index_stats)
            self.details["shards"] += 1
            self.details["tar_index"] = dict(index_stats)  # {"cached": tars read from the index, "indexed": ...}
            source_path = f"{self.dirname}/{tar.name}"
            n = len(table["key"])
            urls = table.get("url") or [None] * n
            captions = table.get("caption") or [None] * n
            rows = sorted(zip(table["key"], table["status"], urls, captions), key=lambda r: str(r[0]))
            for key, status, url, caption in rows:
                if status != "success":
                    self.details["failed_downloads"] += 1
                    continue
                key = str(key)
                member = members.get(key)
                meta = {"caption": caption, "url": url}
                if member is not None:
                    meta.update(member=member[0], member_offset=member[1], member_size=member[2])
                yield Record(id=f"cc12m/{key}", source="cc12m", source_split="train",
                             source_path=source_path, meta=meta)

    def load(self, root: Path, records: list[Record]) -> Iterator[tuple[Record, Payload]]:
        data_root = root.parent
        by_tar: dict[str, list[Record]] = {}
        for rec in records:
            by_tar.setdefault(rec.source_path, []).append(rec)
        for source_path in sorted(by_tar):
            recs = sorted(by_tar[source_path], key=lambda r: ((r.meta or {}).get("member_offset") or -1, r.id))
            try:
                f = open(data_root / source_path, "rb")
            except OSError as exc:
                for rec in recs:
                    yield rec, Reject("missing file", f"{data_root / source_path}: {exc.strerror or exc}")
                continue
            with f:
                for rec in recs:
                    meta = rec.meta or {}
                    offset, size = meta.get("member_offset"), meta.get("member_size")
                    if offset is None:
                        yield rec, Reject("missing tar member", f"{source_path}: no image member for key "
                                          f"{rec.id.split('/', 1)[1]} (status success in the parquet)")
                        continue
                    f.seek(offset)
                    data = f.read(size)
                    if len(data) != size:
                        yield rec, Reject("truncated tar", f"{source_path}: member {meta.get('member')} ends early")
                    else:
                        yield rec, data
