"""Offscreen MuJoCo rendering shared by the robot suites: settings, GL set-up, upright frames, segmentation.

Rendering is headless: ``MUJOCO_GL`` defaults to ``egl`` (Mesa's llvmpipe on machines without a GPU);
``osmesa`` works too (then ``PYOPENGL_PLATFORM=osmesa``). :class:`Camera` renders one named camera of a
model with :class:`RenderSettings` and turns the frame upright from the camera's own pose (:func:`needs_flip`),
so RGB frames and segmentation masks of the same state line up pixel for pixel.
"""

from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from slotmim_core.robots.protocol import RobotError


@dataclass(frozen=True)
class RenderSettings:
    """How frames are rendered; demos record these and rollouts reuse them.

    ``width`` x ``height`` is the rendered size; ``resize`` > 0 then resizes the frame to ``resize`` x
    ``resize`` (aspect squashed, bilinear without antialiasing, as ``cv2.resize`` does by default): hu2023pre
    renders Meta-World at the environment's resolution (640 x 480 in v2) and resizes to 224 x 224.

    MuJoCo's defaults (shadows and reflections on, 4x multisampling of the offscreen buffer) cost about ten
    times more on a software rasteriser than this project's defaults (all off), for images that differ in
    faint shadows and slightly harder edges (benchmarks/bench_metaworld.py measures the ratio)."""

    width: int = 224
    height: int = 224
    shadows: bool = False
    reflections: bool = False
    multisamples: int = 0
    resize: int = 0

    @property
    def output_size(self) -> tuple[int, int]:
        """(width, height) of the frames handed out."""
        return (self.resize, self.resize) if self.resize else (self.width, self.height)

    @classmethod
    def mujoco_defaults(cls, width: int = 224, height: int = 224) -> "RenderSettings":
        return cls(width, height, shadows=True, reflections=True, multisamples=4)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RenderSettings":
        return cls(int(data.get("width", 224)), int(data.get("height", 224)), bool(data.get("shadows", False)),
                   bool(data.get("reflections", False)), int(data.get("multisamples", 0)),
                   int(data.get("resize", 0) or 0))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def ensure_offscreen_gl() -> None:
    """Headless default: MuJoCo reads MUJOCO_GL when it is first imported, so set it before that."""
    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")


def import_triton_first() -> None:
    """Mesa's llvmpipe and Triton each bring their own LLVM: once a software GL context has loaded Mesa's,
    importing Triton (which torch does lazily, e.g. when torchvision or timm is imported) segfaults. Imported
    first, both coexist, so a process that renders and later runs an encoder (a one-worker build, the
    robot-objectness masks, the tests) stays alive. Costs ~0.3 s once per rendering process."""
    if "triton" in sys.modules:
        return
    import importlib.util

    try:
        if importlib.util.find_spec("triton") is not None:
            import triton  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken triton install is torch's problem, not the renderer's
        pass


def needs_flip(model, data, camera: str) -> bool:
    """Whether a camera renders upside down: its image 'up' axis points downwards in the world.

    Meta-World 3.x defines the corner cameras that way (their frames come out rotated by 180 degrees);
    rotating by 180 degrees (img[::-1, ::-1]) makes them upright. A top-down camera (up axis horizontal) is
    left alone."""
    import mujoco
    mujoco.mj_forward(model, data)
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    up_in_world = data.cam_xmat[cam].reshape(3, 3)[:, 1]  # camera frame: x right, y up, -z forward
    return bool(up_in_world[2] < -1e-6)


