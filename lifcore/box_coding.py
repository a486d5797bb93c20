"""CenterHead box coding on the BEV grid: targets for training, decoding for the edge.

One implementation for both sides (no train/serve skew). Per cell the head predicts

==========  ========  ====================================================
channel     count     meaning (target at the box's centre cell)
==========  ========  ====================================================
heatmap     1         Gaussian peak at the centre cell (CenterNet radius)
offset      2         sub-cell centre (dx, dy) in cells, in [0, 1): x = x_min + (col + dx) cell_m
z           1         geometric centre height, metres
log size    3         log(l), log(w), log(h), metres
yaw axis    2         sin(2 yaw), cos(2 yaw): the heading's axis, the same after a 180° turn
direction   1         logit of "the heading points into the half-plane of DIR_NORMAL_RAD"
==========  ========  ====================================================

Regression channels are ordered as :data:`REG_CHANNELS` (9 in all). Why the yaw is split:
seen from 65 m a car is nearly symmetric front to back (its windscreen is 2-3 px at
400 px), and a regressed (sin, cos) of an ambiguous car averages to a random angle. The
axis is learnt without that ambiguity, and a separate direction bin (SECOND's trick) says
which end is the front: a wrong bin costs π, a right one leaves only the axis error. The
bin's border is the diagonal at DIR_NORMAL_RAD ± 90° (−45° and 135°), away from the
road grid's headings (0°, ±90°, 180°), so a car on a road never sits on the border.

Decoding takes every cell at or above a score threshold as a candidate (best first, at most
``MAX_CANDIDATES_PER_BOX`` x ``k``), rebuilds each candidate's box in the BEV frame from its own
regression, and keeps the top ``k`` of a circle NMS on the rebuilt centres (``DECODE_NMS_RADIUS_M``).
Why not CenterNet's 3x3 max-pool: at 1.6 m cells two cars parked side by side (~2.5 m apart) have adjacent
centre cells, and the max-pool keeps only the higher one; each cell's regression says where its own car's
centre is, so the NMS on centres keeps both (issue 13: every BEV row of the val table gains, LIF full
0.540 -> 0.618 mAP with the same weights).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lifcore.bev_grid import BevGrid
from lifcore.boxes import BOX_DIM, YAW, H, L, W, Z, as_boxes
from lifcore.merge import circle_nms

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

REG_CHANNELS: tuple[str, ...] = ("dx", "dy", "z", "log_l", "log_w", "log_h", "sin_2yaw", "cos_2yaw", "dir")
N_REG = len(REG_CHANNELS)
DIR_CHANNEL = REG_CHANNELS.index("dir")  # a logit (classification), not an L1 target
DIR_NORMAL_RAD = np.pi / 4  # direction bin 1: the heading's component along this direction is >= 0


def yaw_axis_dir(yaw_rad: F64) -> tuple[F64, F64, F64]:
    """Yaw -> (sin 2 yaw, cos 2 yaw, direction bin in {0, 1}); inverse of :func:`yaw_from_axis_dir`."""
    y = np.asarray(yaw_rad, dtype=np.float64)
    d = (np.cos(y - DIR_NORMAL_RAD) >= 0).astype(np.float64)
    return np.sin(2 * y), np.cos(2 * y), d


def yaw_from_axis_dir(sin_2yaw: F64, cos_2yaw: F64, dir_logit: F64) -> F64:
    """The heading from its axis and direction logit (> 0: bin 1), in [-π, π).

    The rule is strict so that the 0/1 training targets themselves decode to their own bin (perfect
    targets decode to the boxes they came from); a trained logit of exactly 0 is a coin toss anyway.
    """
    axis = 0.5 * np.arctan2(np.asarray(sin_2yaw, np.float64), np.asarray(cos_2yaw, np.float64))
    # the axis's representative in bin 1 ([DIR_NORMAL − 90°, DIR_NORMAL + 90°)), then flipped for bin 0
    lo = DIR_NORMAL_RAD - np.pi / 2
    a1 = np.mod(axis - lo, np.pi) + lo
    yaw = np.where(np.asarray(dir_logit) > 0, a1, a1 + np.pi)
    return np.mod(yaw + np.pi, 2 * np.pi) - np.pi


def gaussian_radius_cells(length_cells: float, width_cells: float, min_overlap: float = 0.1) -> float:
    """CenterNet's radius (cells) such that a corner shifted by it keeps IoU >= min_overlap."""
    h, w = length_cells, width_cells
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return float(min(r1, r2, r3))


