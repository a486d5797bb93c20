"""Pose interpolation error through the whole MAVLink path, on a turning trajectory.

A replay vehicle flies a banked circle (keyframes at 2 Hz, squad/Hermite in between)
and streams ATTITUDE_QUATERNION and LOCAL_POSITION_NED at ``rate_hz`` on its own
schedule (float32 fields, 1 ms stamps); the frames are parsed by the edge's
:class:`~edge.pose.source.MavlinkPoseSource` into its pose buffer; the buffer is then
asked for the pose at random camera times and compared with the true trajectory.
No sockets: the clock is stepped by hand, so the figure is deterministic.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from edge.pose.buffer import PoseBuffer
from edge.pose.source import MavlinkPoseSource
from lifcore.mavlink.transport import CaptureTransport
from lifcore.rotations import rot_x, rot_y, rot_z, rotation_angle_between
from lifcore.transforms import make_transform
from sim_link.replay.trajectory import Trajectory
from sim_link.replay.vehicle import ReplayVehicle


def turning_trajectory(duration_s: float = 20.0, radius_m: float = 40.0, speed_m_s: float = 10.0,
                       bank_deg: float = 14.0, keyframe_hz: float = 2.0, alt_m: float = 65.0) -> Trajectory:
    """Keyframes of a banked circle flown counter-clockwise (yaw rate = speed / radius)."""
    n = int(duration_s * keyframe_hz) + 1
    t_s = np.arange(n) / keyframe_hz
    omega = speed_m_s / radius_m
    poses = []
    for t in t_s:
        a = omega * t
        xyz = [radius_m * math.cos(a), radius_m * math.sin(a), alt_m + 2.0 * math.sin(0.5 * t)]
        # FLU body: heading along the tangent, rolled into the turn (a left turn rolls about -x in FLU),
        # with the bank and the pitch wobbling so that the angular velocity keeps changing
        bank = math.radians(bank_deg) * (1.0 + 0.5 * math.sin(0.7 * t))
        pitch = math.radians(3.0) * math.sin(1.3 * t)
        R = rot_z(a + math.pi / 2) @ rot_y(pitch) @ rot_x(-bank)
        poses.append(make_transform(R, xyz))
    return Trajectory((t_s * 1e6).astype(np.int64), np.stack(poses))


def measure_pose_interpolation(rate_hz: float = 50.0, duration_s: float = 20.0, n_queries: int = 2000,
                               seed: int = 0, **trajectory_kwargs: Any) -> dict[str, float]:
    """Max and RMS position (m) and attitude (deg) error of ``PoseBuffer.at`` at random times."""
    traj = turning_trajectory(duration_s=duration_s, **trajectory_kwargs)
    clock = {"us": 0}
    link = CaptureTransport()
    vehicle = ReplayVehicle(1, traj, link, lambda: clock["us"])
    vehicle.set_rates({"ATTITUDE_QUATERNION": rate_hz, "LOCAL_POSITION_NED": rate_hz}, only=True)
    buffer = PoseBuffer(capacity=int(rate_hz * duration_s) + 16, max_gap_us=max(200_000, int(3e6 / rate_hz)))
    source = MavlinkPoseSource(CaptureTransport(), target_system=1, buffer=buffer)
    for ms in range(int(duration_s * 1000) + 1):
        clock["us"] = ms * 1000
        vehicle.step()
        for frame in link.sent:
            for msg in source.mav.parse_buffer(frame) or []:
                source.handle(msg, 0)
        link.sent.clear()
    lo, hi = source.buffer.span_us or (0, 0)
    rng = np.random.default_rng(seed)
    t_q = rng.uniform(lo, hi, n_queries).astype(np.int64)
    pos_err, ang_err = [], []
    for t in t_q:
        pose = source.buffer.at(int(t))
        truth = traj.state(vehicle.trajectory_time_us(int(t)))
        pos_err.append(float(np.linalg.norm(pose.xyz_world_m - truth.xyz_world_m)))
        ang_err.append(math.degrees(rotation_angle_between(pose.world_from_body[:3, :3], truth.R_world_from_body)))
    p, a = np.array(pos_err), np.array(ang_err)
    return {
        "rate_hz": rate_hz,
        "queries": float(n_queries),
        "pos_err_max_m": float(p.max()),
        "pos_err_rms_m": float(np.sqrt(np.mean(p**2))),
        "att_err_max_deg": float(a.max()),
        "att_err_rms_deg": float(np.sqrt(np.mean(a**2))),
    }
