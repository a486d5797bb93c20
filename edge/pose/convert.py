"""MAVLink telemetry (NED positions, FRD -> NED attitudes, gimbal quaternions) -> world ENU transforms.

Pure functions over numbers already taken out of messages. Each ``check_*`` raises
:class:`TelemetryRejectedError` (with a ``reason`` the source counts) for NaN, infinite or
absurd values, so nothing implausible reaches the pose buffer. The frame changes are
those of :mod:`lifcore.rotations`; this module only chains them:

    world_from_body = [ENU_FROM_NED @ ned_from_frd @ FRD_FROM_FLU | enu_from_ned(p_ned)]
    world_from_cam  = world_from_body @ body_from_cam      (fixed mount: edge.node.frame_cameras)
    world_from_cam  = [ENU_FROM_NED @ ned_from_gimbal @ FRD_FROM_OPTICAL | p + mount] (gimbal)
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.rotations import (
    ENU_FROM_NED,
    FLU_FROM_FRD,
    FLU_FROM_OPTICAL,
    FRD_FROM_FLU,
    NED_FROM_ENU,
    enu_from_frd_attitude,
    enu_from_ned_xyz,
    frd_attitude_from_enu,
    matrix_to_quat,
    quat_to_matrix,
    rot_z,
)
from lifcore.transforms import make_transform

F64 = NDArray[np.float64]

# GIMBAL_DEVICE_FLAGS bits that say which frame the gimbal quaternion's yaw is in
GIMBAL_FLAG_YAW_LOCK = 16  # legacy: set = earth frame, clear = vehicle frame
GIMBAL_FLAG_YAW_IN_VEHICLE_FRAME = 32
GIMBAL_FLAG_YAW_IN_EARTH_FRAME = 64

# plausibility bounds: anything beyond is a broken or hostile autopilot, not a UAV
MAX_LOCAL_POSITION_M = 100_000.0
MAX_SPEED_M_S = 150.0
MAX_ALT_M = 20_000.0
MIN_ALT_M = -1_000.0
QUAT_NORM_TOLERANCE = 0.1  # float32 quaternions are unit to ~1e-7; 10 % off is corruption

FRD_FROM_OPTICAL: F64 = FRD_FROM_FLU @ FLU_FROM_OPTICAL


class TelemetryRejectedError(ValueError):
    """A telemetry value that must not be used; ``reason`` is a short counter name."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def _finite(name: str, values: ArrayLike) -> F64:
    v = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise TelemetryRejectedError("not_finite", f"{name} has NaN or infinite values: {v.tolist()}")
    return v


def check_position_ned(xyz_ned_m: ArrayLike, name: str = "LOCAL_POSITION_NED") -> F64:
    """A finite local position within 100 km of the origin."""
    v = _finite(name, xyz_ned_m).reshape(3)
    if np.max(np.abs(v)) > MAX_LOCAL_POSITION_M:
        raise TelemetryRejectedError("absurd", f"{name} position {v.tolist()} m is beyond {MAX_LOCAL_POSITION_M:.0f} m")
    return v


def check_velocity(v_m_s: ArrayLike, name: str) -> F64:
    v = _finite(name, v_m_s).reshape(3)
    speed = float(np.linalg.norm(v))
    if speed > MAX_SPEED_M_S:
        raise TelemetryRejectedError("absurd", f"{name} speed {speed:.1f} m/s exceeds {MAX_SPEED_M_S} m/s")
    return v


def check_quaternion(q_wxyz: ArrayLike, name: str = "ATTITUDE_QUATERNION") -> F64:
    """A finite quaternion of norm 1 +- 10 %, returned normalised (w, x, y, z)."""
    q = _finite(name, q_wxyz).reshape(4)
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUAT_NORM_TOLERANCE:
        raise TelemetryRejectedError("absurd", f"{name} quaternion {q.tolist()} has norm {n:.3f}, not 1")
    return q / n


def check_euler(
    roll_rad: float, pitch_rad: float, yaw_rad: float, name: str = "ATTITUDE"
) -> tuple[float, float, float]:
    """Finite angles with |roll| <= pi, |pitch| <= pi/2, |yaw| <= 2 pi (some autopilots send 0..2 pi)."""
    r, p, y = (float(a) for a in _finite(name, [roll_rad, pitch_rad, yaw_rad]))
    eps = 1e-3
    if abs(r) > math.pi + eps or abs(p) > math.pi / 2 + eps or abs(y) > 2 * math.pi + eps:
        raise TelemetryRejectedError("absurd", f"{name} angles roll={r}, pitch={p}, yaw={y} rad are out of range")
    return r, p, y


