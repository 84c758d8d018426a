"""Synthetic H.264 videos whose frames carry their own frame index, and an Ego4D raw tree made of them.

Every frame shows a block barcode of its presentation index (16 data bits + 4 check bits, 4 x 5
blocks) and a red block in its top-left corner, over a moving texture. A test reads a stored frame
back, undoes the rotation the reader should have applied (the red block must be top-left) and decodes
the barcode: that proves the stored frame is exactly the frame the sampling rule asks for, not a
neighbour. Used by the tests and the benchmarks; needs only PyAV (libx264), not the ffmpeg CLI.

    ego4d/ego4d.json                     the Ego4D metadata schema: {"videos": [{"video_uid",
                                         "duration_sec", "video_metadata": {"fps", "num_frames", ...}}]}
    ego4d/v1/full_scale/<video_uid>.mp4
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

DATA_BITS = 16
CHECK_BITS = 4
GRID_ROWS, GRID_COLS = 3, 7  # 21 cells: the red marker, then 16 data bits and 4 check bits
CELLS = [(r, c) for r in range(GRID_ROWS) for c in range(GRID_COLS)]


def _bits(index: int) -> list[int]:
    data = [(index >> b) & 1 for b in range(DATA_BITS)]
    check = [(index >> (4 * k) & 0xF).bit_count() & 1 for k in range(CHECK_BITS)]  # parity per nibble
    return data + check


def _cell_size(width: int, height: int) -> int:
    return max(6, min(width, height) // 12)


def draw_barcode(img: np.ndarray, index: int) -> None:
    """Paint the marker and the 20 bits of `index` into the top-left area of an RGB uint8 image."""
    cell = _cell_size(img.shape[1], img.shape[0])
    img[: (GRID_ROWS + 1) * cell, : (GRID_COLS + 1) * cell] = 128  # quiet zone
    for (r, c), value in zip(CELLS, [None] + _bits(index)):
        y, x = r * cell, c * cell
        if value is None:
            img[y:y + cell, x:x + cell] = (255, 0, 0)
        else:
            img[y:y + cell, x:x + cell] = 255 if value else 0


def read_barcode(img: np.ndarray) -> int | None:
    """The index painted by draw_barcode, or None when the marker or the check bits do not match."""
    cell = _cell_size(img.shape[1], img.shape[0])

    def mean(r: int, c: int) -> np.ndarray:
        m = cell // 4
        return img[r * cell + m:(r + 1) * cell - m, c * cell + m:(c + 1) * cell - m].reshape(-1, 3).mean(0)

    red = mean(0, 0)
    if not (red[0] > 160 and red[1] < 100 and red[2] < 100):
        return None
    bits = []
    for r, c in CELLS[1:]:
        lum = mean(r, c).mean()
        if 70 < lum < 185:
            return None  # neither black nor white: not a barcode cell
        bits.append(int(lum >= 128))
    index = sum(b << i for i, b in enumerate(bits[:DATA_BITS]))
    return index if bits == _bits(index) else None


def frame_image(index: int, width: int, height: int, texture: np.ndarray | None = None) -> np.ndarray:
    """RGB frame `index`: a texture drifting 3 px per frame (motion for the encoder) plus the barcode."""
    if texture is None:
        yy, xx = np.mgrid[0:height, 0:width]
        img = np.stack([(xx * 255 // max(width - 1, 1) + 5 * index) % 256,
                        (yy * 255 // max(height - 1, 1)) % 256,
                        np.full_like(xx, (40 + 3 * index) % 256)], -1).astype(np.uint8)
    else:
        shift = (3 * index) % texture.shape[1]
        img = np.ascontiguousarray(np.roll(texture, shift, axis=1)[:height, :width])
    draw_barcode(img, index)
    return img


def make_texture(width: int, height: int, seed: int = 0) -> np.ndarray:
    """Smooth random texture (blurred noise): decodes at a cost close to camera footage."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (height // 8 + 2, width // 8 + 2, 3), dtype=np.uint8)
    big = np.repeat(np.repeat(small, 8, 0), 8, 1)[:height, :width].astype(np.int16)
    big = (big + np.roll(big, 4, 0) + np.roll(big, 4, 1) + np.roll(big, (4, 4), (0, 1))) // 4
    noise = rng.integers(-12, 13, big.shape, dtype=np.int16)
    return np.clip(big + noise, 0, 255).astype(np.uint8)