def resize_bilinear(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """H x W (x C) uint8 -> height x width, bilinear on half-pixel centres, no antialiasing (the sampling of
    ``cv2.resize(..., interpolation=INTER_LINEAR)``; cv2's fixed-point weights may differ by one grey level)."""
    if image.shape[:2] == (height, width):
        return image

    def axis(n_out: int, n_in: int):
        x = np.clip((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0, n_in - 1)
        lo = np.floor(x).astype(np.int64)
        return lo, np.minimum(lo + 1, n_in - 1), (x - lo).astype(np.float32)

    y0, y1, wy = axis(height, image.shape[0])
    x0, x1, wx = axis(width, image.shape[1])
    img = image.astype(np.float32)
    shape = (-1, 1) + (1,) * (image.ndim - 2)
    wx_ = wx.reshape((1, -1) + (1,) * (image.ndim - 2))
    top = img[y0][:, x0] * (1 - wx_) + img[y0][:, x1] * wx_
    bottom = img[y1][:, x0] * (1 - wx_) + img[y1][:, x1] * wx_
    out = top * (1 - wy.reshape(shape)) + bottom * wy.reshape(shape)
    return np.clip(np.floor(out + 0.5), 0, 255).astype(np.uint8)


def resize_nearest(labels: np.ndarray, width: int, height: int) -> np.ndarray:
    """H x W label image -> height x width, nearest neighbour on pixel centres (for masks beside frames)."""
    if labels.shape[:2] == (height, width):
        return labels
    rows = np.minimum(((np.arange(height) + 0.5) * labels.shape[0] / height).astype(np.int64), labels.shape[0] - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * labels.shape[1] / width).astype(np.int64), labels.shape[1] - 1)
    return labels[rows][:, cols]


def camera_names(model) -> list[str]:
    return [model.camera(i).name for i in range(model.ncam)]


def subtree_geoms(model, body_name: str) -> np.ndarray:
    """Geom ids of every geom in the subtree of body ``body_name`` (empty when there is no such body)."""
    import mujoco
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
    if root < 0:
        return np.zeros(0, dtype=np.int64)
    in_subtree = np.zeros(model.nbody, dtype=bool)
    for b in range(model.nbody):  # parents come before children in MuJoCo's body order
        in_subtree[b] = b == root or (b > root and in_subtree[model.body_parentid[b]])
    return np.flatnonzero(in_subtree[model.geom_bodyid])


class Camera:
    """One named camera of a MuJoCo model, rendered offscreen with :class:`RenderSettings`, upright."""

    def __init__(self, model, data, camera: str, settings: RenderSettings | None = None, where: str = "model"):
        import mujoco
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise RobotError(f"{where} has no camera {camera!r}; cameras: {', '.join(camera_names(model))}")
        self.model, self.data, self.camera = model, data, camera
        self.settings = settings or RenderSettings()
        self.flip = needs_flip(model, data, camera)
        self._renderer = None

    @property
    def renderer(self):
        if self._renderer is None:
            import mujoco
            import_triton_first()
            s = self.settings
            self.model.vis.quality.offsamples = int(s.multisamples)
            self.model.vis.global_.offwidth = max(int(self.model.vis.global_.offwidth), s.width)
            self.model.vis.global_.offheight = max(int(self.model.vis.global_.offheight), s.height)
            try:
                renderer = mujoco.Renderer(self.model, height=s.height, width=s.width)
            except Exception as exc:  # noqa: BLE001 - MuJoCo raises several kinds when no GL context exists
                gl = os.environ.get("MUJOCO_GL", "")
                raise RobotError(
                    f"offscreen rendering failed with MUJOCO_GL={gl or '(unset)'} ({str(exc).splitlines()[0]}); "
                    "install libegl1 libegl-mesa0 libgl1-mesa-dri and use MUJOCO_GL=egl, or libosmesa6 with "
                    "MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa") from None
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(s.shadows)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(s.reflections)
            self._renderer = renderer
        return self._renderer

    def upright(self, image: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(image[::-1, ::-1]) if self.flip else image

    def render(self) -> np.ndarray:
        """H x W x 3 uint8 RGB of the current state, upright, at the settings' output size."""
        r = self.renderer
        r.update_scene(self.data, camera=self.camera)
        return resize_bilinear(self.upright(r.render()), *self.settings.output_size)

    def segmentation(self) -> np.ndarray:
        """H x W int32 geom id per pixel (-1: no geom), upright, from the same camera and scene, at the output size."""
        import mujoco
        r = self.renderer
        r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=self.camera)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1).astype(np.int32)
        return resize_nearest(self.upright(ids), *self.settings.output_size)

    def role_mask(self, roles: dict[str, np.ndarray]) -> np.ndarray:
        """H x W uint8 from ``roles`` (role -> geom ids): ROLE_LABELS[role] where its geoms are visible."""
        seg = self.segmentation()
        mask = np.zeros(seg.shape, dtype=np.uint8)
        for role, geoms in roles.items():
            mask[np.isin(seg, geoms)] = ROLE_LABELS[role]
        return mask

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


ROLE_LABELS = {"object": 1, "target": 2}  # values in role masks; 0 = everything else
