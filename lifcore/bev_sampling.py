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


def visible_points(
    cameras: Sequence[Camera],
    grid: BevGrid,
    origin_xy_world_m: NDArray[np.float64],
    heights_m: Sequence[float] = DEFAULT_HEIGHTS_M,
) -> tuple[NDArray[np.int64], NDArray[np.int64], F32]:
    """Every (camera, BEV point) pair where the point is in front of the camera and inside its image.

    Points are numbered ``(height·H + row)·W + column`` (the D heights stacked along the rows, as in
    :func:`bev_sampling_grid`). Returns ``cam`` (K,), ``point`` (K,) — camera-major, then point order — and
    ``g`` (K, 2) float32, each pair's grid_sample coordinates.

    The BEV points are fixed per grid (:func:`bev_axes_m`); the pose, K and the mounts enter as one 3x4
    matrix per camera (:func:`normalised_projections`). The tests (in front, g in [-1, 1)) are linear in x
    along a BEV row, so each (camera, row) sees an interval of columns: that interval, widened, is found per
    row, and only its points are projected and tested exactly (float64, before the division) — the pairs
    and values are those of testing every point, about a third of the work for a 5-camera ring.
    """
    H, W = grid.shape
    DH, N = len(heights_m) * H, len(cameras)
    M = normalised_projections(cameras, origin_xy_world_m)  # (N, 3, 4) acting on (x, y, z, 1)
    x, y = bev_axes_m(grid)
    # M @ (x, y, z, 1) is separable: x along the columns, y along the rows, z per height; each of
    # (gx·z, gy·z, z) as one flat array over (camera, column) and one over (camera, row)
    along_x = np.ascontiguousarray((M[:, :, 0, None] * x).transpose(1, 0, 2)).reshape(3, N * W)
    along_rows = (M[:, :, 1, None, None] * y + (M[:, :, 2, None] * np.asarray(heights_m, np.float64)
                                                  + M[:, :, 3, None])[..., None]).reshape(N, 3, DH)
    lo, hi = _visible_columns(M[:, :, 0], along_rows, x)
    along_rows = np.ascontiguousarray(along_rows.transpose(1, 0, 2)).reshape(3, N * DH)
    n_cand = np.maximum(hi - lo, 0).ravel()  # (N·DH,) candidate columns of each (camera, row), from lo on
    # every candidate's offsets, as one repeat per array: k - (first k of its row) + lo = its column
    first = np.cumsum(n_cand) - n_cand
    k = np.arange(int(n_cand.sum()))
    cams, rows = np.divmod(np.arange(N * DH), DH)
    col0 = lo.ravel() - first
    at_x = k + np.repeat(cams * W + col0, n_cand)  # (camera, column) of each candidate
    # (gx·z, gy·z, z): the same sums as the full (camera, row, column) product, so the same bits
    p0, p1, z = (np.take(along_x[c], at_x, mode="clip") + np.repeat(along_rows[c], n_cand) for c in range(3))
    # in front of the camera and g in [-1, 1): compared before the division, in float64
    ok = (z > 0) & (p0 >= -z) & (p0 < z) & (p1 >= -z) & (p1 < z)
    g = np.empty((len(k), 2), dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(p0, z, out=g[:, 0], casting="same_kind")
        np.divide(p1, z, out=g[:, 1], casting="same_kind")
    point = k + np.repeat(rows * W + col0, n_cand)
    return np.repeat(cams, n_cand)[ok], point[ok], g[ok]


def _visible_columns(m_x: F64, along_rows: F64, x: F64) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """[lo, hi) columns of each (camera, row) (N, DH) holding every point :func:`visible_points` accepts.

    ``m_x`` (N, 3) is each camera's x column of its projection, ``along_rows`` (N, 3, DH) the rest of each row's
    (gx·z, gy·z, z), ``x`` the columns' x (ascending). Each test is ``a·x + b >= 0`` (or > 0) along a row; it is
    solved with a slack far above the rounding of the exact test, and the interval widened by a column, so
    the interval can only hold more points than pass, never fewer.
    """
    # the five tests at once, (5, N, DH): z, z + gx·z, z - gx·z, z + gy·z, z - gy·z along a row = a·x + b
    sign = np.array([0.0, 1.0, -1.0, 1.0, -1.0])[:, None]
    which = [0, 0, 0, 1, 1]  # the coordinate each test adds (times sign; none for the first)
    a = (m_x[None, :, 2] + sign * m_x[:, which].T)[..., None]
    b = along_rows[None, :, 2] + sign[..., None] * along_rows[:, which].transpose(1, 0, 2)
    x_abs = float(np.max(np.abs(x), initial=0.0))
    # far above the rounding of the exact test's sums (each term's magnitude, not the sum's: they may cancel)
    slack = 1e-9 * ((np.abs(m_x[None, :, 2]) + np.abs(sign * m_x[:, which].T))[..., None] * x_abs
                    + np.abs(along_rows[None, :, 2]) + np.abs(b - along_rows[None, :, 2])) + 1e-300
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = (-b - slack) / a  # where a·x + b = -slack
    rising, falling = a > 0, a < 0
    rising, falling = np.broadcast_to(rising, t.shape), np.broadcast_to(falling, t.shape)
    lo = np.max(np.where(rising, np.searchsorted(x, np.where(rising, t, -np.inf).ravel()).reshape(t.shape) - 1, 0),
                axis=0)
    hi = np.min(np.where(falling, np.searchsorted(x, np.where(falling, t, np.inf).ravel(), "right").reshape(t.shape)
                         + 1, len(x)), axis=0)
    hi = np.where(np.any(~(rising | falling) & ~(b >= -slack), axis=0), 0, hi)  # a = 0 (or NaN): all in or out
    return np.clip(lo, 0, len(x)), np.clip(hi, 0, len(x))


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
    v in [−0.5, H − 0.5), i.e. g in [−1, 1)); invalid points at (−2, −2), far outside, so
    grid_sample's zero padding returns 0 there. Cameras must all have the size the network sees
    (use :meth:`Camera.resized`). The pairs are :func:`visible_points`' (what training stores; the
    edge goes straight to the slots, :func:`bev_slot_grid`).
    """
    H, W = grid.shape
    D, N = len(heights_m), len(cameras)
    cam, point, gk = visible_points(cameras, grid, origin_xy_world_m, heights_m)
    at = cam * (D * H * W) + point
    g = np.full((N, D * H * W, 2), -2.0, dtype=np.float32)
    g.reshape(-1).view(np.float64)[at] = gk.reshape(-1).view(np.float64)  # both coordinates in one scatter
    valid = np.zeros((N, D * H * W), dtype=np.float32)
    valid.reshape(-1)[at] = 1.0
    return g.reshape(N, D * H, W, 2), valid.reshape(N, D, H, W)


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
    at = np.flatnonzero(valid.reshape(N * P) > 0.5)  # camera-major, then point order
    cam, point = np.divmod(at, P)
    # one float64 per (camera, point): both float32 coordinates, so a gather moves them together
    g = np.ascontiguousarray(grid_norm, dtype=np.float32).reshape(N * P * 2).view(np.float64)[at]
    slot_grid, count = _fill_slots(cam, point, g.view(np.float32).reshape(-1, 2), N, P, feat_height)
    return slot_grid.reshape(-1, W, 2), count.reshape(D, H, W)


def bev_slot_grid(
    cameras: Sequence[Camera],
    grid: BevGrid,
    origin_xy_world_m: NDArray[np.float64],
    feat_height: int,
    heights_m: Sequence[float] = DEFAULT_HEIGHTS_M,
) -> tuple[F32, F32]:
    """:func:`slot_sampling` of :func:`bev_sampling_grid`, without the dense per-camera grids between them:
    the same ``slot_grid`` (S·D·H, W, 2) and ``count`` (D, H, W), to the bit (the edge's per-frame geometry)."""
    H, W = grid.shape
    P = len(heights_m) * H * W
    cam, point, g = visible_points(cameras, grid, origin_xy_world_m, heights_m)
    slot_grid, count = _fill_slots(cam, point, g, len(cameras), P, feat_height)
    return slot_grid.reshape(-1, W, 2), count.reshape(len(heights_m), H, W)


def _fill_slots(cam: NDArray[np.int64], point: NDArray[np.int64], g: F32, n_cameras: int, n_points: int,
                feat_height: int) -> tuple[F32, F32]:
    """(camera, point) pairs (camera-major, each camera's points distinct) with their grid coordinates ``g``
    (K, 2) -> the atlas grid (S, n_points, 2) and the cameras seeing each point (n_points,) float32.

    A pair's slot is the number of lower-numbered cameras that see its point (the j-th seeing camera in
    slot j), counted camera by camera (one pass over each camera's own points).
    """
    seen = np.zeros(n_points, dtype=np.int64)
    slot = np.empty(len(cam), dtype=np.int64)
    bounds = np.searchsorted(cam, np.arange(n_cameras + 1))
    for k in range(n_cameras):
        a, b = bounds[k], bounds[k + 1]
        pts = point[a:b]
        slot[a:b] = seen[pts]
        seen[pts] += 1
    S = max(1, int(seen.max(initial=0)))
    rows = atlas_height(n_cameras, feat_height)
    # the camera's rows of the atlas, in float32 (the arithmetic the network's grid has always had)
    gy = (cam * (feat_height + 1)).astype(np.float32) + (g[:, 1] + np.float32(1.0)) * np.float32(0.5) \
        * np.float32(feat_height)
    both = np.empty((len(cam), 2), dtype=np.float32)
    both[:, 0] = g[:, 0]
    both[:, 1] = gy / np.float32(rows) * np.float32(2) - np.float32(1)
    out = np.full((S, n_points, 2), -2.0, dtype=np.float32)  # unused slots: outside the atlas
    # one float64 per (slot, point): both float32 coordinates, so one scatter moves them together
    out.reshape(-1).view(np.float64)[slot * n_points + point] = both.reshape(-1).view(np.float64)
    return out, seen.astype(np.float32)


def stack_slot_grids(slot_grids: Sequence[F32]) -> F32:
    """Slot grids of a batch (each (S_b·D·H, W, 2)) -> (B, S·D·H, W, 2) with S the largest S_b.

    Slots are the outer dimension, so the extra slots of a shorter grid go at its end, unused.
    """
    rows = max(g.shape[0] for g in slot_grids)
    out = np.full((len(slot_grids), rows, *slot_grids[0].shape[1:]), -2.0, dtype=np.float32)
    for b, g in enumerate(slot_grids):
        out[b, : g.shape[0]] = g
    return out
