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

**BoBEV** (:func:`rasterize_boxes`): received 3D boxes -> (5, H, W) channels
(w, h, l, θ, s), each normalised to about [0, 1] or [-1, 1]:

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
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.bev_grid import BevGrid
from lifcore.boxes import YAW, H, L, W, as_boxes, bev_corners
from lifcore.rotations import wrap_angle

F32 = NDArray[np.float32]

BOBEV_CHANNELS: tuple[str, ...] = ("w", "h", "l", "theta", "score")
BOBEV_SCALE = np.array([5.0, 5.0, 10.0, np.pi, 1.0])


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


def rasterize_boxes(boxes_bev: ArrayLike, scores: ArrayLike, grid: BevGrid) -> F32:
    """(N, 7) BEV boxes with (N,) scores -> (5, H, W) float32 BoBEV raster (channels above)."""
    b = as_boxes(boxes_bev)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(b) != len(s):
        raise ValueError(f"{len(b)} boxes but {len(s)} scores")
    out = np.zeros((len(BOBEV_CHANNELS), *grid.shape), dtype=np.float32)
    if len(b) == 0:
        return out
    n = SUBSAMPLES
    sub = (np.arange(n) + 0.5) / n  # sub-sample offsets inside a cell, in cells
    corners = bev_corners(b)
    for i in range(len(b)):
        box, sc = b[i], float(np.clip(s[i], 0.0, 1.0)) if np.isfinite(s[i]) else 0.0
        if not np.all(np.isfinite(box)):
            continue
        lo = grid.xy_to_cell_float(corners[i].min(axis=0))
        hi = grid.xy_to_cell_float(corners[i].max(axis=0))
        r0, c0 = max(0, int(np.floor(lo[0]))), max(0, int(np.floor(lo[1])))
        r1, c1 = min(grid.height, int(np.floor(hi[0])) + 1), min(grid.width, int(np.floor(hi[1])) + 1)
        cov = np.zeros((max(0, r1 - r0), max(0, c1 - c0)))
        if cov.size:
            rows = (np.arange(r0, r1)[:, None] + sub[None, :]).reshape(-1)  # (R*n,)
            cols = (np.arange(c0, c1)[:, None] + sub[None, :]).reshape(-1)  # (C*n,)
            rr, cc = np.meshgrid(rows, cols, indexing="ij")
            xy = grid.cell_to_xy(np.stack([rr, cc], axis=-1)) - box[:2]
            c, sn = np.cos(box[YAW]), np.sin(box[YAW])
            along = xy[..., 0] * c + xy[..., 1] * sn
            across = -xy[..., 0] * sn + xy[..., 1] * c
            inside = (np.abs(along) <= box[L] / 2) & (np.abs(across) <= box[W] / 2)
            cov = inside.reshape(r1 - r0, n, c1 - c0, n).mean(axis=(1, 3))
        centre_rc, centre_in = grid.xy_to_cell(box[None, :2])
        if centre_in[0] and cov.size:  # the centre cell lies inside the footprint's window
            rc0 = (int(centre_rc[0, 0]) - r0, int(centre_rc[0, 1]) - c0)
            cov[rc0] = max(cov[rc0], 1.0 / n**2)
        loc_r, loc_c = np.nonzero(cov)
        if len(loc_r) == 0:
            continue
        cells_r, cells_c = loc_r + r0, loc_c + c0
        value = (sc * cov[loc_r, loc_c]).astype(np.float32)
        take = value > out[4, cells_r, cells_c]
        cells_r, cells_c, value = cells_r[take], cells_c[take], value[take]
        attrs = np.array([box[W], box[H], box[L], wrap_angle(box[YAW])]) / BOBEV_SCALE[:4]
        out[:4, cells_r, cells_c] = attrs[:, None].astype(np.float32)
        out[4, cells_r, cells_c] = value
    return out


def uncertainty(heatmap: ArrayLike, phi: float = 0.15) -> F32:
    """LIF's uncertainty U = 1 − |S − φ| of a single-agent heatmap S (DESIGN §2 step 5)."""
    s = np.asarray(heatmap, dtype=np.float32)
    return (1.0 - np.abs(s - np.float32(phi))).astype(np.float32)


def demand(u_ego: ArrayLike, u_peer: ArrayLike) -> F32:
    """R_ij = U_i ⊙ (1 − U_j): where the ego is unsure and the peer is sure."""
    ui = np.asarray(u_ego, dtype=np.float32)
    uj = np.asarray(u_peer, dtype=np.float32)
    if ui.shape != uj.shape:
        raise ValueError(f"uncertainty maps differ in shape: {ui.shape} vs {uj.shape}")
    return ui * (1.0 - uj)


def received_rasters(
    boxes_world: ArrayLike,
    box_scores: ArrayLike,
    centres_xy_world_m: ArrayLike,
    centre_confidences: ArrayLike,
    ego_origin_xy_world_m: ArrayLike,
    grid: BevGrid,
) -> tuple[F32, F32]:
    """Everything an ego received in one frame -> (VPE map (1, H, W), BoBEV (5, H, W)).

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
    return vpe, rasterize_boxes(b, box_scores, grid)