def _splat_gaussian(heat: F32, row: int, col: int, radius: int) -> None:
    """Max a Gaussian peak of value 1 at (row, col) into ``heat`` in place (CenterNet's draw)."""
    sigma = (2 * radius + 1) / 6.0
    r0, r1 = max(0, row - radius), min(heat.shape[0], row + radius + 1)
    c0, c1 = max(0, col - radius), min(heat.shape[1], col + radius + 1)
    ys, xs = np.mgrid[r0:r1, c0:c1]
    g = np.exp(-((ys - row) ** 2 + (xs - col) ** 2) / (2 * sigma * sigma)).astype(np.float32)
    heat[r0:r1, c0:c1] = np.maximum(heat[r0:r1, c0:c1], g)


DECODE_NMS_RADIUS_M = 1.2  # rebuilt centres closer than this are one car (two parked cars lie ~2.5 m apart)
MAX_CANDIDATES_PER_BOX = 4  # candidate cells per box kept (the cells around a peak are candidates too)


def _candidates(heatmap: F32, score_threshold: float, k: int) -> tuple[NDArray[np.int64], NDArray[np.int64], F64]:
    """(rows, cols, scores) of the cells at or above the threshold, best ``k`` first (ties row-major)."""
    rows, cols = np.nonzero(heatmap >= score_threshold)
    scores = heatmap[rows, cols].astype(np.float64)
    order = np.argsort(-scores, kind="stable")[:k]
    return rows[order], cols[order], scores[order]


def encode_targets(
    boxes_bev: F64, grid: BevGrid, min_radius_cells: int = 2
) -> tuple[F32, NDArray[np.int64], F32]:
    """Training targets for boxes in the BEV frame.

    Returns ``heatmap`` (H, W) float32 in [0, 1], ``centre_cells`` (M, 2) int (row, col)
    of the boxes inside the grid, and ``reg`` (M, 9) float32 regression targets at those
    cells. Boxes outside the grid are dropped; two boxes in one cell both keep their
    rows (the loss sees both; the peak is shared).
    """
    b = as_boxes(boxes_bev)
    heat = np.zeros(grid.shape, dtype=np.float32)
    rc_f = grid.xy_to_cell_float(b[:, :2])
    rc, inside = grid.xy_to_cell(b[:, :2])
    b, rc_f, rc = b[inside], rc_f[inside], rc[inside]
    for (row, col), box in zip(rc, b, strict=True):
        r = max(min_radius_cells, int(gaussian_radius_cells(box[L] / grid.cell_m, box[W] / grid.cell_m)))
        _splat_gaussian(heat, int(row), int(col), r)
    reg = np.zeros((len(b), N_REG), dtype=np.float32)
    reg[:, 0] = rc_f[:, 1] - rc[:, 1]
    reg[:, 1] = rc_f[:, 0] - rc[:, 0]
    reg[:, 2] = b[:, Z]
    reg[:, 3:6] = np.log(b[:, [L, W, H]])
    reg[:, 6], reg[:, 7], reg[:, DIR_CHANNEL] = yaw_axis_dir(b[:, YAW])
    return heat, rc, reg


