"""The LIF rasterisers: what a UAV received, written into its own BEV grid (numpy only).

Both training (as network inputs) and the edge call these functions, so the
rasters are identical by construction.

**VPE map** (:func:`rasterize_vpe`): received projected 2D centres (BEV metres) with
their 2D confidences -> an (H, W) weight map; the network multiplies it by its
learned vector Q (C) and adds the result to F. Each centre is splatted bilinearly onto
the 4 cell centres around it (weights sum to 1, a centre on a cell centre puts all of
its confidence there), so the map keeps the sub-cell position the head must regress;
a cell takes the **maximum** of the splats that reach it (a duplicate report must not
count twice).

**BoBEV** (:func:`rasterize_boxes`): received 3D boxes -> (C, H, W) channels in one of two
layouts (:data:`BOBEV_LAYOUTS`). ``"paper"`` is the LIF paper's 5 channels (w, h, l, θ, s),
each normalised to about [0, 1] or [-1, 1]:

=======  ==========================  =====================================
channel  value                       why
=======  ==========================  =====================================
w        w / 5 m                     sizes of cars (~2 m) and trucks (<5 m)
h        h / 5 m
l        l / 10 m
θ        yaw / π, in [-1, 1)          the paper's single angle channel
s        score x coverage, [0, 1]    0 means "no box here"
=======  ==========================  =====================================

A box covers the cells its footprint (the rotated rectangle) overlaps; ``s`` is its
score times the covered fraction of the cell (8 x 8 sub-samples per cell), i.e. an
anti-aliased footprint: at 1.6 m cells a car spans ~3 x 1 cells, and the partial
cells at its ends carry where inside the cells it lies — the precision Late fusion
keeps by sending the box itself. Its centre cell is always written (a small box is
never lost between sub-samples). Where boxes overlap, the larger ``s`` owns the cell
and its w, h, l, θ.

``"offset"`` (ours, 10 channels) keeps what the paper's layout loses, so that the fused head
can keep a peer's box instead of re-detecting it from a blurred footprint. Its box channels
(dx … cos) describe the owner's car as all its reports see it: the mean over the boxes reaching
the cell whose centres lie within ``SAME_CAR_M`` of the owner's, weighted by their ``s``, each
heading first turned by π where it disagrees with the owner's (peers' front/back calls differ),
so that two peers' views of one car average their errors:

==========  ===========================  ==============================================
channel     value                        why
==========  ===========================  ==============================================
dx, dy      (box centre − cell centre)   every covered cell points at its box's centre,
            / cell / 2                   so the centre cell is read to the codec's 2 cm
w, h, l     w / 5, h / 5, l / 10         as the paper
sin, cos    sin θ, cos θ                 no jump at ±π (θ/π jumps from 1 to −1)
score       the owner's score            its confidence in its box (dx, dy already say where
                                         the box lies: the coverage would blur the score)
sum         Σ score × coverage           evidence adds up when several peers report
                                         one car, instead of the larger one overwriting
count       boxes covering the cell / 4  how many reports (peers) agree here
==========  ===========================  ==============================================
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.bev_grid import BevGrid
from lifcore.boxes import YAW, H, L, W, X, Y, as_boxes, bev_corners
from lifcore.rotations import wrap_angle

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

BOBEV_CHANNELS: tuple[str, ...] = ("w", "h", "l", "theta", "score")
BOBEV_SCALE = np.array([5.0, 5.0, 10.0, np.pi, 1.0])
BOBEV_LAYOUTS: dict[str, tuple[str, ...]] = {
    "paper": BOBEV_CHANNELS,
    "offset": ("dx", "dy", "w", "h", "l", "sin", "cos", "score", "score_sum", "count"),
}
SAME_CAR_M = 2.0  # reports of one car: centres this close (as Late fusion's NMS radius, lifcore.merge)
COUNT_SCALE = 4.0  # count channel = boxes covering the cell / 4 (5 UAVs: at most 4 peers per car)


def bobev_channels(layout: str) -> int:
    """Number of BoBEV channels of a layout; ValueError naming the layouts for an unknown one."""
    if layout not in BOBEV_LAYOUTS:
        raise ValueError(f"unknown BoBEV layout {layout!r}; choose from {', '.join(BOBEV_LAYOUTS)}")
    return len(BOBEV_LAYOUTS[layout])


def rasterize_vpe(points_xy_bev_m: ArrayLike, confidences: ArrayLike, grid: BevGrid) -> F32:
    """(K, 2) BEV points with (K,) confidences in [0, 1] -> (H, W) float32 weight map."""
    pts = np.asarray(points_xy_bev_m, dtype=np.float64).reshape(-1, 2)
    conf = np.asarray(confidences, dtype=np.float64).reshape(-1)
    if len(pts) != len(conf):
        raise ValueError(f"{len(pts)} points but {len(conf)} confidences")
    out = np.zeros(grid.shape, dtype=np.float32)
    ok = np.all(np.isfinite(pts), axis=1) & np.isfinite(conf)
    pts, conf = pts[ok], np.clip(conf[ok], 0.0, 1.0)
    rc = grid.xy_to_cell_float(pts) - 0.5  # in units where cell centres are integers
    base = np.floor(rc).astype(np.int64)
    frac = rc - base
    for dr in (0, 1):
        for dc in (0, 1):
            w = (frac[:, 0] if dr else 1 - frac[:, 0]) * (frac[:, 1] if dc else 1 - frac[:, 1])
            r, c = base[:, 0] + dr, base[:, 1] + dc
            inside = (r >= 0) & (r < grid.height) & (c >= 0) & (c < grid.width) & (w > 0)
            np.maximum.at(out, (r[inside], c[inside]), (conf[inside] * w[inside]).astype(np.float32))
    return out


SUBSAMPLES = 8  # per cell side, for the covered fraction (0.2 m apart at 1.6 m cells)


CHUNK_SUBSAMPLES = 1 << 22  # sub-samples evaluated at once (bounded memory for any number of boxes)
_BYTE_SUM = np.uint64(0x0101010101010101)  # x * this >> 56: the sum of x's 8 bytes (each 0 or 1 here)


def _windows(corners: F64, grid: BevGrid) -> tuple[NDArray[np.int64], ...]:
    """Each box's window of cells [r0, r1) x [c0, c1), clipped to the grid."""
    lo = grid.xy_to_cell_float(corners.min(axis=1))
    hi = grid.xy_to_cell_float(corners.max(axis=1))
    r0 = np.maximum(0, np.floor(lo[:, 0]).astype(np.int64))
    c0 = np.maximum(0, np.floor(lo[:, 1]).astype(np.int64))
    r1 = np.minimum(grid.height, np.floor(hi[:, 0]).astype(np.int64) + 1)
    c1 = np.minimum(grid.width, np.floor(hi[:, 1]).astype(np.int64) + 1)
    return r0, c0, np.maximum(r1 - r0, 0), np.maximum(c1 - c0, 0)


