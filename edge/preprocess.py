"""Network inputs of one UAV frame: resized images and the view-transform geometry.

Training (``export/``) calls these same functions, so what the network sees in
training is byte for byte what it sees on the drone.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lifcore.bev_grid import BevGrid
from lifcore.bev_sampling import DEFAULT_HEIGHTS_M, VIEW_FEATURE_STRIDE, bev_sampling_grid, bev_slot_grid, slot_sampling
from lifcore.camera import Camera

F32 = NDArray[np.float32]


AREA_BLOCK_ROWS = 32  # output rows per pass of the fast area resize: its float32 temporaries stay in L2


def preprocess_images(images_bgr: Sequence[NDArray[np.uint8]], width_px: int, height_px: int,
                      out: F32 | None = None) -> F32:
    """BGR uint8 images -> (N, 3, height, width) float32 in [0, 1] (area resize, BGR kept).

    ``out``: a (N, 3, height, width) float32 C-contiguous buffer to write into (the network's input,
    allocated once by the caller); a new array without one. The values are ``uint8 / 255`` of
    ``cv2.resize(INTER_AREA)`` in every case; a height shrunk by less than 2 at the same width (the
    rig's 225 -> 224 rows) takes the exact fast path of :func:`area_resize_rows`, a block of rows at a
    time straight into the buffer.
    """
    import cv2

    shape = (len(images_bgr), 3, height_px, width_px)
    if out is None:
        out = np.empty(shape, dtype=np.float32)
    elif out.shape != shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"output buffer {out.shape} {out.dtype} is not a C-contiguous float32 {shape}")
    by_rows: dict[int, list[tuple[int, NDArray[np.uint8]]]] = {}  # fast-path images by source height
    for i, img in enumerate(images_bgr):
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"image {i} has shape {img.shape}; expected (H, W, 3) BGR")
        img = np.ascontiguousarray(img, dtype=np.uint8)
        if img.shape[:2] == (height_px, width_px):
            _unit_planes(img, out[i])
        elif img.shape[1] == width_px and height_px < img.shape[0] < 2 * height_px:
            by_rows.setdefault(img.shape[0], []).append((i, img.reshape(img.shape[0], -1)))
        else:
            _unit_planes(cv2.resize(img, (width_px, height_px), interpolation=cv2.INTER_AREA), out[i])
    for src_rows, group in by_rows.items():
        taps = _area_row_weights(src_rows, height_px, width_px * 3)
        for a in range(0, height_px, AREA_BLOCK_ROWS):  # blocks outside, cameras inside: one read of the weights
            b = min(a + AREA_BLOCK_ROWS, height_px)
            for i, flat in group:
                _unit_planes(_area_rows(flat, taps, a, b).reshape(b - a, width_px, 3), out[i, :, a:b])
    return out


_UNIT_LUT = (np.arange(256, dtype=np.float32) / np.float32(255.0)).reshape(1, 256)  # v -> float32(v) / 255


def _unit_planes(img: NDArray[np.uint8], dst: F32) -> None:
    """(h, w, 3) uint8 -> ``dst`` (3, h, w) float32 = value / 255, each channel by table into its plane."""
    import cv2

    for c, plane in enumerate(cv2.split(img)):
        cv2.LUT(plane, _UNIT_LUT, dst=dst[c])


@functools.lru_cache(maxsize=8)
def _area_row_taps(src_rows: int, dst_rows: int) -> tuple[tuple[NDArray[np.int64], F32], ...]:
    """cv2's INTER_AREA row table (``computeResizeAreaTab``) for src_rows -> dst_rows, as taps: for each
    tap, (the source row of every output row, its float32 weight); a missing tap has weight 0 (adds 0.0)."""
    scale = 1.0 / (dst_rows / src_rows)  # as cv2 computes it (inv_scale, then its inverse)
    rows: list[list[tuple[int, np.float32]]] = []
    for d in range(dst_rows):
        f1 = d * scale
        f2 = f1 + scale
        cell = min(scale, src_rows - f1)
        s2 = min(math.floor(f2), src_rows - 1)
        s1 = min(math.ceil(f1), s2)
        taps = []
        if s1 - f1 > 1e-3:
            taps.append((s1 - 1, np.float32((s1 - f1) / cell)))
        taps += [(s, np.float32(1.0 / cell)) for s in range(s1, s2)]
        if f2 - s2 > 1e-3:
            taps.append((s2, np.float32(min(min(f2 - s2, 1.0), cell) / cell)))
        rows.append(taps)
    n = max(len(t) for t in rows)
    return tuple((np.array([t[j][0] if j < len(t) else t[0][0] for t in rows], dtype=np.int64),
                  np.array([t[j][1] if j < len(t) else 0.0 for t in rows], dtype=np.float32)) for j in range(n))


AreaTap = tuple[NDArray[np.int64], F32, bool]  # source rows, weights (rows, row_len), whether rows are consecutive


@functools.lru_cache(maxsize=8)
def _area_row_weights(src_rows: int, dst_rows: int, row_len: int) -> tuple[AreaTap, ...]:
    """:func:`_area_row_taps` with each tap's weights spread over a row of ``row_len`` values (what cv2's
    element-wise product takes); read-only (cached)."""
    out = []
    for src, w in _area_row_taps(src_rows, dst_rows):
        wide = np.repeat(w[:, None], row_len, axis=1)
        src.flags.writeable = wide.flags.writeable = False
        out.append((src, wide, bool(np.all(np.diff(src) == 1))))
    return tuple(out)


def _area_rows(flat: NDArray[np.uint8], taps: tuple[AreaTap, ...], a: int, b: int) -> NDArray[np.uint8]:
    """Output rows [a, b) of the area resize of ``flat`` (rows, width·channels) with ``taps``, as cv2 computes
    them: float32 products, summed tap by tap in cv2's order, rounded to the nearest uint8."""
    import cv2

    acc = None
    for k, (src, weight, consecutive) in enumerate(taps):
        rows = flat[src[a]:src[a] + (b - a)] if consecutive else flat[src[a:b]]
        term = cv2.multiply(rows, weight[a:b], dtype=cv2.CV_32F)
        last = cv2.CV_8U if k == len(taps) - 1 else cv2.CV_32F  # the last sum is rounded to uint8
        acc = term if acc is None else cv2.add(acc, term, dtype=last)
    return acc if len(taps) > 1 else cv2.convertScaleAbs(acc)  # one tap: >= 0, rounded to the nearest uint8


