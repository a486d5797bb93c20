"""The UAV camera rig: 5 cameras at the UAV's position, mounted in the body frame.

Body frame FLU (x forward, y left, z up); cameras are OpenCV optical frames.
FRONT / LEFT / BACK / RIGHT look along body +x / +y / -x / -y, pitched down by
``side_pitch_deg``; BOTTOM looks straight down (nadir) with the top of its image
towards the body's front and its image right towards the body's right.

The UAV3D repository does not contain the CARLA collection rig (searched:
huiyegit/UAV3D has only the training/eval code and dataset docs), so the side
pitch is our decision: 45 deg down (the brief's default). With a 90 deg HFOV at
800 x 450 (VFOV 58.7 deg) the side cameras then see the ground from 15.6 deg to
74.4 deg below the horizon: no sky, so the ground homography is always valid.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lifcore.camera import Camera, intrinsics_from_hfov, scale_intrinsics
from lifcore.rotations import FLU_FROM_OPTICAL, rot_y, rot_z
from lifcore.transforms import make_transform
from lifcore.uav3d.records import CAMERA_NAMES

F64 = NDArray[np.float64]

NATIVE_SIZE_PX = (800, 450)
HFOV_DEG = 90.0
SIDE_PITCH_DEG = 45.0
_AZIMUTH_DEG = {"CAMERA_FRONT": 0.0, "CAMERA_BACK": 180.0, "CAMERA_LEFT": 90.0, "CAMERA_RIGHT": -90.0}


def body_from_cam(camera_name: str, side_pitch_deg: float = SIDE_PITCH_DEG) -> F64:
    """4x4 mount of a camera's optical frame in the body FLU frame (no offset: all at the UAV)."""
    if camera_name == "CAMERA_BOTTOM":
        R = rot_y(np.pi / 2.0) @ FLU_FROM_OPTICAL
    elif camera_name in _AZIMUTH_DEG:
        # rot_y(+a) turns FLU +x towards -z: a positive pitch looks down
        R = rot_z(np.deg2rad(_AZIMUTH_DEG[camera_name])) @ rot_y(np.deg2rad(side_pitch_deg)) @ FLU_FROM_OPTICAL
    else:
        raise ValueError(f"unknown camera {camera_name!r}; expected one of {CAMERA_NAMES}")
    return make_transform(R, np.zeros(3))


def native_intrinsics() -> F64:
    """UAV3D's K: 800 x 450 at HFOV 90 deg -> fx = fy = 400, cx = 400, cy = 225."""
    return intrinsics_from_hfov(NATIVE_SIZE_PX[0], NATIVE_SIZE_PX[1], HFOV_DEG)


def uav_cameras(
    world_from_body: F64, image_size: tuple[int, int] = NATIVE_SIZE_PX, side_pitch_deg: float = SIDE_PITCH_DEG
) -> tuple[Camera, ...]:
    """The 5 cameras of a UAV (CAMERA_NAMES order) for images of ``image_size`` = (width, height)."""
    w, h = image_size
    K = scale_intrinsics(native_intrinsics(), w / NATIVE_SIZE_PX[0], h / NATIVE_SIZE_PX[1])
    return tuple(
        Camera(K, np.asarray(world_from_body, np.float64) @ body_from_cam(name, side_pitch_deg), w, h)
        for name in CAMERA_NAMES
    )
