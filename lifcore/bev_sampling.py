"""Where each BEV cell lands in each camera: the sampling grid of the view transform.

The network's camera -> BEV step is ``grid_sample`` of image features at these
grids, so the geometry lives here, in numpy, computed from the same K and
``world_from_cam`` as the projector (:func:`lifcore.camera.pixels_to_plane`). On the
edge it is recomputed every frame from the live pose; a pose error therefore moves
the BEV features and the projected 2D centres alike.

Normalised coordinates follow ``torch.nn.functional.grid_sample(align_corners=False)``
and ONNX GridSample: −1 and +1 are the outer edges of the image, so
``g = (u + 0.5) / W * 2 − 1`` (u a pixel coordinate, pixel centres at integers) — the
same for a feature map of any stride that tiles the image exactly.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lifcore.bev_grid import BevGrid
from lifcore.camera import Camera, in_image

F32 = NDArray[np.float32]

DEFAULT_HEIGHTS_M: tuple[float, ...] = (0.0, 1.5)


def bev_sampling_grid(
    cameras: Sequence[Camera],
    grid: BevGrid,
    origin_xy_world_m: NDArray[np.float64],
    heights_m: Sequence[float] = DEFAULT_HEIGHTS_M,
) -> tuple[F32, F32]:
    """Sampling grids and validity of every BEV cell centre, at each height, in each camera.

    ``origin_xy_world_m`` is the BEV frame's origin (the UAV's ground point) in the world.
    Returns ``grid_norm`` (N_cam, D·H, W, 2) float32 — the D heights stacked along the
    rows, as grid_sample wants a 4-D grid — and ``valid`` (N_cam, D, H, W) float32,
    1 where the point is in front of the camera and inside its image. Cameras must all
    have the size the network sees (use :meth:`Camera.resized`).
    """
    centres = grid.cell_centers_xy() + np.asarray(origin_xy_world_m, dtype=np.float64)[:2]
    H, W = grid.shape
    D = len(heights_m)
    pts = np.empty((D, H, W, 3))
    pts[..., :2] = centres[None]
    pts[..., 2] = np.asarray(heights_m, dtype=np.float64)[:, None, None]
    g = np.empty((len(cameras), D * H, W, 2), dtype=np.float32)
    valid = np.empty((len(cameras), D, H, W), dtype=np.float32)
    for i, cam in enumerate(cameras):
        uv, z = cam.project(pts)
        ok = in_image(uv, z, cam.width_px, cam.height_px)
        gx = (uv[..., 0] + 0.5) / cam.width_px * 2.0 - 1.0
        gy = (uv[..., 1] + 0.5) / cam.height_px * 2.0 - 1.0
        # invalid points go far outside so grid_sample's zero padding returns 0 there
        gx = np.where(ok, gx, -2.0)
        gy = np.where(ok, gy, -2.0)
        g[i] = np.stack([gx, gy], axis=-1).reshape(D * H, W, 2)
        valid[i] = ok
    return g, valid


VIEW_FEATURE_STRIDE = 4  # the image features the view transform samples are at 1/4 of the input size


def atlas_height(n_cameras: int, feat_height: int) -> int:
    """Rows of the camera atlas: each camera's feature map followed by one zero row."""
    return n_cameras * (feat_height + 1)


def slot_sampling(grid_norm: F32, valid: F32, feat_height: int) -> tuple[F32, F32]:
    """Per-camera sampling grids -> one grid into the camera atlas with S slots per (height, cell).

    The network stacks the N cameras' feature maps (each ``feat_height`` rows) into one
    image, the *atlas*, with a zero row after each camera, so a bilinear tap past a
    camera's last row reads zero exactly as grid_sample's zero padding would. Each
    (height, cell) gets S = the most cameras any of them is seen by (3 for the UAV3D
    rig against 5 cameras): one GridSample over S slots instead of N cameras.

    ``grid_norm`` (N, D·H, W, 2) and ``valid`` (N, D, H, W) are
    :func:`bev_sampling_grid`'s. Returns ``slot_grid`` (S·D·H, W, 2) — slot-major, then
    height, then row; unused slots at (−2, −2), outside the atlas — and ``count``
    (D, H, W), the cameras seeing each (height, cell). Sum of the slots / max(count, 1)
    is the mean over the cameras that see the point, the same number as sampling each
    camera and averaging.
    """
    N, D, H, W = valid.shape
    if grid_norm.shape != (N, D * H, W, 2):
        raise ValueError(f"grid of shape {grid_norm.shape} does not match valid {valid.shape}")
    ok = (valid > 0.5).reshape(N, -1)
    count = ok.sum(axis=0)
    S = max(1, int(count.max()))
    slot = np.cumsum(ok, axis=0) - 1  # a seeing camera's slot: how many lower-index cameras see the point too
    rows = atlas_height(N, feat_height)
    g = grid_norm.reshape(N, -1, 2)
    out = np.full((S, D * H * W, 2), -2.0, dtype=np.float32)
    for k in range(N):  # N = 5: a loop over cameras, vectorised over points
        pts = np.flatnonzero(ok[k])
        out[slot[k, pts], pts, 0] = g[k, pts, 0]
        out[slot[k, pts], pts, 1] = (k * (feat_height + 1) + (g[k, pts, 1] + 1.0) * 0.5 * feat_height) / rows * 2 - 1
    return out.reshape(S * D * H, W, 2), count.reshape(D, H, W).astype(np.float32)


def stack_slot_grids(slot_grids: Sequence[F32]) -> F32:
    """Slot grids of a batch (each (S_b·D·H, W, 2)) -> (B, S·D·H, W, 2) with S the largest S_b.

    Slots are the outer dimension, so the extra slots of a shorter grid go at its end, unused.
    """
    rows = max(g.shape[0] for g in slot_grids)
    out = np.full((len(slot_grids), rows, *slot_grids[0].shape[1:]), -2.0, dtype=np.float32)
    for b, g in enumerate(slot_grids):
        out[b, : g.shape[0]] = g
    return out
