"""Ego4D: frames taken at 0.2 fps (one every 5 s) from `ego4d/{v1,v2}/full_scale/<video_uid>.mp4`,
with durations from the Ego4D metadata file `ego4d/ego4d.json` (as the Ego4D CLI downloads it).

Candidates are planned from metadata alone: (video_uid, t) for t = 0, 5, 10, ... s below the video's
duration, id `ego4d/<video_uid>/<t in ms>`. Sampling ranks these ids like any other source, so only the
chosen frames are ever decoded. This package: the reader (here), the frame table (`frames.py`, from
FFmpeg's index plus the `ctts` box, `mp4.py`) and the seek/decode state machine (`decode.py`; the frame
taken for t is the first frame whose presentation time is >= t). A video on disk but missing from the
metadata (or listed with no usable duration, or one over MAX_DURATION_S, a day) is probed with PyAV,
which reads its header only. Ego4D
is ~3,670 h of mostly 30 fps video, so the full candidate set is ~2.6M frames.

ego4d.json (Ego4D v1/v2 schema, the fields read here):
    {"videos": [{"video_uid": "...", "duration_sec": 480.03,
                 "video_metadata": {"fps": 30.0, "num_frames": 14401, "mp4_duration_sec": 480.03, ...}}, ...]}
The file may also sit in the version folder (`ego4d/v1/ego4d.json`); with both versions present a
video is read from v2 when it is in both.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterable, Iterator
from fractions import Fraction
from pathlib import Path

from slotmim_core.errors import path_kind
from slotmim_core.extras import require

from ...records import LayoutError, Payload, Record, Reject
from ..base import Source, register
from .decode import ExtractStats, extract_frames, probe

VERSIONS = ("v2", "v1")  # preference order when a video is in both
METADATA_NAMES = ("ego4d.json", "v2/ego4d.json", "v1/ego4d.json")
VIDEO_EXTS = (".mp4",)
DEFAULT_INTERVAL_S = 5  # paper Table 1 caption: "Ego4D frames are extracted at 0.2 fps"
# The longest duration believed, from ego4d.json or a file's header: a day of video (Ego4D's videos are
# minutes to a few hours). A metadata duration beyond it is not trusted (the file is probed instead); a
# probed one is cut to it. Without the bound, `duration_sec: 1e7` for a 22 s video plans 2M candidates.
MAX_DURATION_S = 24 * 3600


def _duration_of(entry: dict) -> float | None:
    """Seconds of video from one metadata entry, or None when it gives no usable number."""
    meta = entry.get("video_metadata") or {}
    for value in (entry.get("duration_sec"), meta.get("mp4_duration_sec"), meta.get("video_duration_sec")):
        if _plausible(value):
            return float(value)
    num_frames, fps = meta.get("num_frames"), meta.get("fps")
    if _plausible(num_frames) and _plausible(fps) and _plausible(num_frames / fps):
        return float(num_frames) / float(fps)
    return None


def _plausible(value: object) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            and 0 < value <= MAX_DURATION_S)


def candidate_times_ms(duration_s: float | None, interval_ms: int) -> range:
    """t = 0, interval, 2 interval, ... strictly below the duration; just t = 0 when it is unknown or
    shorter than one interval (a video shorter than 5 s yields its first frame)."""
    if duration_s is None or duration_s <= 0:
        return range(0, 1)
    # t < duration  <=>  t_ms < duration_s * 1000 (rounded to microseconds first, so that float noise
    # such as 40.000000000004 s does not add a candidate at t = 40 s).
    limit = math.ceil(round(duration_s * 1000, 3))
    return range(0, max(limit, 1), interval_ms)


def target_of(record: Record) -> Fraction:
    """The target time t of a candidate, from its id (exact: the id holds integer milliseconds)."""
    return Fraction(int(record.id.rsplit("/", 1)[1]), 1000)


@register
class Ego4D(Source):
    name = "ego4d"
    dirname = "ego4d"
    splits = ("full_scale",)
    default_splits = ("full_scale",)
    layout = "ego4d/ego4d.json (Ego4D metadata) and ego4d/{v1,v2}/full_scale/<video_uid>.mp4"
    kind = "Ego"
    known_options = ("frame_interval_s", "group_by_video")
    extract_stats = None  # decode.ExtractStats of this reader's load() calls, summed (benchmarks read it)

    # ---------------------------------------------------------------------------------- options

    @property
    def interval_ms(self) -> int:
        self.check_options()
        value = self.options.get("frame_interval_s", DEFAULT_INTERVAL_S)
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0
        ms = round(value * 1000) if ok else 0
        if not ok or ms <= 0 or abs(ms - value * 1000) > 1e-6:
            raise LayoutError(f"source 'ego4d': frame_interval_s = {value!r}; expected a positive number of "
                              "seconds with at most millisecond precision (5 = the paper's 0.2 fps)")
        return ms

    @property
    def group_by_video(self) -> bool:
        value = self.options.get("group_by_video", True)
        if not isinstance(value, bool):
            raise LayoutError(f"source 'ego4d': group_by_video = {value!r}; expected true (shards hold runs of "
                              "whole videos: each video opened about once per build) or false (rank order)")
        return value

    def locality(self, record: Record) -> tuple | None:
        """Where the record sits in the shard layout (see `Source.locality`): by video, then time, so
        that the shards of a build open each video about once and a video cut by a shard boundary
        continues in the next shard where the previous one stopped. None with `group_by_video = false`:
        rank order, every shard a uniform sample (each video opened in about every shard)."""
        if not self.group_by_video:
            return None
        return record.source_path, int(record.id.rsplit("/", 1)[1])

    # ----------------------------------------------------------------------------------- layout

    def video_dirs(self, root: Path) -> list[tuple[str, Path]]:
        return [(v, root / v / "full_scale") for v in VERSIONS if (root / v / "full_scale").is_dir()]

    def metadata_path(self, root: Path) -> Path | None:
        for name in METADATA_NAMES:
            kind = path_kind(root / name)
            if kind is None:
                return root / name
            if kind != "does not exist":  # a FIFO would block the read, a /dev/zero link never end it
                raise LayoutError(f"source 'ego4d': metadata file {root / name} {kind}; put the ego4d.json of your "
                                  "Ego4D download there")
        return None

    def check(self, root: Path, splits: Iterable[str]) -> None:
        require("av", "Ego4D")  # one line naming the video extra, before anything is written
        super().check(root, splits)
        self.interval_ms  # noqa: B018  (validates the options)
        self.group_by_video  # noqa: B018
        if not self.video_dirs(root):
            raise LayoutError(f"source 'ego4d': neither {root / 'v1' / 'full_scale'} nor {root / 'v2' / 'full_scale'} "
                              f"exists; expected {self.layout} (the Ego4D CLI's `--datasets full_scale` download)")
        if not any(os.path.splitext(e.name)[1].lower() in VIDEO_EXTS for _, folder in self.video_dirs(root)
                   for e in os.scandir(folder)):
            raise LayoutError(f"source 'ego4d': no <video_uid>.mp4 in "
                              f"{' or '.join(str(d) for _, d in self.video_dirs(root))}; expected {self.layout}")
        if self.metadata_path(root) is None:
            raise LayoutError(f"source 'ego4d': {root / 'ego4d.json'} is missing (the Ego4D metadata: video "
                              f"uids and durations); put the ego4d.json of your Ego4D download there")
        self.durations(root)  # parse errors surface here, before the build starts

    def durations(self, root: Path) -> dict[str, float | None]:
        """video_uid -> duration in seconds (None: listed without a usable one), read once per reader;
        only this is kept of the (large) metadata file."""
        cached = getattr(self, "_durations", None)
        if cached is not None:
            return cached
        path = self.metadata_path(root)
        if path is None:
            raise LayoutError(f"source 'ego4d': {root / 'ego4d.json'} is missing; expected {self.layout}")
        try:
            with open(path, "rb") as f:
                data = json.load(f)
        except (OSError, ValueError) as exc:
            raise LayoutError(f"source 'ego4d': {path} cannot be read as JSON ({str(exc)[:120]}); "
                              "re-download the Ego4D metadata") from None
        videos = data.get("videos") if isinstance(data, dict) else None
        if not isinstance(videos, list):
            raise LayoutError(f"source 'ego4d': {path} has no \"videos\" list; expected the Ego4D metadata "
                              "file (ego4d.json, with videos[].video_uid and videos[].duration_sec)")
        out: dict[str, float | None] = {}
        for entry in videos:
            if isinstance(entry, dict) and isinstance(entry.get("video_uid"), str) and entry["video_uid"] not in out:
                out[entry["video_uid"]] = _duration_of(entry)
        del data, videos
        self._durations = out
        return out

    def video_files(self, root: Path) -> dict[str, tuple[str, str]]:
        """video_uid -> (version, file name), v2 winning over v1."""
        found: dict[str, tuple[str, str]] = {}
        for version, folder in self.video_dirs(root):
            for entry in os.scandir(folder):
                stem, ext = os.path.splitext(entry.name)
                if ext.lower() in VIDEO_EXTS and entry.is_file():
                    found.setdefault(stem, (version, entry.name))
        return found

    # ---------------------------------------------------------------------------------- records

    def records(self, root: Path, splits: Iterable[str]) -> Iterator[Record]:
        interval_ms = self.interval_ms
        durations = self.durations(root)
        for uid, (version, fname) in sorted(self.video_files(root).items()):
            source_path = f"{self.dirname}/{version}/full_scale/{fname}"
            duration = durations.get(uid)
            if duration is None:
                info = probe(root / version / "full_scale" / fname)
                # An unreadable file keeps one candidate (t = 0), so a build that samples it records
                # why it could not be used instead of silently skipping it.
                duration = None if isinstance(info, Reject) else info.duration_s  # finite: int ticks x Fraction
                if duration is not None:
                    duration = min(duration, MAX_DURATION_S)
            for t_ms in candidate_times_ms(duration, interval_ms):
                yield Record(id=f"ego4d/{uid}/{t_ms}", source=self.name, source_split="full_scale",
                             source_path=source_path, video_uid=uid)

    # ------------------------------------------------------------------------------------- load

    def load(self, root: Path, records: list[Record]) -> Iterator[tuple[Record, Payload]]:
        """Per video (in order of first appearance), its chosen frames in time order: one open and
        one pass over the video per shard."""
        if self.extract_stats is None:
            self.extract_stats = ExtractStats()
        data_root = root.parent
        by_video: dict[str, list[Record]] = {}
        for rec in records:
            by_video.setdefault(rec.source_path, []).append(rec)
        for source_path, recs in by_video.items():
            wanted = {target_of(r): r for r in recs}
            for taken in extract_frames(data_root / source_path, list(wanted), stats=self.extract_stats):
                rec = wanted[taken.target_s]
                if taken.reject is not None:
                    yield rec, taken.reject
                    continue
                meta = {"target_time_s": float(taken.target_s), "pts": taken.pts,
                        "time_base": str(taken.time_base)}
                if taken.rotation:
                    meta["rotation_applied"] = taken.rotation
                # Same id (it names the candidate), exact values of the frame actually taken.
                yield dataclasses.replace(rec, frame_time_s=taken.frame_time_s, frame_index=taken.frame_index,
                                          meta=meta), taken.image