def local_maxima(heatmap: F32) -> NDArray[np.bool_]:
    """Cells that equal the maximum of their 3x3 neighbourhood (CenterNet max-pool NMS), of an (H, W) map or of
    each map of a stack (..., H, W).

    The 3x3 maximum is separable (rows, then columns: 4 ``np.maximum`` instead of a stack of 9 shifted
    copies), exact like any maximum; outside the map counts as −inf.
    """
    h = np.asarray(heatmap, dtype=np.float32)
    if h.ndim < 2:
        raise ValueError(f"heatmap of shape {h.shape}; expected (H, W) or (..., H, W)")
    pad = np.pad(h, [(0, 0)] * (h.ndim - 2) + [(1, 1), (1, 1)], mode="constant", constant_values=-np.inf)
    rows = np.maximum(np.maximum(pad[..., :-2], pad[..., 1:-1]), pad[..., 2:])
    neigh = np.maximum(np.maximum(rows[..., :-2, :], rows[..., 1:-1, :]), rows[..., 2:, :])
    return h >= neigh


def decode_candidates(
    heatmap: F32, reg: F32, grid: BevGrid, score_threshold: float = 0.1,
    max_candidates: int = MAX_CANDIDATES_PER_BOX * 500
) -> tuple[F64, F64]:
    """Every candidate cell's box (M, 7) in the BEV frame from its own regression, and its score (M,), best first:
    what :func:`decode` runs its circle NMS on. Shapes as :func:`decode`."""
    hm = np.asarray(heatmap, dtype=np.float32)
    rg = np.asarray(reg, dtype=np.float32)
    if hm.shape != grid.shape or rg.shape != (N_REG, *grid.shape):
        raise ValueError(f"head outputs {hm.shape}, {rg.shape} do not match the grid {grid.shape}")
    rows, cols, scores = _candidates(hm, score_threshold, max_candidates)
    v = rg[:, rows, cols].astype(np.float64)
    out = np.zeros((len(rows), BOX_DIM))
    out[:, :2] = grid.cell_to_xy(np.stack([rows + v[1], cols + v[0]], axis=-1))
    out[:, Z] = v[2]
    out[:, L : H + 1] = np.exp(np.clip(v[3:6].T, -5.0, 5.0))
    out[:, YAW] = yaw_from_axis_dir(v[6], v[7], v[DIR_CHANNEL])
    return out, scores


def decode(
    heatmap: F32, reg: F32, grid: BevGrid, score_threshold: float = 0.1, max_boxes: int = 500
) -> tuple[F64, F64]:
    """Head outputs -> boxes (M, 7) in the BEV frame and scores (M,), best first: the candidates
    (:func:`decode_candidates`, at most ``MAX_CANDIDATES_PER_BOX`` x ``max_boxes``) through a circle NMS of
    radius ``DECODE_NMS_RADIUS_M`` on their centres, the best ``max_boxes`` kept (module docstring).

    ``heatmap`` is (H, W) after the sigmoid; ``reg`` is (9, H, W) in REG_CHANNELS order.
    """
    out, scores = decode_candidates(heatmap, reg, grid, score_threshold, MAX_CANDIDATES_PER_BOX * max_boxes)
    keep = circle_nms(out, scores, DECODE_NMS_RADIUS_M)[:max_boxes]  # best first, as the candidates
    return out[keep], scores[keep]


# --- the 2D head (per camera, CenterNet on the stride-8 feature map) ---------------
#
# A car's 2D target is the projection of the point (x, y, CAR_HEIGHT_PRIOR_M) of its
# box — the roof centre that a camera looking down sees — so that the projector
# (ray ∩ plane z = 1.5 m) inverts it exactly. Channels: heatmap; dx, dy (sub-cell
# position in feature cells, in [0, 1)); log w, log h of the projected box's 2D
# extent in input pixels. ``u = (col + dx) * stride - 0.5`` (pixel centres at integers).

REG2D_CHANNELS: tuple[str, ...] = ("dx", "dy", "log_w", "log_h")


