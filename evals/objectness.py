"""Objectness: Jaccard index of attention / prototype maps on Pascal VOC 2012 ``val``, and K̄.

Protocol (Burns et al. 2024 for attention heads; the SlotMIM reference ``eval_voc.py`` for prototypes; paper
appendix "numeric indicators"):

1. Images and masks at 224×224 (:mod:`evals.voc`).
2. Maps, one per candidate per image, over the h×w patch grid:
   * ViT encoders: the last block's CLS -> patch attention, one map per head;
   * SlotMIM: prototype assignment maps ``softmax(cos(z_i, c_k) / 0.07)`` over the prototypes, one map per
     prototype; only prototypes whose total assignment mass over the image exceeds ``score_threshold``
     (1.0, i.e. about one patch) are candidates, as in the reference.
3. Each map keeps the patches holding the top ``fraction`` of its mass (DINO's rule: sort ascending,
   normalise, keep where the cumulative sum exceeds ``1 - fraction``); 0.9 for heads (Burns et al.), 0.99 for
   prototypes (the reference). The kept patches are upsampled to pixels by nearest neighbour.
4. For every object in the image (each class of ``SegmentationClass`` other than background 0 and void 255;
   or each instance of ``SegmentationObject`` for the per-instance number) take the best candidate's IoU;
   average over the objects of an image, then over images.

Void. Pixels labelled 255 (object borders, "difficult" regions) are excluded from both intersection and union:
``J = |P∩G| / |(P∪G) \\ V|``. The script the field copies (``eval_voc.py`` of the SlotMIM reference, after
Burns et al.) means to do this but applies ``(mask != 255)`` to an already boolean mask, so predicted void
pixels still count in its union: ``J_bug = |P∩G| / |P∪G|`` (never higher). Both are reported:
``jaccard`` (correct) and ``jaccard_void_bug`` (comparable with published numbers).

Speed. Because predictions are constant on patches, every IoU follows exactly from per-patch pixel counts:
with ``g[o, n]`` object pixels and ``v[n]`` void pixels in patch ``n`` and ``k[m, n]`` the kept patches of map
``m``, ``|P∩G| = k·g``, ``|P| = p²·Σk``, ``|P∩V| = k·v``. One small matrix product per image replaces the
per-pixel upsample-and-compare loop (:func:`pixel_jaccard_reference`, kept as the reference the tests and the
benchmark compare against).

K̄ (paper Table 3, appendix): the average number of *active* prototypes per image, a prototype being active
when it is the argmax assignment of at least one patch.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from evals.catalogs import CatalogImages, CatalogRows
from evals.encoders import Encoder
from evals.errors import EvalInputError
from evals.results import make_record
from evals.voc import BACKGROUND_LABEL, VOC_CLASSES, VOID_LABEL, VOCSegmentation

DEFAULT_HEAD_FRACTION = 0.9  # Burns et al. 2024
DEFAULT_PROTOTYPE_FRACTION = 0.99  # SlotMIM reference eval_voc.py
DEFAULT_SCORE_THRESHOLD = 1.0  # reference: prototypes with > 1 patch of assignment mass
DEFAULT_TEMPERATURE = 0.07  # reference: softmax(dots / 0.07) over prototypes


# ---------------------------------------------------------------------- maps
def mass_threshold(maps: torch.Tensor, fraction: float) -> torch.Tensor:
    """DINO's rule over the last axis: keep the entries holding the top ``fraction`` of the mass (bool)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"mass fraction must be in (0, 1], got {fraction}")
    values, order = torch.sort(maps.float(), dim=-1)
    total = values.sum(dim=-1, keepdim=True).clamp_min(torch.finfo(torch.float32).tiny)
    keep_sorted = torch.cumsum(values / total, dim=-1) > (1.0 - fraction)
    return torch.zeros_like(keep_sorted).scatter(-1, order, keep_sorted)


def prototype_assignments(scores: torch.Tensor, temperature: float = DEFAULT_TEMPERATURE) -> torch.Tensor:
    """B×C×h×w cosine scores -> B×C×N soft assignments (softmax over prototypes)."""
    return (scores.flatten(2).float() / temperature).softmax(dim=1)


def active_prototypes(scores: torch.Tensor) -> torch.Tensor:
    """Number of prototypes that are the argmax of at least one patch, per image (B,)."""
    num_prototypes = scores.shape[1]
    argmax = scores.flatten(2).argmax(dim=1)  # B×N
    hits = torch.zeros(scores.shape[0], num_prototypes, dtype=torch.bool, device=scores.device)
    hits.scatter_(1, argmax, True)
    return hits.sum(dim=1)


@dataclass
class MapBatch:
    """Candidate maps for a batch: ``maps`` B×M×N (floats), ``candidates`` B×M bool, plus K̄ counts if any."""

    maps: torch.Tensor
    candidates: torch.Tensor
    active: Optional[torch.Tensor] = None
    fallbacks: int = 0


