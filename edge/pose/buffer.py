"""A bounded, time-indexed pose buffer: the UAV pose at any camera timestamp.

Position and attitude arrive in different messages at different rates (PX4:
LOCAL_POSITION_NED 30 Hz, ATTITUDE_QUATERNION 50 Hz), so each has its own track and
each is interpolated between the two samples around the query time: position
linearly, attitude by slerp. A time outside the buffer, or inside a gap longer than
``max_gap_us`` (lost telemetry), raises :class:`PoseUnavailableError` saying which.

Each sample may carry the local time it was received; a pose then says when the newest
telemetry it was made of arrived (:attr:`Pose.received_local_us`), which is what lets the
source refuse a pose that is old by the local clock whatever the clock offset claims.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.rotations import quat_slerp, quat_to_matrix
from lifcore.transforms import make_transform

F64 = NDArray[np.float64]


class PoseUnavailableError(LookupError):
    """No trustworthy pose at the asked time (too old, too new/stale, or inside a telemetry gap)."""


class PoseTooOldError(PoseUnavailableError):
    """The telemetry a pose would be made of arrived long before the asked time (a wrong clock offset): waiting
    for more telemetry will not help."""


@dataclass(frozen=True)
class Pose:
    """Body FLU -> world ENU at time ``t_us`` (the buffer's clock).

    ``received_local_us``: local time at which the newest sample used (of the staler track) arrived;
    None when the samples were added without receive times.
    """

    t_us: int
    xyz_world_m: F64
    q_world_from_body: F64  # (w, x, y, z)
    received_local_us: int | None = None

    @property
    def world_from_body(self) -> F64:
        return make_transform(quat_to_matrix(self.q_world_from_body), self.xyz_world_m)


class _Track:
    """Strictly increasing (t_us, value) samples, at most ``capacity`` of them."""

    def __init__(self, name: str, capacity: int) -> None:
        self.name = name
        self.t_us: deque[int] = deque(maxlen=capacity)
        self.values: deque[F64] = deque(maxlen=capacity)
        self.rx_us: deque[int | None] = deque(maxlen=capacity)  # local receive time of each sample

    def add(self, t_us: int, value: F64, rx_us: int | None = None) -> bool:
        if self.t_us and t_us <= self.t_us[-1]:
            return False
        self.t_us.append(int(t_us))
        self.values.append(value)
        self.rx_us.append(rx_us)
        return True

    def clear(self) -> None:
        self.t_us.clear()
        self.values.clear()
        self.rx_us.clear()

    def bracket(self, t_us: int, max_gap_us: int) -> tuple[int, F64, int, F64, int | None]:
        """(t0, v0, t1, v1, rx1) with t0 <= t_us <= t1 (rx1: when the t1 sample arrived), or
        PoseUnavailableError naming why not."""
        if not self.t_us:
            raise PoseUnavailableError(f"no {self.name} telemetry received yet")
        first, last = self.t_us[0], self.t_us[-1]
        if t_us < first:
            raise PoseUnavailableError(
                f"{self.name} at t={t_us} us is older than the buffer, which starts at {first} us "
                f"({(first - t_us) / 1000:.1f} ms later); enlarge the buffer or process frames sooner"
            )
        if t_us > last:
            raise PoseUnavailableError(
                f"{self.name} at t={t_us} us is newer than the latest telemetry ({last} us, "
                f"{(t_us - last) / 1000:.1f} ms stale); wait for telemetry or check the autopilot link"
            )
        i = bisect.bisect_left(self.t_us, t_us)
        if self.t_us[i] == t_us:
            return t_us, self.values[i], t_us, self.values[i], self.rx_us[i]
        t0, t1 = self.t_us[i - 1], self.t_us[i]
        if t1 - t0 > max_gap_us:
            raise PoseUnavailableError(
                f"{self.name} at t={t_us} us falls in a telemetry gap of {(t1 - t0) / 1000:.1f} ms "
                f"(more than {max_gap_us / 1000:.1f} ms): lost messages"
            )
        return t0, self.values[i - 1], t1, self.values[i], self.rx_us[i]


class PoseBuffer:
    """Position and attitude tracks of one UAV; :meth:`at` interpolates both.

    ``capacity`` samples per track (512 at 50 Hz is ~10 s); ``max_gap_us`` is the longest
    interval between two samples that may be interpolated across.
    """

    def __init__(self, capacity: int = 512, max_gap_us: int = 200_000) -> None:
        if capacity < 2:
            raise ValueError(f"pose buffer capacity must be >= 2, got {capacity}")
        self.max_gap_us = int(max_gap_us)
        self._pos = _Track("position", capacity)
        self._att = _Track("attitude", capacity)
        self.out_of_order = 0

    def add_position(self, t_us: int, xyz_world_m: ArrayLike, rx_local_us: int | None = None) -> bool:
        """Store a position (``rx_local_us``: when it arrived, local clock); False (counted) if not after the last."""
        if not self._pos.add(t_us, np.asarray(xyz_world_m, dtype=np.float64).reshape(3).copy(), rx_local_us):
            self.out_of_order += 1
            return False
        return True

    def add_attitude(self, t_us: int, q_world_from_body: ArrayLike, rx_local_us: int | None = None) -> bool:
        """Store an attitude (``rx_local_us``: when it arrived, local clock); False (counted) if not after the last."""
        q = np.asarray(q_world_from_body, dtype=np.float64).reshape(4)
        if not self._att.add(t_us, q / np.linalg.norm(q), rx_local_us):
            self.out_of_order += 1
            return False
        return True

    def clear(self) -> None:
        self._pos.clear()
        self._att.clear()

    @property
    def span_us(self) -> tuple[int, int] | None:
        """(oldest, newest) time at which both tracks have data, or None."""
        if not self._pos.t_us or not self._att.t_us:
            return None
        return max(self._pos.t_us[0], self._att.t_us[0]), min(self._pos.t_us[-1], self._att.t_us[-1])

    def at(self, t_us: int) -> Pose:
        """The pose at ``t_us`` (lerp position, slerp attitude); PoseUnavailableError outside the buffer or in a gap."""
        t0, p0, t1, p1, rx_pos = self._pos.bracket(t_us, self.max_gap_us)
        a = 0.0 if t1 == t0 else (t_us - t0) / (t1 - t0)
        xyz = p0 + a * (p1 - p0)
        t0, q0, t1, q1, rx_att = self._att.bracket(t_us, self.max_gap_us)
        b = 0.0 if t1 == t0 else (t_us - t0) / (t1 - t0)
        received = None if rx_pos is None or rx_att is None else min(rx_pos, rx_att)
        return Pose(int(t_us), xyz, quat_slerp(q0, q1, b), received)
