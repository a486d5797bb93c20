"""The hand-off between the synthetic world and the UAV3D writer / in-memory stream.

Everything in our frames (lifcore conventions): world ENU right-handed, metres;
cameras as OpenCV optical frames; boxes (N, 7) with geometric centres. The writer
converts to CARLA's left-handed frame via :mod:`lifcore.carla`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lifcore.camera import Camera


@dataclass(frozen=True)
class SynthUav:
    """One UAV at one keyframe."""

    uav_index: int
    world_from_body: NDArray[np.float64]  # 4x4, body FLU -> world ENU
    # in lifcore.uav3d.records.CAMERA_NAMES order, calibrated for the rendered image size
    # (width_px/height_px say which)
    cameras: tuple[Camera, ...]
    # renders the 5 BGR uint8 images in CAMERA_NAMES order (lazy: the stream may skip it)
    render: Callable[[], tuple[NDArray[np.uint8], ...]] = field(repr=False, compare=False)


@dataclass(frozen=True)
class SynthFrame:
    """One keyframe of a synthetic scene: GT, the 5 UAVs, per-camera visibility."""

    scene_index: int
    frame_index: int
    timestamp_us: int  # microseconds; frames at 2 Hz
    boxes_world: NDArray[np.float64]  # (N, 7) internal boxes, world ENU
    instance_ids: NDArray[np.int64]  # (N,) stable across the frames of a scene
    category_names: tuple[str, ...]  # nuScenes-style, e.g. "vehicle.car"
    uavs: tuple[SynthUav, ...]
    visible: NDArray[np.bool_]  # (N, n_uavs, 5): box n visible in camera c of UAV u (judged at 800x450)
    visible_px: NDArray[np.int32]  # (N, n_uavs, 5): unoccluded pixels of box n at native size