def resolve_map_kind(encoder: Encoder, maps: str) -> str:
    if maps == "auto":
        return "prototypes" if encoder.has_prototypes else "attention"
    if maps not in ("attention", "prototypes"):
        raise EvalInputError(f"unknown map kind {maps!r}; expected auto, attention or prototypes")
    if maps == "prototypes" and not encoder.has_prototypes:
        raise EvalInputError(
            f"encoder {encoder.spec} has no prototypes; use --maps attention, or a slotmim:<checkpoint> encoder"
        )
    if maps == "attention":
        encoder.require_attention()
    return maps


def compute_maps(
    encoder: Encoder,
    images: torch.Tensor,
    kind: str,
    score_threshold: float = DEFAULT_SCORE_THRESHOLD,
    temperature: float = DEFAULT_TEMPERATURE,
) -> MapBatch:
    """Candidate maps for images (uint8 or float in [0, 1], B×3×S×S)."""
    if images.dtype == torch.uint8:
        images = images.float().div_(255.0)
    if kind == "attention":
        attention = encoder.last_attention(images).float()
        return MapBatch(attention, torch.ones(attention.shape[:2], dtype=torch.bool, device=attention.device))
    scores = encoder.prototype_scores(images).float()
    assignments = prototype_assignments(scores, temperature)
    mass = assignments.sum(dim=-1)  # B×C, in units of patches
    candidates = mass > score_threshold
    empty = ~candidates.any(dim=1)
    fallbacks = int(empty.sum())
    if fallbacks:  # keep the heaviest prototype rather than leaving an image without prediction
        best = mass.argmax(dim=1)
        candidates[empty, best[empty]] = True
    return MapBatch(assignments, candidates, active_prototypes(scores), fallbacks)


# ---------------------------------------------------------------------- IoU from patch counts
def patch_label_counts(labels: np.ndarray, grid: tuple[int, int], patch_size: int) -> np.ndarray:
    """N×256 pixel counts of each label value inside each patch of the grid (pixels beyond the grid dropped)."""
    h, w = grid
    region = labels[: h * patch_size, : w * patch_size].astype(np.int64)
    if region.shape != (h * patch_size, w * patch_size):
        raise ValueError(f"label map {labels.shape} is smaller than the {h}×{w} grid of {patch_size}px patches")
    rows = np.arange(h * patch_size) // patch_size
    cols = np.arange(w * patch_size) // patch_size
    patch_index = rows[:, None] * w + cols[None, :]
    flat = (patch_index * 256 + region).ravel()
    return np.bincount(flat, minlength=h * w * 256).reshape(h * w, 256)


@dataclass
class ObjectIoU:
    labels: np.ndarray  # O object ids (class indices or instance ids)
    best: np.ndarray  # O, void excluded
    best_void_bug: np.ndarray  # O, void counted in the union (reference behaviour)


def best_object_ious(keep: np.ndarray, labels: np.ndarray, grid: tuple[int, int], patch_size: int) -> ObjectIoU:
    """Best IoU over candidate masks for each object of a label map.

    keep: M×N bool (kept patches per candidate map); labels: S×S uint8 label map.
    """
    present = np.unique(labels)
    objects = present[(present != BACKGROUND_LABEL) & (present != VOID_LABEL)]
    if objects.size == 0 or keep.shape[0] == 0:
        empty = np.zeros(0)
        return ObjectIoU(objects, empty, empty)
    counts = patch_label_counts(labels, grid, patch_size)  # N×256
    object_pixels = counts[:, objects].T.astype(np.float64)  # O×N
    object_totals = np.bincount(labels.ravel(), minlength=256)[objects].astype(np.float64)  # full image
    void = counts[:, VOID_LABEL].astype(np.float64)  # N
    keep_f = keep.astype(np.float64)  # M×N
    intersection = object_pixels @ keep_f.T  # O×M
    predicted = keep_f.sum(axis=1) * float(patch_size * patch_size)  # M
    predicted_void = keep_f @ void  # M
    union_bug = predicted[None, :] + object_totals[:, None] - intersection
    union = union_bug - predicted_void[None, :]
    iou = intersection / union
    iou_bug = intersection / union_bug
    return ObjectIoU(objects, iou.max(axis=1), iou_bug.max(axis=1))


