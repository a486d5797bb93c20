"""What a node heard from its peers (DESIGN §2 step 6): bounded in memory, never raising on input.

Items come from :func:`lifcore.mavlink.codec.decode_message` (or :class:`~lifcore.mavlink.codec.LifPacketDecoder`):
LIF_BOXES_3D parts, LIF_CENTERS_2D parts, LIF_UNCERTAINTY_REQUEST and LIF_NODE_STATUS. Positions are world frame
(local ENU metres); times are µs on the swarm's synchronised clock (``t_capture_us`` is the sender's capture
time, ``now_us`` the receiver's clock when the item arrived).

Every part of a frame is usable alone (the codec makes each packet self-contained), so nothing waits for a
frame to complete: a lost part only loses its own records. Kept per sender: its frames (box and centre parts
keyed by ``(t_capture_us, frame_seq)``), its requests and its latest node status. Memory: at most
``max_frames`` frames and requests together (each frame at most 255 box + 255 centre parts), beyond that the
oldest capture of the sender holding the most is evicted, so one flooding peer cannot push the others out;
plus one status and one last-heard time per sysid (at most 256).

Dropped items are counted in :attr:`PeerInbox.counters` by reason: ``own`` (our own sysid: an echo),
``no_sender`` (sysid 0: not from the air), ``stale`` (captured more than ``max_age_us`` before now),
``future`` (more than ``max_future_us`` after now), ``duplicate`` (the same part or request already held: the
radio duplicates packets), ``fused_for_gcs`` (LIF_FUSED_BOXES are for the ground station), ``evicted`` (parts
and requests dropped by the memory bound) and ``invalid`` (not a decoded LIF item). Kept items are counted
by kind in :attr:`PeerInbox.accepted`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lifcore.mavlink.codec import BoxesPart, CentersPart, Decoded, NodeStatus, UncertaintyRequest

F64 = NDArray[np.float64]

DROP_REASONS = ("own", "no_sender", "stale", "future", "duplicate", "fused_for_gcs", "evicted", "invalid")


@dataclass
class _Frame:
    """The parts of one sender frame held so far."""

    t_capture_us: int
    frame_seq: int
    boxes: dict[int, BoxesPart] = field(default_factory=dict)
    centres: dict[int, CentersPart] = field(default_factory=dict)
    box_part_count: int = 0
    centre_part_count: int = 0
    last_arrival_us: int = 0

    @property
    def n_parts(self) -> int:
        return len(self.boxes) + len(self.centres)


@dataclass(frozen=True)
class PeerData:
    """Everything usable from the peers for one ego frame: one frame per peer, world frame.

    ``peers``: sysids whose frame was used, ascending (a frame that carried nothing -- an empty LIF_BOXES_3D --
    is used and contributes no records); ``counts``: sysid -> (boxes, centres) contributed; ``arrival_us``:
    sysid -> latest arrival (receiver clock) of that frame's parts; ``t_capture_us``: sysid -> the frame's
    capture time; ``missing_parts``: sysid -> parts announced by ``part_count`` but not received.
    """

    boxes_world: F64  # (N, 7) [x, y, z, l, w, h, yaw], geometric centre
    box_scores: F64  # (N,)
    centres_xy_world_m: F64  # (K, 2) projected 2D centres
    centre_confidences: F64  # (K,)
    peers: tuple[int, ...] = ()
    counts: dict[int, tuple[int, int]] = field(default_factory=dict)
    arrival_us: dict[int, int] = field(default_factory=dict)
    t_capture_us: dict[int, int] = field(default_factory=dict)
    missing_parts: dict[int, int] = field(default_factory=dict)

    @property
    def empty(self) -> bool:
        """True when no box and no centre was received."""
        return len(self.box_scores) == 0 and len(self.centre_confidences) == 0


def _is_uint(v: object, top: int) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool) and 0 <= int(v) <= top


def _valid(item: object) -> bool:
    """Whether ``item`` looks like what the codec's decoders return (shapes and types; values are the codec's)."""
    try:
        if isinstance(item, NodeStatus):
            return _is_uint(item.sender_sysid, 255)
        if isinstance(item, UncertaintyRequest):
            return (_is_uint(item.sender_sysid, 255) and _is_uint(item.t_capture_us, 2**64 - 1)
                    and _is_uint(item.frame_seq, 2**16 - 1)
                    and isinstance(item.mask, np.ndarray) and item.mask.ndim == 2)
        if isinstance(item, BoxesPart | CentersPart):
            h = item.header
            if not (_is_uint(h.sender_sysid, 255) and _is_uint(h.t_capture_us, 2**64 - 1)
                    and _is_uint(h.frame_seq, 2**16 - 1) and _is_uint(h.part_index, 254)
                    and _is_uint(h.part_count, 255)):
                return False
            if isinstance(item, BoxesPart):
                b, s = np.asarray(item.boxes_world), np.asarray(item.scores)
                return b.ndim == 2 and b.shape[1] == 7 and s.shape == (len(b),)
            c, s = np.asarray(item.centers_world_xy_m), np.asarray(item.confidences)
            return c.ndim == 2 and c.shape[1] == 2 and s.shape == (len(c),)
    except Exception:  # a malformed object must cost one item, not the node
        return False
    return False


class PeerInbox:
    """A node's received peer items, per sender; see the module docstring for what is kept and dropped."""

    def __init__(self, own_sysid: int, max_age_us: int = 1_000_000, max_future_us: int = 200_000,
                 max_frames: int = 256) -> None:
        if max_frames < 1 or max_age_us < 0 or max_future_us < 0:
            raise ValueError(f"max_frames must be >= 1 and the ages >= 0, got {max_frames}, {max_age_us}, "
                             f"{max_future_us}")
        self.own_sysid = int(own_sysid)
        self.max_age_us = int(max_age_us)
        self.max_future_us = int(max_future_us)
        self.max_frames = int(max_frames)
        self.counters: Counter[str] = Counter()  # drops by reason (DROP_REASONS)
        self.accepted: Counter[str] = Counter()  # kept items by kind
        self._frames: dict[int, dict[tuple[int, int], _Frame]] = {}
        self._requests: dict[int, dict[tuple[int, int], tuple[UncertaintyRequest, int]]] = {}
        self._status: dict[int, tuple[NodeStatus, int]] = {}
        self._last_heard: dict[int, int] = {}

    def __len__(self) -> int:
        """Frames and requests held (what ``max_frames`` bounds)."""
        return sum(map(len, self._frames.values())) + sum(map(len, self._requests.values()))

    @property
    def n_items(self) -> int:
        """Box parts, centre parts and requests held (node statuses not included)."""
        return sum(f.n_parts for fr in self._frames.values() for f in fr.values()) + \
            sum(map(len, self._requests.values()))

    # --- input ---------------------------------------------------------------------------------------------------

    def _drop(self, reason: str, n: int = 1) -> bool:
        self.counters[reason] += n
        return False

    def add(self, item: Decoded, now_us: int) -> bool:
        """Take one decoded item that arrived at ``now_us``; True if kept, else the reason is counted. Never raises."""
        if not _valid(item):
            return self._drop("invalid")
        now = int(now_us)
        if isinstance(item, NodeStatus):
            sender = int(item.sender_sysid)
        elif isinstance(item, UncertaintyRequest):
            sender = int(item.sender_sysid)
        else:
            sender = int(item.header.sender_sysid)
        if sender == self.own_sysid:
            return self._drop("own")
        if sender == 0:
            return self._drop("no_sender")
        if isinstance(item, NodeStatus):
            self._status[sender] = (item, now)
            return self._keep(sender, item.kind, now)
        if isinstance(item, BoxesPart) and item.fused:
            return self._drop("fused_for_gcs")
        t = int(item.t_capture_us if isinstance(item, UncertaintyRequest) else item.header.t_capture_us)
        if t < now - self.max_age_us:
            return self._drop("stale")
        if t > now + self.max_future_us:
            return self._drop("future")
        if isinstance(item, UncertaintyRequest):
            reqs = self._requests.setdefault(sender, {})
            key = (t, int(item.frame_seq))
            if key in reqs:
                return self._drop("duplicate")
            reqs[key] = (item, now)
            return self._bound(now, ("request", sender, key)) and self._keep(sender, item.kind, now)
        h = item.header
        key = (t, int(h.frame_seq))
        frames = self._frames.setdefault(sender, {})
        frame = frames.get(key)
        if frame is None:
            frame = frames[key] = _Frame(t, int(h.frame_seq))
        parts: dict = frame.boxes if isinstance(item, BoxesPart) else frame.centres
        if int(h.part_index) in parts:
            return self._drop("duplicate")
        parts[int(h.part_index)] = item
        if isinstance(item, BoxesPart):
            frame.box_part_count = max(frame.box_part_count, int(h.part_count))
        else:
            frame.centre_part_count = max(frame.centre_part_count, int(h.part_count))
        frame.last_arrival_us = max(frame.last_arrival_us, now)
        return self._bound(now, ("frame", sender, key)) and self._keep(sender, item.kind, now)

    def _keep(self, sender: int, kind: str, now: int) -> bool:
        self.accepted[kind] += 1
        self._last_heard[sender] = max(self._last_heard.get(sender, now), now)
        return True

    def _bound(self, now: int, added: tuple[str, int, tuple[int, int]]) -> bool:
        """Enforce ``max_frames``; False if the entry just added was the one evicted."""
        if len(self) <= self.max_frames:
            return True
        self.prune(now)
        added_kept = True
        while len(self) > self.max_frames:
            sizes = {s: len(self._frames.get(s, {})) + len(self._requests.get(s, {}))
                     for s in set(self._frames) | set(self._requests)}
            sender = max(sizes, key=lambda s: (sizes[s], s))
            cands = [(k, "frame") for k in self._frames.get(sender, {})]
            cands += [(k, "request") for k in self._requests.get(sender, {})]
            key, what = min(cands)  # oldest capture time (then frame_seq; frames before requests)
            if what == "frame":
                frame = self._frames[sender].pop(key)
                self._drop("evicted", frame.n_parts)
            else:
                self._requests[sender].pop(key)
                self._drop("evicted")
            if (what, sender, key) == added:
                added_kept = False
        self._forget_empty()
        return added_kept

    def _forget_empty(self) -> None:
        for table in (self._frames, self._requests):
            for s in [s for s, v in table.items() if not v]:
                del table[s]

    def prune(self, now_us: int) -> None:
        """Forget frames and requests captured more than ``max_age_us`` before ``now_us``, and statuses that
        arrived that long ago (the last-heard times stay, for :meth:`peers_heard`)."""
        oldest = int(now_us) - self.max_age_us
        for frames in self._frames.values():
            for k in [k for k in frames if k[0] < oldest]:
                del frames[k]
        for reqs in self._requests.values():
            for k in [k for k in reqs if k[0] < oldest]:
                del reqs[k]
        for s in [s for s, (_, arrival) in self._status.items() if arrival < oldest]:
            del self._status[s]
        self._forget_empty()

    # --- output --------------------------------------------------------------------------------------------------

    def requests_for(self, t_capture_us: int, tolerance_us: int) -> list[UncertaintyRequest]:
        """Each peer's latest request captured within ``tolerance_us`` of the ego frame's ``t_capture_us``,
        by ascending sysid."""
        t, tol = int(t_capture_us), int(tolerance_us)
        out = []
        for sender in sorted(self._requests):
            near = [(k[0], arrival, k[1]) for k, (_, arrival) in self._requests[sender].items() if abs(k[0] - t) <= tol]
            if near:
                best = max(near)
                out.append(self._requests[sender][(best[0], best[2])][0])
        return out

    def collect(self, t_capture_us: int, tolerance_us: int) -> PeerData:
        """Every received box and centre of each peer's frame closest to ``t_capture_us`` (within
        ``tolerance_us``; ties: the later capture). Missing parts contribute nothing; the rest still counts."""
        t, tol = int(t_capture_us), int(tolerance_us)
        boxes, scores, pts, confs = [], [], [], []
        peers, counts, arrival, t_cap, missing = [], {}, {}, {}, {}
        for sender in sorted(self._frames):
            near = [f for f in self._frames[sender].values() if abs(f.t_capture_us - t) <= tol]
            if not near:
                continue
            f = min(near, key=lambda f: (abs(f.t_capture_us - t), -f.t_capture_us, -f.n_parts, f.frame_seq))
            nb = nc = 0
            for k in sorted(f.boxes):
                p = f.boxes[k]
                boxes.append(np.asarray(p.boxes_world, dtype=np.float64).reshape(-1, 7))
                scores.append(np.asarray(p.scores, dtype=np.float64).reshape(-1))
                nb += len(p.scores)
            for k in sorted(f.centres):
                p = f.centres[k]
                pts.append(np.asarray(p.centers_world_xy_m, dtype=np.float64).reshape(-1, 2))
                confs.append(np.asarray(p.confidences, dtype=np.float64).reshape(-1))
                nc += len(p.confidences)
            peers.append(sender)
            counts[sender] = (nb, nc)
            arrival[sender] = f.last_arrival_us
            t_cap[sender] = f.t_capture_us
            missing[sender] = (max(f.box_part_count - len(f.boxes), 0) if f.boxes else 0) + \
                (max(f.centre_part_count - len(f.centres), 0) if f.centres else 0)

        def cat(xs: list[F64], shape: tuple[int, ...]) -> F64:
            return np.concatenate(xs) if xs else np.zeros(shape)

        return PeerData(cat(boxes, (0, 7)), cat(scores, (0,)), cat(pts, (0, 2)), cat(confs, (0,)), tuple(peers),
                        counts, arrival, t_cap, missing)

    def peers_heard(self, now_us: int, window_us: int = 2_000_000) -> int:
        """Peers with any item kept (node status included) that arrived in the last ``window_us`` before ``now_us``."""
        oldest = int(now_us) - int(window_us)
        return sum(1 for arrival in self._last_heard.values() if arrival >= oldest)

    def status_of(self, sysid: int) -> NodeStatus | None:
        """The latest LIF_NODE_STATUS heard from ``sysid`` (None if none is held)."""
        got = self._status.get(int(sysid))
        return got[0] if got else None
