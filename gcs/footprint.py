"""Ground footprints of the aggregated boxes and the area test of ``lif gcs export --bbox`` (world ENU metres).

One definition for every store: an object is in an area when its footprint (the rectangle l x w around the
centre, l along the heading ``yaw``, radians CCW from +x) meets the closed rectangle ``(x_min, y_min, x_max,
y_max)``: touching counts, as PostGIS ``ST_Intersects`` has it (the PostgreSQL store asks PostGIS in SQL, the
others ask :func:`intersects_bbox`; the tests hold them to the same answers).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

BBox = tuple[float, float, float, float]  # x_min, y_min, x_max, y_max: world ENU metres

def check_bbox(bbox: Sequence[Any]) -> BBox:
    """``(x_min, y_min, x_max, y_max)`` as floats; ValueError naming what is wrong."""
    if len(bbox) != 4:
        raise ValueError(f"an area is x_min,y_min,x_max,y_max (4 numbers), got {len(bbox)}")
    x0, y0, x1, y1 = (float(v) for v in bbox)
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
        raise ValueError(f"area bounds must be finite, got {(x0, y0, x1, y1)}")
    if x0 > x1 or y0 > y1:
        raise ValueError(f"area x_min,y_min,x_max,y_max = {x0},{y0},{x1},{y1}: a minimum exceeds its maximum")
    return x0, y0, x1, y1


def footprint_enu(boxes: Any) -> NDArray[np.float64]:
    """(N, 4, 2) ENU x, y of each box's ground footprint: front-right, front-left, rear-left, rear-right (CCW).

    ``boxes``: objects with ``x, y, l, w, yaw`` attributes (``gcs.store.ObjectRow``) or an (N, >=5) array of
    ``x, y, l, w, yaw``."""
    if isinstance(boxes, np.ndarray):
        b = np.asarray(boxes, dtype=np.float64).reshape(len(boxes), -1)[:, :5]
    else:
        b = np.array([(o.x, o.y, o.l, o.w, o.yaw) for o in boxes], dtype=np.float64).reshape(-1, 5)
    half = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]]) * 0.5  # (4, 2) in (l, w) units
    local = half[None, :, :] * b[:, None, 2:4]  # (N, 4, 2) along / across the heading
    c, s = np.cos(b[:, 4])[:, None], np.sin(b[:, 4])[:, None]
    x = b[:, None, 0] + c * local[..., 0] - s * local[..., 1]
    y = b[:, None, 1] + s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], axis=-1)


def intersects_bbox(boxes: Any, bbox: BBox) -> NDArray[np.bool_]:
    """(N,) whether each box's footprint meets the closed rectangle ``bbox`` (separating axes: two convex
    polygons are apart exactly when their projections are apart on an edge normal of one of them)."""
    corners = footprint_enu(boxes)  # (N, 4, 2)
    if len(corners) == 0:
        return np.zeros(0, dtype=bool)
    x0, y0, x1, y1 = bbox
    lo, hi = corners.min(axis=1), corners.max(axis=1)  # the rectangle's own axes, x and y
    hit = (lo[:, 0] <= x1) & (hi[:, 0] >= x0) & (lo[:, 1] <= y1) & (hi[:, 1] >= y0)
    rect = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])  # (4, 2)
    for edge in (corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 1]):  # the box's two edge directions
        normal = np.stack([-edge[:, 1], edge[:, 0]], axis=-1)  # (N, 2); zero for a degenerate edge: no axis
        p_box = np.einsum("nk,nck->nc", normal, corners)  # (N, 4)
        p_rect = normal @ rect.T  # (N, 4)
        hit &= (p_box.min(axis=1) <= p_rect.max(axis=1)) & (p_box.max(axis=1) >= p_rect.min(axis=1))
    return hit
