"""Match the two views' patch grids over the overlap of their crops (Sec. 4.2, cross-view loss).

A view is described by its crop box in normalised image coordinates (x0, y0, x1, y1 in [0, 1]) and
whether it was flipped horizontally. The overlap of the two crops is expressed in each view's patch
grid, pooled to a fixed `out_size` grid with torchvision's `roi_align` (aligned=True), and flipped
back for flipped views, so that cell (i, j) of both outputs covers the same image region.
"""

from __future__ import annotations

import torch
from torchvision.ops import roi_align


def intersection(box_a: torch.Tensor, box_b: torch.Tensor) -> torch.Tensor:
    """[B, 4] intersection of two [B, 4] boxes; empty intersections collapse to a zero-size box."""
    x0 = torch.maximum(box_a[:, 0], box_b[:, 0])
    y0 = torch.maximum(box_a[:, 1], box_b[:, 1])
    x1 = torch.maximum(torch.minimum(box_a[:, 2], box_b[:, 2]), x0)
    y1 = torch.maximum(torch.minimum(box_a[:, 3], box_b[:, 3]), y0)
    return torch.stack([x0, y0, x1, y1], dim=1)


def box_in_view(region: torch.Tensor, crop: torch.Tensor, flipped: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """A region [B, 4] given in image coordinates, in the view's patch-grid coordinates.

    The grid's x axis runs over the pixels as they are in the (possibly flipped) view tensor.
    """
    grid_h, grid_w = grid
    cw = (crop[:, 2] - crop[:, 0]).clamp(min=1e-12)
    ch = (crop[:, 3] - crop[:, 1]).clamp(min=1e-12)
    x0 = (region[:, 0] - crop[:, 0]) / cw * grid_w
    x1 = (region[:, 2] - crop[:, 0]) / cw * grid_w
    y0 = (region[:, 1] - crop[:, 1]) / ch * grid_h
    y1 = (region[:, 3] - crop[:, 1]) / ch * grid_h
    fx0 = torch.where(flipped, grid_w - x1, x0)
    fx1 = torch.where(flipped, grid_w - x0, x1)
    return torch.stack([fx0, y0, fx1, y1], dim=1)


def align_to_overlap(
    score_map: torch.Tensor,
    crop: torch.Tensor,
    flipped: torch.Tensor,
    other_crop: torch.Tensor,
    out_size: int,
) -> torch.Tensor:
    """Pool a view's map [B, C, h, w] over its overlap with the other view -> [B, C, out, out].

    Cells are in image orientation (flipped views are mirrored back), so the outputs computed for
    the two views of an image correspond cell by cell.
    """
    batch, _, grid_h, grid_w = score_map.shape
    region = intersection(crop, other_crop)
    boxes = box_in_view(region, crop, flipped, (grid_h, grid_w))
    index = torch.arange(batch, device=score_map.device, dtype=boxes.dtype).unsqueeze(1)
    rois = torch.cat([index, boxes], dim=1).to(score_map.dtype)
    # sampling_ratio=-1 (adaptive): one sample per bin when a bin is at most a cell wide, so two
    # identical crops give back the map unchanged.
    aligned = roi_align(score_map, rois, output_size=out_size, spatial_scale=1.0, sampling_ratio=-1, aligned=True)
    return torch.where(flipped.view(-1, 1, 1, 1), aligned.flip(-1), aligned)
