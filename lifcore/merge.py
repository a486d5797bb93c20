"""Merging boxes from several sources: late fusion on a UAV and aggregation at the GCS.

Both the Late-fusion baseline (ego + peers' boxes in the ego frame) and the ground
station (every UAV's fused boxes in the world frame) use these functions.

* :func:`circle_nms` — CenterPoint's circle NMS: keep the best box, drop every box
  whose centre lies within ``radius_m`` of a kept one.
* :func:`weighted_merge` — the same greedy gating, but each cluster becomes one box:
  score-weighted mean of centres and sizes, score-weighted circular mean of yaw,
  and the cluster's best score; it also returns which input rows formed each
  output box (the GCS records which UAVs saw an object).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.boxes import BOX_DIM, YAW, as_boxes

F64 = NDArray[np.float64]


def _greedy_clusters(boxes: F64, scores: F64, radius_m: float) -> list[NDArray[np.int64]]:
    order = np.argsort(-scores, kind="stable")
    free = np.ones(len(boxes), dtype=bool)
    clusters = []
    xy = boxes[:, :2]
    for i in order:
        if not free[i]:
            continue
        d = np.hypot(*(xy - xy[i]).T)
        members = np.flatnonzero(free & (d <= radius_m))
        # the seed first, then the rest by score
        members = members[np.argsort(-scores[members], kind="stable")]
        free[members] = False
        clusters.append(members)
    return clusters


def circle_nms(boxes: ArrayLike, scores: ArrayLike, radius_m: float) -> NDArray[np.int64]:
    """Indices of the boxes kept, best score first."""
    b = as_boxes(boxes)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(b) != len(s):
        raise ValueError(f"{len(b)} boxes but {len(s)} scores")
    return np.array([c[0] for c in _greedy_clusters(b, s, radius_m)], dtype=np.int64)


def weighted_merge(
    boxes: ArrayLike, scores: ArrayLike, radius_m: float
) -> tuple[F64, F64, list[NDArray[np.int64]]]:
    """Merge boxes within ``radius_m`` of a better one: (boxes (M, 7), scores (M,), members per box)."""
    b = as_boxes(boxes)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(b) != len(s):
        raise ValueError(f"{len(b)} boxes but {len(s)} scores")
    clusters = _greedy_clusters(b, s, radius_m)
    out = np.zeros((len(clusters), BOX_DIM))
    out_s = np.zeros(len(clusters))
    for k, members in enumerate(clusters):
        w = np.maximum(s[members], 1e-6)
        w = w / w.sum()
        out[k, :YAW] = (b[members, :YAW] * w[:, None]).sum(axis=0)
        out[k, YAW] = np.arctan2((w * np.sin(b[members, YAW])).sum(), (w * np.cos(b[members, YAW])).sum())
        out_s[k] = s[members].max()
    return out, out_s, clusters


LATE_FUSION_RADIUS_M = 2.0  # centre distance under which two cars are one (a car is ~4.5 x 1.9 m)


def late_fusion(own_boxes: ArrayLike, own_scores: ArrayLike, peer_boxes: ArrayLike, peer_scores: ArrayLike,
                radius_m: float = LATE_FUSION_RADIUS_M) -> tuple[F64, F64]:
    """Late fusion: the ego's and its peers' boxes (one frame) through :func:`circle_nms`.

    Returns the kept boxes (N, 7) and scores, best first.
    """
    b = np.concatenate([as_boxes(own_boxes), as_boxes(peer_boxes)])
    s = np.concatenate([np.asarray(own_scores, np.float64).ravel(), np.asarray(peer_scores, np.float64).ravel()])
    keep = circle_nms(b, s, radius_m)
    return b[keep], s[keep]
