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

import functools
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lifcore.bev_grid import BevGrid
from lifcore.camera import Camera
from lifcore.transforms import invert_transform

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

DEFAULT_HEIGHTS_M: tuple[float, ...] = (0.0, 1.5)


@functools.lru_cache(maxsize=8)
def bev_axes_m(grid: BevGrid) -> tuple[F64, F64]:
    """BEV-frame x of every column's cell centres (W,) and y of every row's (H,), metres (read-only, cached)."""
    xy = grid.cell_centers_xy()
    x, y = xy[0, :, 0].copy(), xy[:, 0, 1].copy()
    x.flags.writeable = y.flags.writeable = False
    return x, y


def normalised_projections(cameras: Sequence[Camera], origin_xy_world_m: NDArray[np.float64]) -> F64:
    """(N, 3, 4) matrices taking homogeneous BEV-frame points to (gx·z, gy·z, z) in each camera.

    z is the optical depth and (gx, gy) grid_sample's normalised coordinates,
    ``g = (u + 0.5) / W * 2 − 1``: the pinhole projection, the BEV frame's offset from the world
    (``origin_xy_world_m``) and the normalisation, folded into one small matrix per camera.
    """
    bev_to_world = np.eye(4)
    bev_to_world[:2, 3] = np.asarray(origin_xy_world_m, dtype=np.float64)[:2]
    out = np.empty((len(cameras), 3, 4))
    for i, cam in enumerate(cameras):  # 3x4 matrices, one per camera: the per-point work is one product below
        norm = np.array([[2.0 / cam.width_px, 0.0, 1.0 / cam.width_px - 1.0],
                         [0.0, 2.0 / cam.height_px, 1.0 / cam.height_px - 1.0],
                         [0.0, 0.0, 1.0]])
        out[i] = norm @ np.asarray(cam.K, dtype=np.float64) @ (invert_transform(cam.world_from_cam) @ bev_to_world)[:3]
    return out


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
    1 where the point is in front of the camera and inside its image (u in [−0.5, W − 0.5),
    v in [−0.5, H − 0.5), i.e. g in [−1, 1)). Cameras must all have the size the network sees
    (use :meth:`Camera.resized`).

    The BEV points are fixed per grid (:func:`bev_axes_m`); the pose, K and the mounts enter as one
    3x4 matrix per camera (:func:`normalised_projections`), applied to every camera's points at once,
    a block of BEV rows at a time, then one division.
    """
    H, W = grid.shape
    D = len(heights_m)
    N = len(cameras)
    M = normalised_projections(cameras, origin_xy_world_m)  # (N, 3, 4) acting on (x, y, z, 1)
    x, y = bev_axes_m(grid)
    # M @ (x, y, z, 1) is separable: x along the columns, y along the rows, z per height (no BLAS call with
    # inner size 4, which is slower than this)
    along_x = M[:, :, 0, None, None] * x  # (N, 3, 1, W)
    along_rows = (M[:, :, 1, None, None] * y + (M[:, :, 2, None] * np.asarray(heights_m, np.float64)
                                                  + M[:, :, 3, None])[..., None]).reshape(N, 3, D * H, 1)
    g = np.empty((N, D * H, W, 2), dtype=np.float32)
    valid = np.empty((N, D * H, W), dtype=np.float32)
    block = np.empty((N, 2, GRID_BLOCK_ROWS, W), dtype=np.float32)
    for a in range(0, D * H, GRID_BLOCK_ROWS):  # blocks of rows, every camera at once: temporaries stay in cache
        b = min(a + GRID_BLOCK_ROWS, D * H)
        proj = along_x + along_rows[:, :, a:b]  # (N, 3, rows, W): (gx·z, gy·z, z)
        z = proj[:, 2]
        # in front of the camera and g in [-1, 1): compared before the division, in float64
        ok = (z > 0) & (proj[:, 0] >= -z) & (proj[:, 0] < z) & (proj[:, 1] >= -z) & (proj[:, 1] < z)
        gb = block[:, :, : b - a]
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(proj[:, :2], z[:, None], out=gb, casting="same_kind")
        # invalid points go far outside so grid_sample's zero padding returns 0 there
        np.copyto(gb, np.float32(-2.0), where=~ok[:, None])
        g[:, a:b, :, 0] = gb[:, 0]
        g[:, a:b, :, 1] = gb[:, 1]
        valid[:, a:b] = ok
    return g, valid.reshape(N, D, H, W)


GRID_BLOCK_ROWS = 32  # BEV rows per pass of bev_sampling_grid (5 cameras x 32 x 128 points: ~0.5 MiB float64)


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
    P = D * H * W
    ok = (valid > 0.5).reshape(N, P)
    if N <= 8:  # a point's seeing cameras as the bits of one byte, its slots' cameras read from a table
        bit = (1 << np.arange(N)).astype(np.uint8)[:, None]
        seen_by = (ok.view(np.uint8) * bit).sum(axis=0, dtype=np.uint8)  # bit k: camera k sees the point
        cam_of_slot, n_seen = _slot_tables(N)
        count = np.take(n_seen, seen_by)
        S = max(1, int(count.max()))
        slot_cams = np.take(cam_of_slot[:S], seen_by, axis=1)  # (S, P): the j-th camera that sees the point
    else:  # the j-th seeing camera = the number of cameras with at most j seeing cameras up to them
        seen_upto = np.cumsum(ok, axis=0)
        count = seen_upto[-1]
        S = max(1, int(count.max()))
        slot_cams = np.minimum((seen_upto[None] <= np.arange(S)[:, None, None]).sum(axis=1), N - 1)
    rows = atlas_height(N, feat_height)
    # one float64 per (camera, point): both float32 coordinates, so a gather moves them together
    g = np.ascontiguousarray(grid_norm, dtype=np.float32).reshape(N * P, 2).view(np.float64).reshape(N * P)
    points = np.arange(P)
    out = np.empty((S, P, 2), dtype=np.float32)
    for j in range(S):  # S <= N slots, each vectorised over all points and cameras
        cam = slot_cams[j]  # any camera where fewer than j + 1 see the point (overwritten below)
        gj = np.take(g, cam * P + points).view(np.float32).reshape(P, 2)
        # the camera's rows of the atlas, in float32 (the arithmetic the network's grid has always had)
        gy = (cam * (feat_height + 1)).astype(np.float32) + (gj[:, 1] + np.float32(1.0)) * np.float32(0.5) \
            * np.float32(feat_height)
        gj[:, 1] = gy / np.float32(rows) * np.float32(2) - np.float32(1)
        gj[count <= j] = -2.0  # unused slot: outside the atlas
        out[j] = gj
    return out.reshape(S * D * H, W, 2), count.reshape(D, H, W).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _slot_tables(n_cameras: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For every bit pattern of seeing cameras (bit k = camera k): the camera in each slot (n_cameras, 2**n)
    -- the slot-th set bit, 0 past the last -- and the number of set bits (2**n,)."""
    patterns = np.arange(2**n_cameras)
    bits = (patterns[None, :] >> np.arange(n_cameras)[:, None]) & 1  # (n, 2**n)
    cs = np.cumsum(bits, axis=0)
    cam = np.zeros((n_cameras, 2**n_cameras), dtype=np.int64)
    for j in range(n_cameras):
        has = cs[-1] > j
        cam[j, has] = np.argmax(cs[:, has] > j, axis=0)
    cam.flags.writeable = False
    n_seen = cs[-1].astype(np.int64)
    n_seen.flags.writeable = False
    return cam, n_seen


def stack_slot_grids(slot_grids: Sequence[F32]) -> F32:
    """Slot grids of a batch (each (S_b·D·H, W, 2)) -> (B, S·D·H, W, 2) with S the largest S_b.

    Slots are the outer dimension, so the extra slots of a shorter grid go at its end, unused.
    """
    rows = max(g.shape[0] for g in slot_grids)
    out = np.full((len(slot_grids), rows, *slot_grids[0].shape[1:]), -2.0, dtype=np.float32)
    for b, g in enumerate(slot_grids):
        out[b, : g.shape[0]] = g
    return out
