"""Stage-1 augmentation and targets: BEV-space flips and 90° turns, photometric jitter, clean targets.

**BEV augmentation** (BEVDet's trick, exact here): the view transform samples each BEV cell
at a world point fixed by the geometry, so permuting the cells of the sampling grid (a flip
of x, of y, or a transpose) is the same as flying over a mirrored or turned town. The
targets follow by the same map, and the images are untouched. The 8 elements of the
square's symmetry group are ``(transpose, flip_x, flip_y)``, applied in that order; the
grid is symmetric about the UAV ([−102.4, 102.4) on both axes), so a flipped cell centre
is exactly the mirrored point. By default only the 4 rotations are drawn (an even number of
the three reflections): a mirrored town drives on the left, and the side of the road a car
is on is the strongest cue to which way it heads (its windscreen is 2-3 px) — with all 8,
the direction bin stayed at chance for the first 600 steps of the shipped run.

=========  =========================  ====================
op         cell (row, col) takes      box (x, y, yaw)
=========  =========================  ====================
transpose  (col, row)                 (y, x, π/2 − yaw)
flip_x     (row, W − 1 − col)         (−x, y, π − yaw)
flip_y     (H − 1 − row, col)         (x, −y, −yaw)
=========  =========================  ====================

**Clean targets**: the single-agent detector is trained on the cars an ego camera actually
shows — the dataset's visibility (a car is visible in a camera when its projected centre shows
that car with ≥ 30 unoccluded pixels and ≥ 30 % of its unoccluded footprint at 800 × 450,
:mod:`sim_link.world.scene`), in at least one of the UAV's 5 cameras. A car nobody on board
can see is not a positive (it would teach the head to guess); it is evaluated as today, on
every car in range. Real UAV3D has no per-camera visibility: every car in range is a target.

With ``unseen_ignored`` (the default) a car in range that no ego camera shows is not a negative
either: its Gaussian goes into ``heat_ignore``, and the focal loss scales the negative term by
``(1 − heat_ignore)^4`` (CenterNet's own penalty reduction), so the head is neither taught to find
it nor to suppress a peak there. The first clean-target run treated such cars as background; its
No fusion recall at the coarse thresholds fell while localisation improved (README, issue 13).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lifcore.bev_grid import BevGrid
from lifcore.box_coding import N_REG, encode_targets
from lifcore.boxes import YAW
from lifcore.rotations import wrap_angle


@dataclass(frozen=True)
class Stage1Augment:
    """Stage-1 augmentation settings (``[stage1_augment]`` in a training config)."""

    bev_symmetries: bool = True  # a random BEV symmetry per example (below)
    bev_reflections: bool = False  # draw from all 8 symmetries (True) or the 4 rotations (False): see the module
    brightness: float = 0.25  # per-camera gain in [1 − b, 1 + b]
    contrast: float = 0.25  # per-camera contrast about the mean in [1 − c, 1 + c]
    colour: float = 0.08  # per-channel gain in [1 − c, 1 + c] (white balance)
    visible_targets_only: bool = True  # the clean targets above
    unseen_ignored: bool = True  # cars in range that no camera shows: ignored, not background (above)


ROTATIONS = ((False, False, False), (True, True, False), (False, True, True), (True, False, True))  # 0, 90, 180, 270°


def random_symmetry(rng: np.random.Generator, reflections: bool) -> tuple[bool, bool, bool]:
    """A uniformly drawn (transpose, flip_x, flip_y): any of the 8, or one of the 4 rotations."""
    if reflections:
        return tuple(bool(v) for v in rng.integers(0, 2, 3))  # type: ignore[return-value]
    return ROTATIONS[int(rng.integers(0, 4))]


def transform_boxes_bev(boxes_bev: NDArray[np.float64], transpose: bool, flip_x: bool,
                        flip_y: bool) -> NDArray[np.float64]:
    """(N, 7) BEV boxes under one symmetry of the grid (table above)."""
    b = np.array(boxes_bev, dtype=np.float64, copy=True).reshape(-1, 7)
    if transpose:
        b[:, [0, 1]] = b[:, [1, 0]]
        b[:, YAW] = np.pi / 2 - b[:, YAW]
    if flip_x:
        b[:, 0] = -b[:, 0]
        b[:, YAW] = np.pi - b[:, YAW]
    if flip_y:
        b[:, 1] = -b[:, 1]
        b[:, YAW] = -b[:, YAW]
    b[:, YAW] = wrap_angle(b[:, YAW])
    return b


def transform_cells(maps: NDArray, transpose: bool, flip_x: bool, flip_y: bool) -> NDArray:
    """Any (..., H, W) array of BEV cells under the same symmetry (a view where possible)."""
    out = np.swapaxes(maps, -1, -2) if transpose else maps
    if flip_x:
        out = out[..., ::-1]
    if flip_y:
        out = out[..., ::-1, :]
    return out


def stage1_targets(boxes_bev: NDArray[np.float64], grid: BevGrid, max_objects: int) -> dict[str, np.ndarray]:
    """BEV heatmap and padded regression targets of boxes (the keys stage 1's loss reads)."""
    heat, cells, reg = encode_targets(boxes_bev, grid)
    k = min(max_objects, len(cells))
    out_cells = np.zeros((max_objects, 2), np.int64)
    out_reg = np.zeros((max_objects, N_REG), np.float32)
    mask = np.zeros(max_objects, np.float32)
    out_cells[:k], out_reg[:k], mask[:k] = cells[:k], reg[:k], 1.0
    return {"heatmap": heat[None], "bev_cells": out_cells, "bev_reg": out_reg, "bev_mask": mask}


def jitter_images(images_u8: NDArray[np.uint8], aug: Stage1Augment, rng: np.random.Generator) -> NDArray[np.uint8]:
    """(N, 3, H, W) uint8 images with a random gain, contrast and white balance per camera."""
    x = images_u8.astype(np.float32)
    n = len(x)
    gain = rng.uniform(1 - aug.brightness, 1 + aug.brightness, (n, 1, 1, 1))
    contrast = rng.uniform(1 - aug.contrast, 1 + aug.contrast, (n, 1, 1, 1))
    colour = rng.uniform(1 - aug.colour, 1 + aug.colour, (n, 3, 1, 1))
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    x = ((x - mean) * contrast + mean) * gain * colour
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def augmented_example(ex: dict[str, np.ndarray], aug: Stage1Augment | None, grid: BevGrid,
                      rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One stage-1 example with augmentation applied and its BEV targets rebuilt (a shallow copy).

    Needs the example's ``gt_boxes_world``, ``origin_xy`` and ``gt_seen`` (see export.data);
    with ``aug`` None it only applies the clean-target rule (the deterministic evaluation form).
    """
    out = dict(ex)
    boxes = np.array(ex["gt_boxes_world"], dtype=np.float64, copy=True).reshape(-1, 7)
    boxes[:, :2] -= ex["origin_xy"][:2]
    seen = np.asarray(ex["gt_seen"], bool)
    ignored = np.zeros((0, 7))
    if aug is None or aug.visible_targets_only:
        if aug is not None and aug.unseen_ignored:
            ignored = boxes[~seen]
            ignored = ignored[grid.contains(ignored[:, :2])]
        boxes = boxes[seen]
    boxes = boxes[grid.contains(boxes[:, :2])]
    if aug is not None and aug.bev_symmetries:
        t, fx, fy = random_symmetry(rng, aug.bev_reflections)
        boxes = transform_boxes_bev(boxes, t, fx, fy)
        ignored = transform_boxes_bev(ignored, t, fx, fy)
        n, dh, w, _ = ex["sample_grid"].shape
        d = ex["sample_valid"].shape[1]
        g = ex["sample_grid"].reshape(n, d, dh // d, w, 2)
        g = np.moveaxis(transform_cells(np.moveaxis(g, -1, 0), t, fx, fy), 0, -1)
        out["sample_grid"] = np.ascontiguousarray(g).reshape(n, dh, w, 2)
        out["sample_valid"] = np.ascontiguousarray(transform_cells(ex["sample_valid"], t, fx, fy))
    if aug is not None and (aug.brightness or aug.contrast or aug.colour):
        out["images"] = jitter_images(ex["images"], aug, rng)
    out.update(stage1_targets(boxes, grid, len(ex["bev_mask"])))
    if aug is not None and aug.unseen_ignored:
        out["heat_ignore"] = encode_targets(ignored, grid)[0][None]
    return out
