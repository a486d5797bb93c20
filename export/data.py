"""Training examples from UAV3D-format samples: one (sample, UAV) pair -> network inputs + targets.

Inputs go through the edge's own preprocessing (:mod:`edge.preprocess`) and targets
through the shared box coding (:mod:`lifcore.box_coding`), so training sees exactly
what the drone computes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from edge.preprocess import frame_geometry, preprocess_images
from edge.results import FEATURE_STRIDE
from lifcore.bev_grid import BevGrid
from lifcore.box_coding import N_REG, encode_targets, encode_targets_2d
from lifcore.boxes import box_corners
from lifcore.camera import CAR_HEIGHT_PRIOR_M, in_image
from lifcore.uav3d.records import Sample

F32 = NDArray[np.float32]



@dataclass(frozen=True)
class TargetLimits:
    """Padding sizes of the per-example target lists (objects beyond are dropped)."""

    max_bev_objects: int = 256
    max_2d_objects: int = 96


def projected_2d_boxes(boxes_world: NDArray[np.float64], camera) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Roof-centre pixels (K, 2) and projected 2D extents (K, 2) of boxes in one camera.

    The roof centre is the box axis at CAR_HEIGHT_PRIOR_M — the point the projector
    recovers exactly. Extents come from the 8 corners (clipped to the image). Rows of
    boxes behind the camera get NaN.
    """
    roof = boxes_world[:, :3].copy()
    roof[:, 2] = CAR_HEIGHT_PRIOR_M
    uv, z = camera.project(roof)
    corners = box_corners(boxes_world) if len(boxes_world) else np.zeros((0, 8, 3))
    cuv, cz = camera.project(corners)
    ok = (z > 0) & np.all(cz > 0, axis=1)
    lo = np.clip(cuv.min(axis=1), [0, 0], [camera.width_px - 1, camera.height_px - 1])
    hi = np.clip(cuv.max(axis=1), [0, 0], [camera.width_px - 1, camera.height_px - 1])
    wh = np.maximum(hi - lo, 1.0)
    uv[~ok] = np.nan
    wh[~ok] = np.nan
    return uv, wh


def _pad(rows: NDArray, n: int, width: int, dtype) -> tuple[NDArray, NDArray[np.float32]]:
    out = np.zeros((n, width), dtype=dtype)
    mask = np.zeros(n, dtype=np.float32)
    k = min(n, len(rows))
    out[:k] = rows[:k]
    mask[:k] = 1.0
    return out, mask


def uav_example(
    sample: Sample,
    uav_index: int,
    grid: BevGrid,
    image_wh: tuple[int, int],
    limits: TargetLimits | None = None,
    with_images: bool = True,
) -> dict[str, np.ndarray]:
    """Arrays of one UAV frame (shapes in export.models), ready to be stacked into a batch."""
    lim = limits or TargetLimits()
    w, h = image_wh
    view = sample.uavs[uav_index]
    origin = view.ground_point_world[:2]
    g, valid, cams = frame_geometry([cv.camera for cv in view.cameras], grid, origin, w, h)
    ex: dict[str, np.ndarray] = {"sample_grid": g, "sample_valid": valid}
    if with_images:
        ex["images"] = preprocess_images([cv.image() for cv in view.cameras], w, h)

    boxes_bev, _ = sample.boxes_bev(uav_index, grid)
    heat, cells, reg = encode_targets(boxes_bev, grid)
    ex["heatmap"] = heat[None]
    ex["bev_cells"], ex["bev_mask"] = _pad(cells, lim.max_bev_objects, 2, np.int64)
    ex["bev_reg"], _ = _pad(reg, lim.max_bev_objects, N_REG, np.float32)

    fh, fw = h // FEATURE_STRIDE, w // FEATURE_STRIDE
    heats, cells2, regs2, masks2 = [], [], [], []
    for c, cam in enumerate(cams):
        uv, wh = projected_2d_boxes(sample.boxes_world, cam)
        if sample.visible is not None:
            keep = sample.visible[:, uav_index, c].copy()
        else:  # real data without per-camera visibility: in front and inside the image
            keep = in_image(np.nan_to_num(uv, nan=-1e9), np.where(np.isnan(uv[:, 0]), -1.0, 1.0), w, h)
        keep &= np.all(np.isfinite(uv), axis=1)
        hm2, cl2, rg2 = encode_targets_2d(uv[keep], wh[keep], (fh, fw), FEATURE_STRIDE)
        heats.append(hm2[None])
        c_pad, m_pad = _pad(cl2, lim.max_2d_objects, 2, np.int64)
        r_pad, _ = _pad(rg2, lim.max_2d_objects, 4, np.float32)
        cells2.append(c_pad)
        masks2.append(m_pad)
        regs2.append(r_pad)
    ex["det2d_heat"] = np.stack(heats)
    ex["det2d_cells"] = np.stack(cells2)
    ex["det2d_mask"] = np.stack(masks2)
    ex["det2d_reg"] = np.stack(regs2)
    return ex
