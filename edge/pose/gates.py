"""Motion gates: position telemetry that no multirotor could fly is rejected before it reaches the buffer.

Each position sample is compared with the last accepted one of the same stream, over the
autopilot's own time step ``dt`` (its stamps, not the arrival jitter):

* speed: ``|p - p_ref| <= max_speed * dt + POSITION_SLACK_M`` and ``|v| <= max_speed``;
* acceleration: ``|p - (p_ref + v_ref dt)| <= max_accel dt² / 2 + POSITION_SLACK_M`` (the position the last
  accepted state predicts; a reported velocity that steps, as a replay's does when it stops, is no violation).

The slack covers estimator noise between two close samples. A 700 m jump in 30 ms fails the speed
gate by four orders of magnitude; a real estimator reset (GPS regained, a few metres) fails it too,
so a sample may also start a new reference: when every sample for :data:`REANCHOR_AFTER_US` has
been rejected and they agree with one another (they pass the gates against each other), the
newest becomes the reference (counted as ``reanchored``). While the genuine stream keeps arriving
its reference stays fresh, so interleaved forgeries can never re-anchor it.

Defaults suit camera multirotors (:class:`MotionLimits`): 40 m/s is over three times PX4's
``MPC_XY_VEL_MAX`` (12 m/s) and ArduPilot's ``WPNAV_SPEED`` (10 m/s) defaults, leaving room for wind;
30 m/s² (about 3 g) is six times PX4's ``MPC_ACC_HOR_MAX`` (5 m/s²). A racing quadrotor, a fixed-wing
or a fast-forwarded replay needs larger limits (``autopilot.max_speed_m_s``, ``autopilot.max_accel_m_s2``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from edge.pose.convert import TelemetryRejectedError

DEFAULT_MAX_SPEED_M_S = 40.0
DEFAULT_MAX_ACCEL_M_S2 = 30.0
POSITION_SLACK_M = 1.0  # estimator noise and 1 cm GLOBAL_POSITION_INT steps, with room to spare
REANCHOR_AFTER_US = 1_000_000


@dataclass(frozen=True)
class MotionLimits:
    """The most a vehicle can do: speed (m/s) and acceleration (m/s²)."""

    max_speed_m_s: float = DEFAULT_MAX_SPEED_M_S
    max_accel_m_s2: float = DEFAULT_MAX_ACCEL_M_S2

    def __post_init__(self) -> None:
        for name in ("max_speed_m_s", "max_accel_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")


@dataclass(frozen=True)
class _Sample:
    t_us: int
    xyz_m: NDArray[np.float64]
    vel_m_s: NDArray[np.float64]


class MotionGate:
    """The speed and acceleration gates of one position stream (see the module docstring)."""

    def __init__(self, limits: MotionLimits, name: str) -> None:
        self.limits = limits
        self.name = name
        self._ref: _Sample | None = None
        self._candidate: _Sample | None = None  # newest rejected sample
        self._candidate_since_us = 0  # first of the run of rejected samples that agree with one another
        self.reanchored = 0

    def reset(self) -> None:
        self._ref = self._candidate = None

    def _violation(self, ref: _Sample, s: _Sample) -> str | None:
        dt_s = (s.t_us - ref.t_us) / 1e6
        lim = self.limits
        jump = float(np.linalg.norm(s.xyz_m - ref.xyz_m))
        if jump > lim.max_speed_m_s * dt_s + POSITION_SLACK_M:
            return f"jumped {jump:.1f} m in {dt_s * 1000:.0f} ms (more than {lim.max_speed_m_s:g} m/s)"
        # where the last accepted state says the vehicle can be: its position moved on at its velocity, give or
        # take what the acceleration limit allows. On the positions, not on the reported velocities: a replay or
        # a landing stops dead (its velocity steps to 0) while its positions stay where a real vehicle can be
        miss = float(np.linalg.norm(s.xyz_m - (ref.xyz_m + ref.vel_m_s * dt_s)))
        if miss > 0.5 * lim.max_accel_m_s2 * dt_s * dt_s + POSITION_SLACK_M:
            return (f"landed {miss:.1f} m from where its last state puts it after {dt_s * 1000:.0f} ms "
                    f"(more than {lim.max_accel_m_s2:g} m/s² allows)")
        return None

    def check(self, t_us: int, xyz_m: ArrayLike, vel_m_s: ArrayLike) -> bool:
        """Accept a sample (it becomes the reference) or raise TelemetryRejectedError (``speed``/``accel``).

        Returns True when the sample re-anchored the gate after a run of rejections. A sample not
        after the reference is let through unchanged: the pose buffer counts it as out of order.
        """
        s = _Sample(int(t_us), np.asarray(xyz_m, dtype=np.float64).reshape(3),
                    np.asarray(vel_m_s, dtype=np.float64).reshape(3))
        speed = float(np.linalg.norm(s.vel_m_s))
        if speed > self.limits.max_speed_m_s:
            raise TelemetryRejectedError("speed", f"{self.name} speed {speed:.1f} m/s exceeds "
                                                  f"{self.limits.max_speed_m_s:g} m/s")
        ref = self._ref
        if ref is None:
            self._ref = s
            return False
        if s.t_us <= ref.t_us:
            return False
        why = self._violation(ref, s)
        if why is None:
            self._ref, self._candidate = s, None
            return False
        cand = self._candidate
        if cand is not None and s.t_us > cand.t_us and self._violation(cand, s) is None:
            self._candidate = s
            if s.t_us - self._candidate_since_us >= REANCHOR_AFTER_US:
                self._ref, self._candidate = s, None  # a real reset of the estimate: follow it
                self.reanchored += 1
                return True
        else:
            self._candidate, self._candidate_since_us = s, s.t_us
        reason = "speed" if why.startswith("jumped") else "accel"
        raise TelemetryRejectedError(reason, f"{self.name} {why}")