def encode_targets_2d(
    centers_uv: F64, sizes_wh_px: F64, feat_hw: tuple[int, int], stride: int, min_radius_cells: int = 1
) -> tuple[F32, NDArray[np.int64], F32]:
    """2D targets: heatmap (h, w), centre cells (K, 2) (row, col) and reg (K, 4) for points inside."""
    uv = np.asarray(centers_uv, dtype=np.float64).reshape(-1, 2)
    wh = np.asarray(sizes_wh_px, dtype=np.float64).reshape(-1, 2)
    fh, fw = feat_hw
    pos = (uv + 0.5) / stride  # continuous (x, y) in feature cells, corner convention
    cell = np.floor(pos).astype(np.int64)
    inside = (cell[:, 0] >= 0) & (cell[:, 0] < fw) & (cell[:, 1] >= 0) & (cell[:, 1] < fh) & (wh > 0).all(axis=1)
    pos, cell, wh = pos[inside], cell[inside], wh[inside]
    heat = np.zeros((fh, fw), dtype=np.float32)
    for (c, r), (w, h) in zip(cell, wh, strict=True):
        rad = max(min_radius_cells, int(gaussian_radius_cells(h / stride, w / stride)))
        _splat_gaussian(heat, int(r), int(c), rad)
    reg = np.zeros((len(cell), 4), dtype=np.float32)
    reg[:, 0:2] = pos - cell
    reg[:, 2:4] = np.log(wh)
    return heat, cell[:, ::-1].copy(), reg


def decode_2d(
    heatmap: F32, reg: F32, stride: int, score_threshold: float = 0.2, max_dets: int = 100
) -> F64:
    """2D head outputs of one camera -> (K, 5) detections [u, v, w, h, score] in input pixels."""
    hm = np.asarray(heatmap, dtype=np.float32)
    rg = np.asarray(reg, dtype=np.float32)
    if hm.ndim != 2 or rg.shape != (4, *hm.shape):
        raise ValueError(f"2D head outputs {hm.shape}, {rg.shape} do not match")
    return decode_2d_cameras(hm[None], rg[None], stride, score_threshold, max_dets)[1]


def decode_2d_cameras(
    heatmaps: F32, reg: F32, stride: int, score_threshold: float = 0.2, max_dets: int = 100
) -> tuple[NDArray[np.int64], F64]:
    """The 2D head outputs of N cameras at once: heatmaps (N, h, w), reg (N, 4, h, w) -> (camera (K,),
    detections (K, 5) [u, v, w, h, score] in input pixels), camera by camera and best first within each
    camera, at most ``max_dets`` per camera: the rows :func:`decode_2d` gives each camera, concatenated.
    Equal scores keep row-major order, as a stable sort of each camera's peaks does.
    """
    hm = np.asarray(heatmaps, dtype=np.float32)
    rg = np.asarray(reg, dtype=np.float32)
    if hm.ndim != 3 or rg.shape != (hm.shape[0], 4, *hm.shape[1:]):
        raise ValueError(f"2D head outputs {hm.shape}, {rg.shape} do not match (N, h, w) and (N, 4, h, w)")
    cams, rows, cols = np.nonzero(local_maxima(hm) & (hm >= score_threshold))  # camera-major, then row-major
    scores = hm[cams, rows, cols].astype(np.float64)
    order = np.lexsort((-scores, cams))  # stable: per camera best first, ties in row-major order
    cams, rows, cols, scores = cams[order], rows[order], cols[order], scores[order]
    rank = np.arange(len(cams)) - np.searchsorted(cams, cams)  # place within its camera
    keep = rank < max_dets
    cams, rows, cols, scores = cams[keep], rows[keep], cols[keep], scores[keep]
    v = rg[cams, :, rows, cols].T.astype(np.float64)  # (4, K)
    out = np.empty((len(rows), 5))
    out[:, 0] = (cols + v[0]) * stride - 0.5
    out[:, 1] = (rows + v[1]) * stride - 0.5
    out[:, 2:4] = np.exp(np.clip(v[2:4].T, -5.0, 8.0))
    out[:, 4] = scores
    return cams.astype(np.int64), out