def area_resize_rows(img: NDArray[np.uint8], dst_rows: int) -> NDArray[np.uint8]:
    """``cv2.resize(img, (width, dst_rows), interpolation=cv2.INTER_AREA)`` of a uint8 image whose width is
    kept: the same bytes, several times faster.

    cv2's generic area resize (any non-integer scale) runs a per-pixel loop; with the width kept, each
    output row is a weighted sum of a few source rows (2 for a height shrunk by less than 2), computed
    here as cv2 does, with whole-row products (:func:`_area_rows`).
    """
    h = img.shape[0]
    flat = np.ascontiguousarray(img, dtype=np.uint8).reshape(h, -1)
    taps = _area_row_weights(h, dst_rows, flat.shape[1])
    blocks = [_area_rows(flat, taps, a, min(a + AREA_BLOCK_ROWS, dst_rows))
              for a in range(0, dst_rows, AREA_BLOCK_ROWS)]
    return np.concatenate(blocks).reshape(dst_rows, *img.shape[1:])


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
    return slot_sampling(grid_norm, valid, _feature_height(image_height_px))


def frame_slot_geometry(
    cameras: Sequence[Camera],
    grid: BevGrid,
    origin_xy_world_m: NDArray[np.float64],
    width_px: int,
    height_px: int,
    heights_m: Sequence[float] = DEFAULT_HEIGHTS_M,
) -> tuple[F32, F32, list[Camera]]:
    """:func:`slot_geometry` of :func:`frame_geometry` in one step, the same arrays to the bit, without the
    per-camera grids (the node's per-frame geometry; training keeps those, so it calls the two).

    Returns (``sample_grid`` (S·D·H, W, 2), ``sample_count`` (D, H, W), the resized cameras).
    """
    resized = [c.resized(width_px, height_px) for c in cameras]
    slot_grid, count = bev_slot_grid(resized, grid, origin_xy_world_m, _feature_height(height_px), heights_m)
    return slot_grid, count, resized


def _feature_height(image_height_px: int) -> int:
    if image_height_px % VIEW_FEATURE_STRIDE:
        raise ValueError(f"image height {image_height_px} px is not a multiple of {VIEW_FEATURE_STRIDE}")
    return image_height_px // VIEW_FEATURE_STRIDE

