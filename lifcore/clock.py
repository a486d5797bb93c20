"""The local clock in the unit of every ``t_*_us`` here: Unix time, microseconds."""

from __future__ import annotations

import time


def now_us() -> int:
    """Local Unix time, µs (the clock a node's pose source maps to the autopilot's, and the station's)."""
    return time.time_ns() // 1000
