"""The autopilot clock offset: TIMESYNC round trips, else telemetry arrival times, else SYSTEM_TIME.

``offset_ns = autopilot clock - local clock``; the autopilot clock is its boot time, the one
every telemetry ``time_boot_ms`` is stamped with. Three estimates, best first (:attr:`ClockSync.source`):

``timesync``
    A TIMESYNC request leaves with ``ts1 = local send time``; the autopilot answers ``tc1 = its
    time``; with the reply received at ``t_rx`` the offset is ``tc1 - (ts1 + t_rx) / 2``, wrong by
    at most half the round trip. Only the replies with the lowest RTT of a sliding window are
    used: queueing delay only ever adds to the RTT, so the fastest replies are the symmetric ones.
``arrival``
    For an autopilot that does not answer TIMESYNC (a MAVSDK ``TelemetryServer``, some
    bridges): each telemetry sample was stamped before it arrived, so ``boot - t_rx`` is at most
    the true offset, short by the link latency. The largest value of the last
    :data:`ARRIVAL_WINDOW_NS` (the least delayed sample) is used: a few ms on an onboard link,
    and needing no agreement between the two computers' Unix clocks.
``system_time``
    SYSTEM_TIME's Unix time against its boot time: only meaningful when both computers keep
    Unix time (GPS, NTP), so it is the last resort, used before any telemetry has arrived.

No estimate is ever taken from a zero or non-increasing boot time: MAVSDK's SYSTEM_TIME carries
``time_boot_ms = 0``, which would put the autopilot clock at the Unix epoch.
"""

from __future__ import annotations

from collections import deque

import numpy as np

ARRIVAL_WINDOW_NS = 5_000_000_000  # long enough to see a low-latency sample, short against drift (~50 µs/s)
MIN_UNIX_US = 1_420_070_400_000_000  # 2015-01-01: an earlier "Unix" time is a clock that was never set
CLOCK_SOURCES: tuple[str, ...] = ("timesync", "arrival", "system_time", "none")


class ClockSync:
    """Estimator of the autopilot clock offset (see the module docstring for the three sources)."""

    def __init__(self, window: int = 32, best_fraction: float = 0.25, max_rtt_ns: int = 100_000_000) -> None:
        self.window = window
        self.best_fraction = best_fraction
        self.max_rtt_ns = max_rtt_ns
        self._samples: deque[tuple[int, int]] = deque(maxlen=window)  # (rtt_ns, offset_ns)
        self._pending: deque[int] = deque(maxlen=64)  # ts1 of requests in flight
        # sliding-window maximum of (t_rx_ns, boot - rx): offsets strictly decrease from left to right
        self._arrival: deque[tuple[int, int]] = deque()
        self._last_arrival_boot_ns = 0
        self._coarse_offset_ns: int | None = None
        self._last_system_boot_ms = 0
        self.rejected = 0
        self.ignored_boot_times = 0  # zero or non-increasing boot times not used (counted, for the status)

    def note_request(self, ts1_local_ns: int) -> None:
        """Remember a request we sent, so that only replies to our own requests are used."""
        self._pending.append(int(ts1_local_ns))

    def on_reply(self, tc1_ns: int, ts1_ns: int, t_rx_local_ns: int) -> bool:
        """Use one TIMESYNC reply; False (counted) if it answers no request of ours or took too long."""
        if ts1_ns not in self._pending:
            self.rejected += 1
            return False
        self._pending.remove(ts1_ns)
        rtt = int(t_rx_local_ns) - int(ts1_ns)
        if rtt < 0 or rtt > self.max_rtt_ns or tc1_ns <= 0:
            self.rejected += 1
            return False
        self._samples.append((rtt, int(tc1_ns) - (int(ts1_ns) + int(t_rx_local_ns)) // 2))
        return True

    def on_telemetry(self, t_boot_us: int, t_rx_local_ns: int) -> bool:
        """A telemetry sample's boot time and its arrival: the fallback without TIMESYNC answers.

        False (counted in :attr:`ignored_boot_times`) for a zero boot time or one not after the
        last one used: a repeated stamp says nothing new, and a zero is no clock at all.
        """
        boot_ns = int(t_boot_us) * 1000
        if boot_ns <= 0 or boot_ns <= self._last_arrival_boot_ns:
            self.ignored_boot_times += 1
            return False
        self._last_arrival_boot_ns = boot_ns
        rx = int(t_rx_local_ns)
        off = boot_ns - rx
        while self._arrival and self._arrival[-1][1] <= off:
            self._arrival.pop()  # an older sample with a lower bound can never be the maximum again
        self._arrival.append((rx, off))
        while self._arrival[0][0] < rx - ARRIVAL_WINDOW_NS:
            self._arrival.popleft()
        return True

    def on_system_time(self, time_unix_us: int, time_boot_ms: int, t_rx_local_ns: int) -> bool:
        """SYSTEM_TIME: a coarse (~ms) last-resort offset; False (not used) for a zero or non-increasing
        boot time or a Unix time before 2015 (no GPS/NTP yet).

        Only meaningful when the local clock is Unix time (it is: ``time.time_ns``).
        """
        if time_boot_ms <= 0 or time_boot_ms <= self._last_system_boot_ms:
            self.ignored_boot_times += 1
            return False
        if time_unix_us < MIN_UNIX_US:
            return False
        self._last_system_boot_ms = int(time_boot_ms)
        self._coarse_offset_ns = int(time_boot_ms) * 1_000_000 - int(time_unix_us) * 1000
        return True

    @property
    def source(self) -> str:
        """Which estimate :meth:`offset_ns` uses: ``timesync``, ``arrival``, ``system_time`` or ``none``."""
        if self._samples:
            return "timesync"
        if self._arrival:
            return "arrival"
        if self._coarse_offset_ns is not None:
            return "system_time"
        return "none"

    @property
    def synced(self) -> bool:
        return self.source != "none"

    @property
    def precise(self) -> bool:
        """True once TIMESYNC replies are in (sub-millisecond); False on the fallbacks."""
        return bool(self._samples)

    def best_rtt_ns(self) -> int | None:
        return min(r for r, _ in self._samples) if self._samples else None

    def offset_ns(self) -> int:
        """Autopilot minus local clock; LookupError before any TIMESYNC reply, telemetry or SYSTEM_TIME."""
        if self._samples:
            s = sorted(self._samples)
            k = max(1, int(len(s) * self.best_fraction))
            return int(np.median([off for _, off in s[:k]]))
        if self._arrival:
            return self._arrival[0][1]
        if self._coarse_offset_ns is not None:
            return self._coarse_offset_ns
        raise LookupError("autopilot clock offset unknown: no TIMESYNC reply, telemetry or SYSTEM_TIME received yet")

    def reset(self) -> None:
        """Forget everything (the autopilot rebooted)."""
        self._samples.clear()
        self._pending.clear()
        self._arrival.clear()
        self._last_arrival_boot_ns = 0
        self._coarse_offset_ns = None
        self._last_system_boot_ms = 0
