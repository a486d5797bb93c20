"""What one directed radio link does to each packet (pure; all randomness from one seeded generator).

For a packet of ``size`` bytes offered at time ``now``:

1. the byte-rate cap: it waits until the link is free and then takes ``size / rate``
   seconds to transmit (a FIFO queue); if the queue already holds more than
   ``queue_limit_bytes`` the packet is tail-dropped (``lost_queue``);
2. loss: independent (Bernoulli ``loss``), and bursty by a Gilbert-Elliott chain whose
   state changes once per packet (good -> bad with ``ge_p_enter_bad``, bad -> good with
   ``ge_p_leave_bad``; loss ``ge_loss_bad`` in the bad state, ``ge_loss_good`` in the good);
3. delay: ``latency_ms`` + |N(0, jitter_ms)|; with probability ``reorder`` a further
   ``reorder_delay_ms`` (so later packets overtake it);
4. with probability ``duplicate`` a second copy follows ``duplicate_gap_ms`` later.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class LinkParams:
    """The behaviour of one directed link (defaults: a perfect link with 1 ms latency)."""

    latency_ms: float = 1.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    ge_p_enter_bad: float = 0.0
    ge_p_leave_bad: float = 1.0
    ge_loss_bad: float = 1.0
    ge_loss_good: float = 0.0
    duplicate: float = 0.0
    duplicate_gap_ms: float = 0.5
    reorder: float = 0.0
    reorder_delay_ms: float = 10.0
    rate_bytes_s: float = math.inf
    queue_limit_bytes: int = 65536

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and math.isnan(v):
                raise ValueError(f"link parameter {f.name} is NaN")
        for name in ("loss", "ge_p_enter_bad", "ge_p_leave_bad", "ge_loss_bad", "ge_loss_good", "duplicate", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"link parameter {name} = {v} must be a probability in [0, 1]")
        for name in ("latency_ms", "jitter_ms", "duplicate_gap_ms", "reorder_delay_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"link parameter {name} = {getattr(self, name)} must be >= 0")
        if self.rate_bytes_s <= 0:
            raise ValueError(f"link rate cap {self.rate_bytes_s} B/s must be > 0 (use inf for none)")
        if self.ge_p_enter_bad > 0 and self.ge_p_leave_bad == 0:
            raise ValueError("ge_p_leave_bad = 0 with ge_p_enter_bad > 0 would make the link fail forever")

    @classmethod
    def bursty(cls, loss: float, mean_burst: float, **kwargs: float) -> LinkParams:
        """A Gilbert link (every packet lost in the bad state) with a long-run ``loss`` rate and mean burst length."""
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss rate {loss} must be in [0, 1)")
        if mean_burst < 1.0:
            raise ValueError(f"mean burst length {mean_burst} must be >= 1 packet")
        leave = 1.0 / mean_burst
        # stationary P(bad) = enter / (enter + leave) = loss
        enter = leave * loss / (1.0 - loss)
        return cls(ge_p_enter_bad=min(1.0, enter), ge_p_leave_bad=leave, ge_loss_bad=1.0, **kwargs)

    @property
    def expected_loss(self) -> float:
        """Long-run fraction of packets lost (queue drops excluded)."""
        e, lv = self.ge_p_enter_bad, self.ge_p_leave_bad
        p_bad = e / (e + lv) if e + lv > 0 else 0.0
        ge = p_bad * self.ge_loss_bad + (1.0 - p_bad) * self.ge_loss_good
        return 1.0 - (1.0 - self.loss) * (1.0 - ge)


class LinkModel:
    """The state of one directed link: Gilbert-Elliott state, transmit queue, counters."""

    COUNTERS = ("offered", "offered_bytes", "delivered", "delivered_bytes", "lost_random", "lost_burst",
                "lost_queue", "duplicated", "reordered")

    def __init__(self, params: LinkParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng
        self.bad = False
        self._free_at_s = -math.inf
        self.counters: dict[str, int] = dict.fromkeys(self.COUNTERS, 0)

    def deliveries(self, now_s: float, size_bytes: int) -> list[float]:
        """Times at which copies of a packet offered at ``now_s`` arrive (empty when it is lost)."""
        p, c, r = self.params, self.counters, self.rng
        c["offered"] += 1
        c["offered_bytes"] += size_bytes
        # the chain steps for every packet, lost or not, so bursts are in packets
        if self.bad:
            self.bad = r.random() >= p.ge_p_leave_bad
        else:
            self.bad = r.random() < p.ge_p_enter_bad
        start_s = max(now_s, self._free_at_s)
        if math.isfinite(p.rate_bytes_s):
            if (start_s - now_s) * p.rate_bytes_s > p.queue_limit_bytes:
                c["lost_queue"] += 1
                return []
            self._free_at_s = start_s + size_bytes / p.rate_bytes_s
            sent_s = self._free_at_s
        else:
            sent_s = now_s
        if r.random() < (p.ge_loss_bad if self.bad else p.ge_loss_good):
            c["lost_burst"] += 1
            return []
        if r.random() < p.loss:
            c["lost_random"] += 1
            return []
        delay_s = (p.latency_ms + abs(r.normal(0.0, p.jitter_ms)) if p.jitter_ms > 0 else p.latency_ms) / 1000.0
        if p.reorder > 0 and r.random() < p.reorder:
            c["reordered"] += 1
            delay_s += p.reorder_delay_ms / 1000.0
        out = [sent_s + delay_s]
        if p.duplicate > 0 and r.random() < p.duplicate:
            c["duplicated"] += 1
            out.append(out[0] + p.duplicate_gap_ms / 1000.0)
        c["delivered"] += len(out)
        c["delivered_bytes"] += len(out) * size_bytes
        return out


def link_rng(seed: int, src: int, dst: int) -> np.random.Generator:
    """An independent, reproducible generator for the link src -> dst."""
    return np.random.default_rng([int(seed), int(src), int(dst)])
