"""Network inputs of one UAV frame: resized images and the view-transform geometry.

Training (``export/``) calls these same functions, so what the network sees in
training is byte for byte what it sees on the drone.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lifcore.bev_grid import BevGrid
from lifcore.bev_sampling import DEFAULT_HEIGHTS_M, VIEW_FEATURE_STRIDE, bev_sampling_grid, slot_sampling
from lifcore.camera import Camera

F32 = NDArray[np.float32]


def preprocess_images(images_bgr: Sequence[NDArray[np.uint8]], width_px: int, height_px: int) -> F32:
    """BGR uint8 images -> (N, 3, height, width) float32 in [0, 1] (area resize, BGR kept)."""
    import cv2

    out = np.empty((len(images_bgr), 3, height_px, width_px), dtype=np.float32)
    for i, img in enumerate(images_bgr):
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"image {i} has shape {img.shape}; expected (H, W, 3) BGR")
        if img.shape[:2] != (height_px, width_px):
            img = cv2.resize(img, (width_px, height_px), interpolation=cv2.INTER_AREA)
        out[i] = img.transpose(2, 0, 1).astype(np.float32) / 255.0
    return out


def frame_geometry(
    cameras: Sequence[Camera],
    grid: BevGrid,
    origin_xy_world_m: NDArray[np.float64],
    width_px: int,
    height_px: int,
    heights_m: Sequence[float] = DEFAULT_HEIGHTS_M,
) -> tuple[F32, F32, list[Camera]]:
    """Sampling grid and validity for cameras resized to the network's input size.

    Returns (grid (N, D·H, W, 2), valid (N, D, H, W), the resized cameras).
    """
    resized = [c.resized(width_px, height_px) for c in cameras]
    g, valid = bev_sampling_grid(resized, grid, origin_xy_world_m, heights_m)
    return g, valid, resized


def slot_geometry(grid_norm: F32, valid: F32, image_height_px: int) -> tuple[F32, F32]:
    """Per-camera grids of :func:`frame_geometry` -> the encoder's ``sample_grid`` (S·D·H, W, 2) and
    ``sample_count`` (D, H, W) for input images ``image_height_px`` tall (see lifcore.bev_sampling.slot_sampling)."""
    if image_height_px % VIEW_FEATURE_STRIDE:
        raise ValueError(f"image height {image_height_px} px is not a multiple of {VIEW_FEATURE_STRIDE}")
    return slot_sampling(grid_norm, valid, image_height_px // VIEW_FEATURE_STRIDE)

