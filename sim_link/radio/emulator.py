"""The loopback UDP radio mesh: every packet a node sends reaches every other node, through its link model.

Node ``k`` (0 .. N-1; by convention the vehicles first, then the GCS) talks to the
emulator on ``127.0.0.1:base_port + k`` with one UDP socket (``udpout:`` in pymavlink
terms). The emulator learns the node's address from its first packet (or takes a fixed
one, for a node that listens with ``udpin``) and, from that same port, delivers what
the other nodes sent, each copy delayed, dropped, duplicated or reordered by the model
of the directed link ``src -> dst``. One thread, a scheduler heap, bounded waits.
"""

from __future__ import annotations

import heapq
import itertools
import select
import socket
import threading
import time
from collections.abc import Mapping, Sequence

from lifcore.background import BackgroundThread
from lifcore.link_model import LinkModel, LinkParams, link_rng

MAX_DATAGRAM = 65535
MAX_WAIT_S = 0.05


class RadioEmulator(BackgroundThread):
    """A full mesh among ``len(names)`` nodes on ``127.0.0.1:base_port + k``.

    ``params`` is the default link; ``overrides[(src, dst)]`` replaces it for one
    directed link; ``node_addrs[k]`` fixes where node k receives (else learned).
    ``base_port = 0`` picks free ports (see :attr:`ports`).
    """

    def __init__(
        self,
        names: Sequence[str],
        base_port: int = 0,
        params: LinkParams | None = None,
        overrides: Mapping[tuple[int, int], LinkParams] | None = None,
        node_addrs: Mapping[int, tuple[str, int]] | None = None,
        seed: int = 0,
        host: str = "127.0.0.1",
    ) -> None:
        if len(names) < 2:
            raise ValueError(f"a radio mesh needs at least 2 nodes, got {len(names)}")
        self.names = list(names)
        n = len(names)
        params = params or LinkParams()
        overrides = dict(overrides or {})
        for (i, j) in overrides:
            if not (0 <= i < n and 0 <= j < n and i != j):
                raise ValueError(f"link override ({i}, {j}) does not name two different nodes of 0..{n - 1}")
        self.links: dict[tuple[int, int], LinkModel] = {
            (i, j): LinkModel(overrides.get((i, j), params), link_rng(seed, i, j))
            for i in range(n) for j in range(n) if i != j
        }
        self.socks: list[socket.socket] = []
        for k in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, 0 if base_port == 0 else base_port + k))
            s.setblocking(False)
            self.socks.append(s)
        self.ports = [s.getsockname()[1] for s in self.socks]
        self.node_addrs: dict[int, tuple[str, int]] = dict(node_addrs or {})
        self._fixed = set(self.node_addrs)
        self._heap: list[tuple[float, int, int, bytes]] = []  # (due, seq, dst, data)
        self._seq = itertools.count()
        self.undeliverable = 0  # packets for a node whose address is not known yet
        BackgroundThread.__init__(self)
        self._lock = threading.Lock()

    def _offer(self, src: int, data: bytes, now_s: float) -> None:
        for dst in range(len(self.names)):
            if dst == src:
                continue
            for due in self.links[(src, dst)].deliveries(now_s, len(data)):
                heapq.heappush(self._heap, (due, next(self._seq), dst, data))

    def _deliver_due(self, now_s: float) -> None:
        while self._heap and self._heap[0][0] <= now_s:  # bounded: each pass pops one
            _, _, dst, data = heapq.heappop(self._heap)
            addr = self.node_addrs.get(dst)
            if addr is None:
                self.undeliverable += 1
                continue
            try:
                self.socks[dst].sendto(data, addr)
            except OSError:
                self.undeliverable += 1

    def run(self, duration_s: float) -> None:
        """Forward for ``duration_s`` seconds (or until :meth:`stop`)."""
        t_end = time.monotonic() + duration_s
        index = {s: k for k, s in enumerate(self.socks)}
        while not self._stop.is_set():  # bounded by t_end
            now = time.monotonic()
            if now >= t_end:
                break
            with self._lock:
                self._deliver_due(now)
                next_due = self._heap[0][0] if self._heap else now + MAX_WAIT_S
            wait = min(MAX_WAIT_S, max(0.0, next_due - time.monotonic()), t_end - now)
            ready, _, _ = select.select(self.socks, [], [], max(0.0, wait))
            for s in ready:
                k = index[s]
                for _ in range(64):  # drain a little, bounded, then let deliveries run
                    try:
                        data, addr = s.recvfrom(MAX_DATAGRAM)
                    except (BlockingIOError, ConnectionError):
                        break
                    if k not in self._fixed:
                        self.node_addrs[k] = addr
                    with self._lock:
                        self._offer(k, data, time.monotonic())

    def start(self, duration_s: float) -> None:
        self._start_thread(self.run, "radio", duration_s)

    def close(self) -> None:
        self.stop()
        for s in self.socks:
            s.close()

    def stats(self) -> dict[str, dict[str, int]]:
        """Per directed link ``"src->dst"``: packets/bytes offered and delivered, losses by cause, dups, reorders."""
        with self._lock:
            return {f"{self.names[i]}->{self.names[j]}": dict(m.counters) for (i, j), m in self.links.items()}

    def table(self) -> str:
        """The stats as a fixed-width text table."""
        cols = ("offered", "delivered", "lost_random", "lost_burst", "lost_queue", "duplicated", "reordered",
                "offered_bytes", "delivered_bytes")
        rows = [f"{'link':<16}" + "".join(f"{c:>16}" for c in cols)]
        for name, c in self.stats().items():
            rows.append(f"{name:<16}" + "".join(f"{c[k]:>16}" for k in cols))
        return "\n".join(rows)
