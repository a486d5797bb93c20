"""What a UAV3D-format sample is once read: one type for the disk loader and the stream.

All geometry here is in **our** frames (lifcore conventions): world ENU right-handed,
metres; cameras as OpenCV optical frames; boxes as the internal (N, 7) array with
geometric centres. The CARLA left-handed frame of the files never appears here —
:mod:`lifcore.carla` converts at the reader/writer boundary.

Channel order of a UAV's cameras is :data:`CAMERA_NAMES`; a channel on disk is
``f"{name}_id_{uav_index}"`` (e.g. ``CAMERA_FRONT_id_0``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lifcore.bev_grid import BevGrid
from lifcore.boxes import translate_boxes
from lifcore.camera import Camera

CAMERA_NAMES: tuple[str, ...] = ("CAMERA_FRONT", "CAMERA_BACK", "CAMERA_LEFT", "CAMERA_RIGHT", "CAMERA_BOTTOM")
NUM_UAVS = 5


def channel_name(camera_name: str, uav_index: int) -> str:
    """Dataset channel for a camera of a UAV: ``CAMERA_FRONT`` + 1 -> ``CAMERA_FRONT_id_1``."""
    return f"{camera_name}_id_{uav_index}"


@dataclass(frozen=True)
class CameraView:
    """One camera image of one UAV at one keyframe (image decoded lazily)."""

    channel: str
    camera: Camera
    timestamp_us: int
    sample_data_token: str
    image_path: Path | None = None
    # for the in-memory stream: a function that renders/returns the BGR image
    image_source: Callable[[], NDArray[np.uint8]] | None = field(default=None, repr=False, compare=False)

    def image(self) -> NDArray[np.uint8]:
        """The BGR uint8 (H, W, 3) image; raises FileNotFoundError/ValueError naming the file."""
        if self.image_source is not None:
            return self.image_source()
        if self.image_path is None:
            raise ValueError(f"{self.channel}: this view has no image")
        import cv2  # local: keeps `lif --help` and pure-geometry users light

        if not self.image_path.is_file():
            raise FileNotFoundError(f"image of {self.channel} is missing: {self.image_path}")
        img = cv2.imread(str(self.image_path), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"image of {self.channel} cannot be decoded: {self.image_path}")
        return img


@dataclass(frozen=True)
class UavView:
    """One UAV at one keyframe: its pose and its cameras in CAMERA_NAMES order."""

    uav_index: int
    world_from_body: NDArray[np.float64]  # 4x4, body FLU -> world ENU
    cameras: tuple[CameraView, ...]

    @property
    def ground_point_world(self) -> NDArray[np.float64]:
        """Origin of this UAV's BEV frame in the world: (x, y, 0)."""
        return np.array([self.world_from_body[0, 3], self.world_from_body[1, 3], 0.0])


@dataclass(frozen=True)
class Sample:
    """One synchronised keyframe of the swarm with its ground truth.

    ``visible[n, u, c]`` (synthetic data only, else None): GT box n is visible in
    camera c of UAV u; ``visible_px`` the matching count of unoccluded pixels at the
    native render size.
    """

    token: str
    scene_name: str
    frame_index: int
    timestamp_us: int
    boxes_world: NDArray[np.float64]  # (N, 7)
    box_names: tuple[str, ...]
    instance_tokens: tuple[str, ...]
    uavs: tuple[UavView, ...]
    visible: NDArray[np.bool_] | None = None
    visible_px: NDArray[np.int32] | None = None

    def boxes_bev(self, uav_index: int, grid: BevGrid | None = None) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """GT boxes in UAV ``uav_index``'s BEV frame, kept if inside the grid (UAV3D's ±102.4 m).

        Returns the boxes and their indices into ``boxes_world``.
        """
        grid = grid or BevGrid()
        b = translate_boxes(self.boxes_world, -self.uavs[uav_index].ground_point_world)
        keep = np.flatnonzero(grid.contains(b[:, :2]))
        return b[keep], keep