def pixel_jaccard_reference(
    maps: torch.Tensor, labels: torch.Tensor, grid: tuple[int, int], patch_size: int, fraction: float
) -> tuple[float, float]:
    """Per-image Jaccard the slow, literal way (upsample masks to pixels, compare per object); (fixed, bug).

    The naive baseline for the benchmark and the cross-check for :func:`best_object_ious`.
    maps: M×N floats; labels: S×S integer tensor.
    """
    keep = mass_threshold(maps, fraction).float().reshape(-1, 1, *grid)
    pixels = F.interpolate(keep, scale_factor=patch_size, mode="nearest")[:, 0]
    full = torch.zeros(pixels.shape[0], *labels.shape)
    full[:, : pixels.shape[1], : pixels.shape[2]] = pixels
    pred = full > 0.5
    valid = labels != VOID_LABEL
    fixed, bug, count = 0.0, 0.0, 0
    for value in torch.unique(labels).tolist():
        if value in (BACKGROUND_LABEL, VOID_LABEL):
            continue
        target = labels == value
        intersection = (pred & target).sum(dim=(1, 2)).double()
        union_all = (pred | target).sum(dim=(1, 2)).double()
        union_valid = ((pred | target) & valid).sum(dim=(1, 2)).double()
        fixed += (intersection / union_valid).max().item()
        bug += (intersection / union_all).max().item()
        count += 1
    if count == 0:
        return float("nan"), float("nan")
    return fixed / count, bug / count


# ---------------------------------------------------------------------- accumulation
@dataclass
class ObjectnessResult:
    map_kind: str
    fraction: float
    img_size: int
    num_images: int
    num_images_scored: int  # images with at least one object
    num_class_objects: int
    num_instances: int
    jaccard: float  # percent, void excluded (correct)
    jaccard_void_bug: float  # percent, reference behaviour
    instance_jaccard: float
    instance_jaccard_void_bug: float
    per_class: dict = field(default_factory=dict)  # class name -> {"jaccard", "jaccard_void_bug", "count"}
    kbar: Optional[float] = None  # prototypes only: mean active prototypes per image
    score_threshold: Optional[float] = None
    fallback_images: int = 0  # prototype maps: images where no prototype passed score_threshold
    seconds: float = 0.0
    images_per_s: float = 0.0
    per_image: list = field(default_factory=list)  # (image_id, jaccard, jaccard_void_bug) per scored image

    def to_dict(self, with_per_image: bool = False) -> dict:
        out = asdict(self)
        if not with_per_image:
            out.pop("per_image")
        return out


def objectness_records(result: ObjectnessResult, encoder: str, **common) -> list[dict]:
    """The result records of one objectness evaluation (Jaccard, void-bug Jaccard, instance Jaccard and its
    void-bug twin, and K-bar where the maps are prototype maps); `common` holds the labels every record shares."""
    common = {**common, "map_kind": result.map_kind, "fraction": result.fraction}
    records = [
        make_record("objectness", encoder, "jaccard", result.jaccard, num_items=result.num_images_scored, **common),
        make_record("objectness", encoder, "jaccard_void_bug", result.jaccard_void_bug,
                    num_items=result.num_images_scored, **common),
        make_record("objectness", encoder, "instance_jaccard", result.instance_jaccard,
                    num_items=result.num_instances, **common),
        make_record("objectness", encoder, "instance_jaccard_void_bug", result.instance_jaccard_void_bug,
                    num_items=result.num_instances, **common),
    ]
    if result.kbar is not None:
        records.append(make_record("objectness", encoder, "kbar", result.kbar, unit="count",
                                   num_items=result.num_images, kbar_stage="eval", **common))
    return records


class ObjectnessAccumulator:
    """Collects per-image object IoUs; averages over objects within an image, then over images."""

    def __init__(self) -> None:
        self.image_scores: list[tuple[str, float, float]] = []
        self.instance_scores: list[tuple[float, float]] = []
        self.class_ious: dict[int, list[tuple[float, float]]] = {}
        self.num_images = 0
        self.num_class_objects = 0
        self.num_instances = 0

    def add(self, image_id: str, classes: ObjectIoU, instances: ObjectIoU) -> None:
        self.num_images += 1
        if classes.best.size:
            self.image_scores.append((image_id, float(classes.best.mean()), float(classes.best_void_bug.mean())))
            self.num_class_objects += int(classes.best.size)
            for label, iou, iou_bug in zip(classes.labels.tolist(), classes.best, classes.best_void_bug):
                self.class_ious.setdefault(int(label), []).append((float(iou), float(iou_bug)))
        if instances.best.size:
            self.instance_scores.append((float(instances.best.mean()), float(instances.best_void_bug.mean())))
            self.num_instances += int(instances.best.size)

    def summary(self) -> dict:
        def mean_pct(values: Iterable[float]) -> float:
            values = list(values)
            return 100.0 * float(np.mean(values)) if values else float("nan")

        per_class = {}
        for label in sorted(self.class_ious):
            ious = self.class_ious[label]
            name = VOC_CLASSES[label] if label < len(VOC_CLASSES) else f"class_{label}"
            per_class[name] = {
                "jaccard": mean_pct(i for i, _ in ious),
                "jaccard_void_bug": mean_pct(b for _, b in ious),
                "count": len(ious),
            }
        return {
            "num_images": self.num_images,
            "num_images_scored": len(self.image_scores),
            "num_class_objects": self.num_class_objects,
            "num_instances": self.num_instances,
            "jaccard": mean_pct(s[1] for s in self.image_scores),
            "jaccard_void_bug": mean_pct(s[2] for s in self.image_scores),
            "instance_jaccard": mean_pct(s[0] for s in self.instance_scores),
            "instance_jaccard_void_bug": mean_pct(s[1] for s in self.instance_scores),
            "per_class": per_class,
            "per_image": [(i, 100.0 * a, 100.0 * b) for i, a, b in self.image_scores],
        }


