"""From encoder outputs to what a UAV shares: single-agent boxes and projected 2D centres.

Pure numpy on the network's outputs, run on the drone after the encoder and, in
training, to build stage 2's cache from the same code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lifcore.bev_grid import BevGrid
from lifcore.box_coding import decode, decode_2d_cameras
from lifcore.boxes import translate_boxes
from lifcore.camera import CAR_HEIGHT_PRIOR_M, Camera, pixels_to_plane_cameras

F64 = NDArray[np.float64]
FEATURE_STRIDE = 8


@dataclass(frozen=True)
class Thresholds:
    """Score thresholds of the decoders (shipped in the model metadata)."""

    box_score: float = 0.1
    centre_score: float = 0.2
    max_boxes: int = 500
    max_centres_per_camera: int = 100


@dataclass(frozen=True)
class FrameResults:
    """One UAV frame's own detections, in the world frame (ENU, metres)."""

    boxes_world: F64  # (N, 7)
    box_scores: F64  # (N,)
    centres_xy_world_m: F64  # (K, 2) projected 2D centres on z = CAR_HEIGHT_PRIOR_M
    centre_scores: F64  # (K,)
    centre_camera: NDArray[np.int64]  # (K,) camera index each centre came from
    heatmap: NDArray[np.float32]  # (H, W) single-agent S, for the uncertainty map


def decode_boxes_world(heatmap: NDArray[np.float32], reg: NDArray[np.float32], grid: BevGrid,
                       origin_xy_world_m: F64, thr: Thresholds | None = None) -> tuple[F64, F64]:
    """A BEV head's (H, W) heatmap and (8, H, W) reg -> boxes (N, 7) in the world frame and scores."""
    t = thr or Thresholds()
    boxes_bev, scores = decode(heatmap, reg, grid, t.box_score, t.max_boxes)
    return translate_boxes(boxes_bev, [origin_xy_world_m[0], origin_xy_world_m[1], 0.0]), scores


def single_agent_results(
    heatmap: NDArray[np.float32],
    reg: NDArray[np.float32],
    det2d_heat: NDArray[np.float32],
    det2d_reg: NDArray[np.float32],
    cameras: Sequence[Camera],
    grid: BevGrid,
    origin_xy_world_m: F64,
    thr: Thresholds | None = None,
) -> FrameResults:
    """Decode one UAV frame. Shapes: heatmap (1, H, W), reg (8, H, W), det2d_heat (N, 1, h, w),
    det2d_reg (N, 4, h, w); ``cameras`` at the network's input size."""
    t = thr or Thresholds()
    boxes_world, scores = decode_boxes_world(heatmap[0], reg, grid, origin_xy_world_m, t)
    cams, d = decode_2d_cameras(det2d_heat[:, 0], det2d_reg, FEATURE_STRIDE, t.centre_score, t.max_centres_per_camera)
    xyz, ok = pixels_to_plane_cameras(np.stack([c.K for c in cameras]), np.stack([c.world_from_cam for c in cameras]),
                                      cams, d[:, :2], CAR_HEIGHT_PRIOR_M)
    return FrameResults(
        boxes_world=boxes_world,
        box_scores=scores,
        centres_xy_world_m=xyz[ok, :2],
        centre_scores=d[ok, 4],
        centre_camera=cams[ok],
        heatmap=np.asarray(heatmap[0], dtype=np.float32),
    )