@dataclass
class VideoSpec:
    """One synthetic video. `frame_times_s` (presentation times) makes it variable-frame-rate; otherwise
    `num_frames` frames at `fps`."""

    video_uid: str
    num_frames: int = 300
    fps: int = 30
    gop: int = 30
    bframes: int = 0
    width: int = 160
    height: int = 120
    rotation: int = 0  # display-matrix rotation, counter-clockwise degrees (as PyAV reports it)
    frame_times_s: Sequence[float] | None = None
    truncate_at: float | None = None  # keep this fraction of the file's bytes (moov stays at the front)
    textured: bool = False
    crf: int = 18
    preset: str = "ultrafast"
    encoder_threads: int = 1
    in_metadata: bool = True  # listed in ego4d.json (else the reader must probe it)
    meta_duration_s: float | None = None  # duration_sec written to ego4d.json (default: the true one)
    extra: dict = field(default_factory=dict)

    @property
    def times(self) -> list[float]:
        if self.frame_times_s is not None:
            return list(self.frame_times_s)
        return [i / self.fps for i in range(self.num_frames)]

    @property
    def duration_s(self) -> float:
        t = self.times
        last = t[-1] - t[-2] if len(t) > 1 else 1 / self.fps
        return t[-1] + last


def write_video(path: Path, spec: VideoSpec) -> None:
    """Encode `spec` as an H.264 MP4 with PyAV (moov at the front, so a truncated file keeps its index)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    time_base = Fraction(1, 90000)
    container = av.open(str(path), "w", options={"movflags": "+faststart"})
    stream = container.add_stream("libx264", rate=spec.fps)
    stream.width, stream.height, stream.pix_fmt = spec.width, spec.height, "yuv420p"
    stream.codec_context.time_base = time_base
    stream.codec_context.gop_size = spec.gop
    stream.codec_context.options = {
        "bf": str(spec.bframes), "keyint_min": str(spec.gop), "sc_threshold": "0", "crf": str(spec.crf),
        "preset": spec.preset, "threads": str(spec.encoder_threads),
    }
    if spec.rotation:
        stream.set_display_rotation(spec.rotation)
    texture = make_texture(spec.width, spec.height + 8, seed=len(spec.video_uid)) if spec.textured else None
    for index, t in enumerate(spec.times):
        frame = av.VideoFrame.from_ndarray(frame_image(index, spec.width, spec.height, texture), format="rgb24")
        frame.pts = round(t / time_base)
        frame.time_base = time_base
        for packet in stream.encode(frame):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()
    if spec.truncate_at is not None:
        size = path.stat().st_size
        with open(path, "r+b") as f:
            f.truncate(int(size * spec.truncate_at))


def write_ego4d_tree(root: Path, specs: Sequence[VideoSpec], version: str = "v1",
                     extra_files: dict[str, bytes] | None = None) -> Path:
    """Write `root/ego4d/` with ego4d.json and `<version>/full_scale/<uid>.mp4`; returns the data root."""
    ego = Path(root) / "ego4d"
    videos = []
    for spec in specs:
        write_video(ego / version / "full_scale" / f"{spec.video_uid}.mp4", spec)
        if spec.in_metadata:
            duration = spec.meta_duration_s if spec.meta_duration_s is not None else spec.duration_s
            videos.append({
                "video_uid": spec.video_uid,
                "duration_sec": duration,
                "scenarios": ["Cooking"],
                "video_metadata": {
                    "video_uid": spec.video_uid, "fps": float(spec.fps), "num_frames": len(spec.times),
                    "video_codec": "h264", "display_resolution_width": spec.width,
                    "display_resolution_height": spec.height, "sample_resolution_width": spec.width,
                    "sample_resolution_height": spec.height, "mp4_duration_sec": duration,
                    "video_start_sec": 0.0, "video_duration_sec": duration,
                },
                "s3_path": f"s3://ego4d-consortium-sharing/public/{version}/full_scale/{spec.video_uid}.mp4",
                **spec.extra,
            })
    ego.mkdir(parents=True, exist_ok=True)
    (ego / "ego4d.json").write_text(json.dumps({"date": "2022-01-01", "version": version,
                                                "description": "synthetic", "videos": videos}, indent=1))
    for name, data in (extra_files or {}).items():
        target = ego / version / "full_scale" / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
    return Path(root)


def write_audio_only(path: Path, seconds: float = 12.0) -> None:
    """An MP4 with one AAC stream and no video stream (the reader must reject it whole)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    rate = 16000
    with av.open(str(path), "w") as container:
        stream = container.add_stream("aac", rate=rate)
        stream.layout = "mono"
        samples = np.sin(np.arange(int(seconds * rate)) * 2 * np.pi * 440 / rate).astype(np.float32)
        step = 1024
        for start in range(0, len(samples), step):
            chunk = samples[start:start + step][None, :]
            frame = av.AudioFrame.from_ndarray(chunk, format="flt", layout="mono")
            frame.sample_rate = rate
            frame.pts = start
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def corrupt_frame(path: Path, frame_index: int, seed: int = 0) -> None:
    """Overwrite the coded data of the frame with this presentation index (all but its first 8 bytes)
    with random bytes, in place. Packet positions come from PyAV's demuxer."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        packets = sorted(((p.pts, p.pos, p.size) for p in container.demux(stream) if p.size), key=lambda x: x[0])
    _, pos, size = packets[frame_index]
    rng = np.random.default_rng(seed)
    with open(path, "r+b") as f:
        f.seek(pos + 8)
        f.write(rng.integers(0, 256, size - 8, dtype=np.uint8).tobytes())