def check_global_position(lat_e7: int, lon_e7: int, alt_mm: int) -> tuple[float, float, float]:
    """GLOBAL_POSITION_INT lat/lon (1e-7 deg) and altitude (mm, MSL) -> (lat_deg, lon_deg, alt_m), checked."""
    lat, lon, alt = lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise TelemetryRejectedError("absurd", f"GLOBAL_POSITION_INT lat={lat} lon={lon} deg out of range")
    if lat_e7 == 0 and lon_e7 == 0:
        raise TelemetryRejectedError("no_fix", "GLOBAL_POSITION_INT at lat = lon = 0: no position fix")
    if not MIN_ALT_M <= alt <= MAX_ALT_M:
        raise TelemetryRejectedError(
            "absurd", f"GLOBAL_POSITION_INT altitude {alt} m outside [{MIN_ALT_M}, {MAX_ALT_M}] m"
        )
    return lat, lon, alt


# --- frame changes -------------------------------------------------------------------


def enu_from_flu_from_ned_quat(q_ned_from_frd_wxyz: ArrayLike) -> F64:
    """ATTITUDE_QUATERNION (body FRD -> NED) to the body-to-world rotation ``enu_from_flu``."""
    return ENU_FROM_NED @ quat_to_matrix(q_ned_from_frd_wxyz) @ FRD_FROM_FLU


def quat_world_from_body_from_ned_quat(q_ned_from_frd_wxyz: ArrayLike) -> F64:
    """The same rotation as a quaternion (w, x, y, z) of world ENU from body FLU."""
    return matrix_to_quat(enu_from_flu_from_ned_quat(q_ned_from_frd_wxyz))


def quat_world_from_body_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> F64:
    """ATTITUDE (ZYX, FRD -> NED) as a world-from-body quaternion (w, x, y, z)."""
    return matrix_to_quat(enu_from_frd_attitude(roll_rad, pitch_rad, yaw_rad))


def ned_quat_from_world_from_body(R_enu_from_flu: ArrayLike) -> F64:
    """Inverse of :func:`enu_from_flu_from_ned_quat`: the ATTITUDE_QUATERNION q (w, x, y, z) an autopilot sends."""
    return matrix_to_quat(NED_FROM_ENU @ np.asarray(R_enu_from_flu, dtype=np.float64) @ FLU_FROM_FRD)


def world_from_body(xyz_ned_m: ArrayLike, R_enu_from_flu: ArrayLike) -> F64:
    """4x4 body FLU -> world ENU from a NED position and the body-to-world rotation."""
    return make_transform(R_enu_from_flu, enu_from_ned_xyz(xyz_ned_m))


def gimbal_yaw_in_earth_frame(flags: int) -> bool:
    """Whether a GIMBAL_DEVICE_ATTITUDE_STATUS quaternion's yaw is absolute (earth) or vehicle-relative.

    YAW_IN_EARTH_FRAME (64) or YAW_IN_VEHICLE_FRAME (32) decide when set; a gimbal that
    sets neither is legacy: YAW_LOCK (16) means earth frame, else vehicle frame.
    """
    if flags & GIMBAL_FLAG_YAW_IN_EARTH_FRAME:
        return True
    if flags & GIMBAL_FLAG_YAW_IN_VEHICLE_FRAME:
        return False
    return bool(flags & GIMBAL_FLAG_YAW_LOCK)


def ned_from_gimbal(q_gimbal_wxyz: ArrayLike, flags: int, vehicle_yaw_ned_rad: float) -> F64:
    """Rotation gimbal FRD (x along the optical axis) -> NED.

    In the vehicle frame the quaternion's roll and pitch are still relative to the
    horizon and only its yaw is relative to the vehicle heading, so the heading is
    prepended about NED z.
    """
    R = quat_to_matrix(check_quaternion(q_gimbal_wxyz, "GIMBAL_DEVICE_ATTITUDE_STATUS"))
    if gimbal_yaw_in_earth_frame(flags):
        return R
    return rot_z(vehicle_yaw_ned_rad) @ R


def world_from_gimbal_camera(
    world_from_body_T: ArrayLike,
    q_gimbal_wxyz: ArrayLike,
    flags: int,
    mount_xyz_body_m: ArrayLike = (0.0, 0.0, 0.0),
) -> F64:
    """4x4 optical camera -> world ENU for a camera on a gimbal at ``mount_xyz_body_m`` (body FLU)."""
    T = np.asarray(world_from_body_T, dtype=np.float64)
    yaw_ned = frd_attitude_from_enu(T[:3, :3])[2]
    R = ENU_FROM_NED @ ned_from_gimbal(q_gimbal_wxyz, flags, yaw_ned) @ FRD_FROM_OPTICAL
    t = T[:3, 3] + T[:3, :3] @ np.asarray(mount_xyz_body_m, dtype=np.float64).reshape(3)
    return make_transform(R, t)
