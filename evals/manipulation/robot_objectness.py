"""Objectness on the robot's own camera: the VOC Jaccard, on robot demo frames, against exact masks.

Simulated scenes come with exact object masks: MuJoCo's segmentation rendering gives the geom behind every
pixel. For each task, the manipulated object and (where the goal is a visible body) the target are the geoms
of fixed body subtrees (``slotmim_core.robots.metaworld.ROLE_BODIES``: e.g. hammer + nail, cube + goal bin). A
demo frame's masks are rendered by replaying its episode from the seed stored in the catalog, with the
expert's actions checked against the recorded ones at every scored step, through the same camera, size and
upright fix as the frame itself.

Scoring is :mod:`evals.objectness`'s, unchanged: candidate maps (last-block CLS attention per head, or SlotMIM
prototype assignments), the top ``fraction`` of each map's mass kept, and for every object present (label 1 =
object, 2 = target) the best candidate's IoU; averaged over the objects of a frame, then over frames. The
masks have no void label, so the void-correct and void-buggy Jaccards coincide; one number is reported.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from PIL import Image

from evals.encoders import Encoder
from evals.errors import EvalInputError
from evals.manipulation.demos import DemoSet, read_demos
from evals.objectness import (
    DEFAULT_HEAD_FRACTION,
    DEFAULT_PROTOTYPE_FRACTION,
    best_object_ious,
    compute_maps,
    mass_threshold,
    resolve_map_kind,
)
from slotmim_core.robots import get_suite, policy_step
from slotmim_core.robots.rendering import ROLE_LABELS

KIND = "robot-objectness"
ROLE_NAMES = {label: role for role, label in ROLE_LABELS.items()}


def render_role_masks(demos: DemoSet, rows: list[int]) -> dict[int, np.ndarray]:
    """Row index -> H x W uint8 role mask (0 background, 1 object, 2 target) at the catalog's render size."""
    by_episode: dict[int, dict[int, int]] = defaultdict(dict)
    for row in rows:
        by_episode[int(demos.episodes[row])][int(demos.steps[row])] = row
    masks = {}
    suite = get_suite(demos.suite)
    # A planned demo is replayed from its recorded actions (planning it again would give the same ones, slowly).
    recorded = getattr(suite, "replay_from_actions", lambda _task: False)(demos.task)
    all_rows = {(int(e), int(t)): i for i, (e, t) in enumerate(zip(demos.episodes, demos.steps))}
    with suite.make_env(demos.task, demos.camera, demos.render) as env:
        for episode in sorted(by_episode):
            wanted = by_episode[episode]
            expert = suite.make_expert(env)
            obs = env.reset(demos.episode_seeds[episode])
            left = demos.horizon
            for step in range(max(wanted) + 1):
                action = demos.actions[all_rows[episode, step]] if recorded else expert(obs)
                row = wanted.get(step)
                if row is not None:
                    if not np.allclose(action, demos.actions[row], atol=1e-5):
                        raise EvalInputError(
                            f"replaying {demos.ids[row]} diverged from the catalog (expert action "
                            f"{np.round(action, 4).tolist()} != recorded {demos.actions[row].tolist()}); was the "
                            "catalog built with another Meta-World/MuJoCo version? Rebuild it")
                    masks[row] = env.role_mask()
                obs, _, taken = policy_step(env, action, demos.spec.action_repeat, left)
                left -= taken
    return masks


def _resize_mask(mask: np.ndarray, size: int) -> np.ndarray:
    if mask.shape == (size, size):
        return mask
    return np.asarray(Image.fromarray(mask).resize((size, size), Image.Resampling.NEAREST))


def evaluate_robot_objectness(encoder: Encoder, catalog: Path | str, tasks: Optional[list[str]] = None,
                              every: int = 5, maps: str = "auto", fraction: Optional[float] = None,
                              demos_per_task: Optional[int] = None, batch_size: int = 32,
                              progress: Optional[Callable[[str], Callable[[int, int], None]]] = None) -> dict:
    kind = resolve_map_kind(encoder, maps)
    if fraction is None:
        fraction = DEFAULT_PROTOTYPE_FRACTION if kind == "prototypes" else DEFAULT_HEAD_FRACTION
    demo_sets = read_demos(catalog, tasks, demos_per_task)
    grid, patch_size, size = encoder.grid_size, encoder.patch_size, encoder.img_size
    role_ious: dict[str, list[float]] = defaultdict(list)
    per_task = {}
    all_image_scores: list[float] = []
    start = time.perf_counter()
    frames_total = 0
    for task, demos in demo_sets.items():
        rows = [i for i in range(len(demos)) if demos.steps[i] % every == 0]
        masks = render_role_masks(demos, rows)
        task_roles: dict[str, list[float]] = defaultdict(list)
        image_scores = []
        update = progress(f"objectness {task}") if progress else None
        for begin in range(0, len(rows), batch_size):
            batch = rows[begin:begin + batch_size]
            images = torch.from_numpy(demos.frames(batch, size)).permute(0, 3, 1, 2).contiguous()
            result = compute_maps(encoder, images, kind)
            keep = mass_threshold(result.maps, fraction).cpu().numpy()
            candidates = result.candidates.cpu().numpy()
            for j, row in enumerate(batch):
                ious = best_object_ious(keep[j][candidates[j]], _resize_mask(masks[row], size), grid, patch_size)
                if ious.best.size == 0:
                    continue  # neither object nor target visible (occluded by the arm)
                image_scores.append(float(ious.best.mean()))
                for label, iou in zip(ious.labels.tolist(), ious.best.tolist()):
                    task_roles[ROLE_NAMES[int(label)]].append(iou)
                    role_ious[ROLE_NAMES[int(label)]].append(iou)
            if update:
                update(min(begin + batch_size, len(rows)), len(rows))
        frames_total += len(rows)
        all_image_scores += image_scores
        per_task[task] = {
            "jaccard": 100.0 * float(np.mean(image_scores)) if image_scores else float("nan"),
            "num_images": len(rows), "num_images_scored": len(image_scores), "camera": demos.camera,
            "suite": demos.suite,
            "roles": {role: {"jaccard": 100.0 * float(np.mean(v)), "count": len(v)} for role, v in task_roles.items()},
        }
    seconds = time.perf_counter() - start
    return {
        "map_kind": kind, "fraction": float(fraction), "img_size": size, "every": every,
        "jaccard": 100.0 * float(np.mean(all_image_scores)) if all_image_scores else float("nan"),
        "num_images": frames_total, "num_images_scored": len(all_image_scores),
        "roles": {role: {"jaccard": 100.0 * float(np.mean(role_ious[role])) if role_ious[role] else float("nan"),
                         "count": len(role_ious[role])} for role in ROLE_LABELS},
        "per_task": per_task, "seconds": round(seconds, 2),
        "suites": sorted({d.suite for d in demo_sets.values()}),
    }
