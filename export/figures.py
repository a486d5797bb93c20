"""The paper's Fig. 3: BEV pictures per method, ground truth in green and predictions in red."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lifcore.bev_grid import BevGrid
from lifcore.boxes import bev_corners

GREEN, RED, WHITE = (60, 200, 60), (40, 40, 230), (235, 235, 235)  # BGR
MIN_SCORE = 0.3


def bev_panel(gt_world: NDArray, pred_world: NDArray, pred_scores: NDArray, origin_xy_world_m: NDArray, grid: BevGrid,
              title: str, size_px: int = 360, min_score: float = MIN_SCORE) -> NDArray[np.uint8]:
    """One ego's BEV range, north up: GT footprints green, predictions with score >= min_score red."""
    import cv2

    img = np.full((size_px, size_px, 3), 25, dtype=np.uint8)
    scale = size_px / (grid.x_max_m - grid.x_min_m)

    def px(xy_world: NDArray) -> NDArray[np.int32]:
        xy = np.asarray(xy_world, dtype=np.float64) - origin_xy_world_m[:2]
        u = (xy[..., 0] - grid.x_min_m) * scale
        v = (grid.y_max_m - xy[..., 1]) * scale
        return np.stack([u, v], axis=-1).round().astype(np.int32)

    for boxes, colour in ((gt_world, GREEN), (pred_world[pred_scores >= min_score], RED)):
        if len(boxes):
            cv2.polylines(img, list(px(bev_corners(boxes))), True, colour, 1, cv2.LINE_AA)
    c = px(np.asarray(origin_xy_world_m[:2])[None])[0]
    cv2.drawMarker(img, (int(c[0]), int(c[1])), WHITE, cv2.MARKER_CROSS, 10, 1)
    cv2.putText(img, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1, cv2.LINE_AA)
    return img


def pick_keys(keys: list, n: int) -> list:
    """``n`` ego-frames spread over the split (deterministic)."""
    keys = sorted(keys)
    idx = np.linspace(0, len(keys) - 1, n + 2).round().astype(int)[1:-1]
    return [keys[i] for i in idx]


def method_grid(preds: dict, methods: list[str], path: Path, grid: BevGrid, n_samples: int = 3) -> None:
    """Rows = samples, columns = methods; ``preds`` as from :func:`lif.bench_methods.run`
    (each method {key: (boxes_world, scores)}, ground truth under "GT", origins under "origin")."""
    import cv2

    rows = []
    for key in pick_keys(list(preds["GT"]), n_samples):
        origin = preds["origin"][key]
        gt = preds["GT"][key][0]
        rows.append(np.concatenate([bev_panel(gt, *preds[m][key], origin, grid, m) for m in methods], axis=1))
    img = np.concatenate(rows, axis=0)
    legend = f"green: ground truth, red: predictions (score >= {MIN_SCORE}); ego range +-102.4 m, north up"
    bar = np.full((24, img.shape[1], 3), 25, dtype=np.uint8)
    cv2.putText(bar, legend, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, WHITE, 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.concatenate([bar, img], axis=0), [cv2.IMWRITE_JPEG_QUALITY, 85]):
        raise OSError(f"could not write {path}")