def _coverage(b: F64, rows: NDArray[np.int64], cols: NDArray[np.int64], grid: BevGrid) -> F64:
    """Covered fraction (M,) of cells (rows, cols) by boxes b (M, 7), one box per cell: the share of the
    cell's SUBSAMPLES x SUBSAMPLES sub-samples inside the box's footprint."""
    n = SUBSAMPLES
    sub = (np.arange(n) + 0.5) / n
    x = grid.x_min_m + (cols[:, None] + sub[None, :]) * grid.cell_m - b[:, X, None]  # (M, n) across the cell
    y = grid.y_min_m + (rows[:, None] + sub[None, :]) * grid.cell_m - b[:, Y, None]  # (M, n) up the cell
    cy, sy = np.cos(b[:, YAW])[:, None], np.sin(b[:, YAW])[:, None]
    # the sub-samples' (along, across) box axes, (M, n rows, n cols), each test done in place in one buffer
    t = np.add((x * cy)[:, None, :], (y * sy)[:, :, None])  # along
    inside = np.abs(t, out=t) <= b[:, L, None, None] / 2
    np.add((-x * sy)[:, None, :], (y * cy)[:, :, None], out=t)  # across
    inside &= np.abs(t, out=t) <= b[:, W, None, None] / 2
    # count the inside sub-samples: a row of 8 booleans is one uint64 of 0/1 bytes, summed by one multiply
    per_row = (inside.view(np.uint8).reshape(len(b), n, n // 8, 8).view(np.uint64)[..., 0] * _BYTE_SUM) >> np.uint64(56)
    return per_row.reshape(len(b), -1).sum(axis=1) / float(n * n)


def _covered_cells(b: F64, sc: F64, grid: BevGrid) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32]]:
    """(flat cell, box index, value = score x coverage as float32) of every cell a box writes.

    Every (box, cell of its window) pair is evaluated once, all boxes together (no padding to the largest
    window), boxes in order of window size and each window row-major: the order the sums downstream add in.
    """
    r0, c0, nr, nc = _windows(bev_corners(b), grid)
    centre_rc, centre_in = grid.xy_to_cell(b[:, :2])
    order = np.argsort(nr * nc, kind="stable")
    order = order[nr[order] * nc[order] > 0]  # a box outside the grid writes nothing
    per_box = nr[order] * nc[order]
    box = np.repeat(order, per_box)  # (M,) the box of every (box, window cell) pair
    local = np.arange(len(box)) - np.repeat(np.cumsum(per_box) - per_box, per_box)
    a, c = np.divmod(local, nc[box])
    rows, cols = r0[box] + a, c0[box] + c
    step = max(1, CHUNK_SUBSAMPLES // SUBSAMPLES**2)
    cov = np.concatenate([np.zeros(0)] + [_coverage(b[box[k:k + step]], rows[k:k + step], cols[k:k + step], grid)
                                          for k in range(0, len(box), step)])  # bounded: len(box) / step chunks
    # the centre cell is always written (a small box is never lost between sub-samples)
    centre = centre_in[box] & (rows == centre_rc[box, 0]) & (cols == centre_rc[box, 1])
    cov[centre] = np.maximum(cov[centre], 1.0 / SUBSAMPLES**2)
    keep = np.flatnonzero(cov)
    return rows[keep] * grid.width + cols[keep], box[keep], (sc[box[keep]] * cov[keep]).astype(np.float32)


def rasterize_boxes(boxes_bev: ArrayLike, scores: ArrayLike, grid: BevGrid, layout: str = "paper") -> F32:
    """(N, 7) BEV boxes with (N,) scores -> (C, H, W) float32 BoBEV raster of ``layout`` (channels above).

    All boxes are rasterised at once; where several reach a cell, the largest ``s`` owns it, and
    of equal ones the first box (the order the boxes were given in). The ``"offset"`` layout's
    ``sum`` and ``count`` add over every box that reaches the cell, its box channels average
    the owner's car over its reports, and its ``score`` is the owner's own score (module docstring).
    """
    n_ch = bobev_channels(layout)
    b = as_boxes(boxes_bev)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(b) != len(s):
        raise ValueError(f"{len(b)} boxes but {len(s)} scores")
    out = np.zeros((n_ch, *grid.shape), dtype=np.float32)
    keep = np.flatnonzero(np.all(np.isfinite(b), axis=1))
    if len(keep) == 0:
        return out
    b = b[keep]
    sc = np.where(np.isfinite(s[keep]), np.clip(s[keep], 0.0, 1.0), 0.0)
    cell, i, value = _covered_cells(b, sc, grid)
    written = value > 0
    cell, i, value = cell[written], i[written], value[written]
    flat = out.reshape(n_ch, -1)
    if layout == "offset":  # evidence over every box reaching a cell, before the owner is chosen
        np.add.at(flat[8], cell, value)
        np.add.at(flat[9], cell, np.float32(1.0 / COUNT_SCALE))
    order = np.lexsort((i, -value, cell))  # per cell: the largest value, then the first box
    first = np.ones(len(cell), dtype=bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    own_cell, own_i, own_value = cell[order][first], i[order][first], value[order][first]
    if layout == "paper":
        attrs = (np.stack([b[:, W], b[:, H], b[:, L], wrap_angle(b[:, YAW])], axis=0) / BOBEV_SCALE[:4, None])
        flat[:4, own_cell] = attrs[:, own_i].astype(np.float32)
        flat[4, own_cell] = own_value
        return out
    # the owner's car as every report of it sees it: the value-weighted mean over the boxes reaching the cell whose
    # centres lie within SAME_CAR_M of the owner's, each heading turned to agree with the owner's (peers' front/back
    # calls differ); two peers' views of one car average their errors instead of the larger one winning
    owner_of = np.full(flat.shape[1], -1, dtype=np.int64)
    owner_of[own_cell] = own_i
    o = owner_of[cell]
    same = np.hypot(b[i, X] - b[o, X], b[i, Y] - b[o, Y]) <= SAME_CAR_M
    cell, i, o, w = cell[same], i[same], o[same], value[same].astype(np.float64)
    yaw = b[i, YAW] + np.where(np.cos(b[i, YAW] - b[o, YAW]) < 0, np.pi, 0.0)
    n = flat.shape[1]  # bincount, not np.add.at: the same sums in the same order, many times faster per frame
    sums = np.stack([np.bincount(cell, weights=w * v, minlength=n)
                     for v in (b[i, X], b[i, Y], b[i, W], b[i, H], b[i, L], np.sin(yaw), np.cos(yaw), np.ones(len(w)))])
    mean = sums[:7, own_cell] / sums[7, own_cell]  # > 0: the owner is in its own set
    rows, cols = np.divmod(own_cell, grid.width)
    centre_xy = grid.cell_to_xy(np.stack([rows + 0.5, cols + 0.5], axis=-1))
    heading = np.arctan2(mean[5], mean[6])
    flat[0, own_cell] = ((mean[0] - centre_xy[:, 0]) / (2.0 * grid.cell_m)).astype(np.float32)
    flat[1, own_cell] = ((mean[1] - centre_xy[:, 1]) / (2.0 * grid.cell_m)).astype(np.float32)
    flat[2, own_cell] = (mean[2] / 5.0).astype(np.float32)
    flat[3, own_cell] = (mean[3] / 5.0).astype(np.float32)
    flat[4, own_cell] = (mean[4] / 10.0).astype(np.float32)
    flat[5, own_cell] = np.sin(heading).astype(np.float32)
    flat[6, own_cell] = np.cos(heading).astype(np.float32)
    flat[7, own_cell] = sc[own_i].astype(np.float32)  # the owner's own score: its confidence, whatever it covers
    return out


def uncertainty(heatmap: ArrayLike, phi: float = 0.15) -> F32:
    """LIF's uncertainty U = 1 − |S − φ| of a single-agent heatmap S (DESIGN §2 step 5)."""
    s = np.asarray(heatmap, dtype=np.float32)
    return (1.0 - np.abs(s - np.float32(phi))).astype(np.float32)


def received_rasters(
    boxes_world: ArrayLike,
    box_scores: ArrayLike,
    centres_xy_world_m: ArrayLike,
    centre_confidences: ArrayLike,
    ego_origin_xy_world_m: ArrayLike,
    grid: BevGrid,
    bobev_layout: str = "paper",
) -> tuple[F32, F32]:
    """Everything an ego received in one frame -> (VPE map (1, H, W), BoBEV (C, H, W) of ``bobev_layout``).

    Peers' boxes and projected 2D centres arrive in the world frame; the ego's BEV
    frame has the world's axes with its origin at the ego's ground point, so the
    change of frame is a translation.
    """
    origin = np.zeros(3)
    origin[:2] = np.asarray(ego_origin_xy_world_m, dtype=np.float64)[:2]
    b = as_boxes(boxes_world).copy()
    b[:, :3] -= origin
    pts = np.asarray(centres_xy_world_m, dtype=np.float64).reshape(-1, 2) - origin[:2]
    vpe = rasterize_vpe(pts, centre_confidences, grid)[None]
    return vpe, rasterize_boxes(b, box_scores, grid, bobev_layout)