def evaluate_objectness(
    encoder: Encoder,
    dataset: VOCSegmentation,
    maps: str = "auto",
    fraction: Optional[float] = None,
    batch_size: int = 32,
    workers: int = 0,
    score_threshold: float = DEFAULT_SCORE_THRESHOLD,
    temperature: float = DEFAULT_TEMPERATURE,
    progress: Optional[Callable[[int, int], None]] = None,
) -> ObjectnessResult:
    """Objectness of ``encoder`` on ``dataset`` (see the module docstring for the protocol)."""
    kind = resolve_map_kind(encoder, maps)
    if fraction is None:
        fraction = DEFAULT_PROTOTYPE_FRACTION if kind == "prototypes" else DEFAULT_HEAD_FRACTION
    if not 0 < fraction <= 1:  # also NaN
        raise EvalInputError(f"fraction is the share of map mass kept: a number in (0, 1], got {fraction}")
    if batch_size < 1 or workers < 0:
        raise EvalInputError(f"batch_size must be >= 1 and workers >= 0, got {batch_size} and {workers}")
    if dataset.size != encoder.img_size:
        raise EvalInputError(
            f"VOC images are read at {dataset.size}px but the encoder expects {encoder.img_size}px; use the same size"
        )
    grid, patch_size = encoder.grid_size, encoder.patch_size
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, num_workers=workers, drop_last=False
    )
    accumulator = ObjectnessAccumulator()
    active_counts: list[int] = []
    fallbacks = 0
    done = 0
    start = time.perf_counter()
    for indices, images, classes, instances in loader:
        batch = compute_maps(encoder, images, kind, score_threshold, temperature)
        keep = mass_threshold(batch.maps, fraction).cpu().numpy()  # B×M×N
        candidates = batch.candidates.cpu().numpy()
        fallbacks += batch.fallbacks
        if batch.active is not None:
            active_counts.extend(batch.active.cpu().tolist())
        for row, index in enumerate(indices.tolist()):
            keep_image = keep[row][candidates[row]]
            accumulator.add(
                dataset.ids[index],
                best_object_ious(keep_image, classes[row].numpy(), grid, patch_size),
                best_object_ious(keep_image, instances[row].numpy(), grid, patch_size),
            )
        done += len(indices)
        if progress is not None:
            progress(done, len(dataset))
    seconds = time.perf_counter() - start
    summary = accumulator.summary()
    return ObjectnessResult(
        map_kind=kind,
        fraction=float(fraction),
        img_size=encoder.img_size,
        kbar=float(np.mean(active_counts)) if active_counts else None,
        score_threshold=score_threshold if kind == "prototypes" else None,
        fallback_images=fallbacks,
        seconds=seconds,
        images_per_s=len(dataset) / seconds if seconds > 0 else float("inf"),
        **summary,
    )


def kbar_over_catalog(
    encoder: Encoder,
    rows: CatalogRows,
    batch_size: int = 64,
    workers: int = 0,
    progress: Optional[Callable[[int, int], None]] = None,
) -> dict:
    """K̄: mean number of active prototypes (argmax of >= 1 patch) per image over a catalog."""
    if not encoder.has_prototypes:
        raise EvalInputError(f"K̄ needs prototypes; encoder {encoder.spec} has none "
                             "(use a slotmim:<checkpoint> encoder)")
    dataset = CatalogImages(rows, encoder.img_size)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers)
    counts = []
    start = time.perf_counter()
    for _, images, _ in loader:
        counts.append(active_prototypes(encoder.prototype_scores(images.float().div_(255.0))).cpu())
        if progress is not None:
            progress(sum(len(c) for c in counts), len(dataset))
    active = torch.cat(counts).double()
    return {
        "kbar": float(active.mean()),
        "kbar_std": float(active.std()) if len(active) > 1 else 0.0,
        "kbar_min": int(active.min()),
        "kbar_max": int(active.max()),
        "num_images": len(dataset),
        "num_prototypes": encoder.num_prototypes,
        "seconds": time.perf_counter() - start,
    }
