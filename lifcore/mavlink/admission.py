"""How much checking work a receiver spends per source address: token buckets, so one source cannot starve others.

A datagram that passed the cheap first-bytes checks (:meth:`~lifcore.mavlink.secure_link.SecureLink.accept_datagram`)
costs an HMAC, and if it is genuine a pymavlink parse and the receiver's own work. Each frame about to be checked
takes one token from its source's bucket (source = the sender's ``(host, port)``); without one the datagram is
dropped unchecked (``over_budget``). Sources are trusted only once one of their frames verified:

* **unverified** sources get a small bucket each (:data:`UNVERIFIED`) and, together, one shared bucket
  (:data:`UNVERIFIED_TOTAL`): a flood from many ports costs no more than one from a few;
* **verified** sources (a frame from them passed the HMAC) get a large bucket each (:data:`VERIFIED`): a router
  relaying a whole swarm is one source.

Both tables are bounded (:data:`MAX_SOURCES`; the oldest entry goes first), so a flood from ever new ports cannot
grow them; an evicted unverified source starts again with a full small bucket, still inside the shared one.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

Source = tuple[str, int]


@dataclass(frozen=True)
class Budget:
    """A token bucket: ``rate_per_s`` tokens a second, at most ``burst`` saved up."""

    rate_per_s: float
    burst: float

    def __post_init__(self) -> None:
        if not (self.rate_per_s >= 0 and self.burst >= 1):
            raise ValueError(f"a budget needs rate_per_s >= 0 and burst >= 1, got {self.rate_per_s}, {self.burst}")


# a UAV sends ~20-50 datagrams/s; before its first verified frame it needs only that one frame to get through
UNVERIFIED = Budget(rate_per_s=50.0, burst=50.0)
# every unverified source together: ~1000 HMACs/s is ~5 ms of CPU a second
UNVERIFIED_TOTAL = Budget(rate_per_s=1000.0, burst=250.0)
# a verified source may be a router relaying 100+ UAVs (~2000 datagrams/s, in bursts of one instant)
VERIFIED = Budget(rate_per_s=20000.0, burst=5000.0)
MAX_SOURCES = 4096


def _take(bucket: list[float], budget: Budget, now: float, n: int) -> bool:
    """Refill ``bucket`` ([tokens, last refill time]) to ``now`` and take ``n`` tokens if it holds them."""
    tokens = min(budget.burst, bucket[0] + (now - bucket[1]) * budget.rate_per_s)
    bucket[1] = now
    if tokens < n:
        bucket[0] = tokens
        return False
    bucket[0] = tokens - n
    return True


class SourceBudgets:
    """Per-source token buckets (see the module docstring); ``clock`` in seconds (monotonic)."""

    def __init__(self, unverified: Budget = UNVERIFIED, unverified_total: Budget = UNVERIFIED_TOTAL,
                 verified: Budget = VERIFIED, max_sources: int = MAX_SOURCES,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if max_sources < 1:
            raise ValueError(f"max_sources must be >= 1, got {max_sources}")
        self.unverified, self.unverified_total, self.verified = unverified, unverified_total, verified
        self.max_sources = max_sources
        self.clock = clock
        self._unverified: dict[Source, list[float]] = {}  # insertion order = age: the first goes first
        self._verified: dict[Source, list[float]] = {}
        self._pool = [unverified_total.burst, clock()]

    def take(self, source: Source, n: int = 1) -> bool:
        """Whether ``source`` may have ``n`` more frames checked now (the tokens are taken if so)."""
        now = self.clock()
        bucket = self._verified.get(source)
        if bucket is not None:
            return _take(bucket, self.verified, now, n)
        bucket = self._unverified.get(source)
        if bucket is None:
            if len(self._unverified) >= self.max_sources:
                del self._unverified[next(iter(self._unverified))]
            bucket = self._unverified[source] = [self.unverified.burst, now]
        if not _take(bucket, self.unverified, now, n):
            return False
        if not _take(self._pool, self.unverified_total, now, n):
            bucket[0] += n  # not spent: the shared bucket said no
            return False
        return True

    def mark_verified(self, source: Source) -> None:
        """A frame from ``source`` verified: it gets the verified budget from now on."""
        if source in self._verified:
            return
        self._unverified.pop(source, None)
        if len(self._verified) >= self.max_sources:
            del self._verified[next(iter(self._verified))]
        self._verified[source] = [self.verified.burst, self.clock()]

    def is_verified(self, source: Source) -> bool:
        return source in self._verified

    @property
    def n_sources(self) -> tuple[int, int]:
        """(unverified, verified) sources tracked."""
        return len(self._unverified), len(self._verified)
