"""What a node heard from its peers (DESIGN §2 step 6): bounded in memory, never raising on input.

Items come from :func:`lifcore.mavlink.codec.decode_message` (or :class:`~lifcore.mavlink.codec.LifPacketDecoder`):
LIF_BOXES_3D parts, LIF_CENTERS_2D parts, LIF_UNCERTAINTY_REQUEST and LIF_NODE_STATUS. Positions are world frame
(local ENU metres); times are µs on the swarm's synchronised clock (``t_capture_us`` is the sender's capture
time, ``now_us`` the receiver's clock when the item arrived).

Every part of a frame is usable alone (the codec makes each packet self-contained), so nothing waits for a
frame to complete: a lost part only loses its own records. Kept per sender: its frames (box and centre parts
keyed by ``(t_capture_us, frame_seq)``), its requests and its latest node status. Frames and requests are held
by one :class:`~lifcore.mavlink.collector.PartCollector` (a request is a one-part frame on its own channel).
Memory: at most ``max_frames`` frames and requests together (each frame at most 255 box + 255 centre parts),
beyond that the oldest capture of the sender holding the most is evicted, so one flooding peer cannot push the
others out; plus one status and one last-heard time per sysid (at most 256).

Dropped items are counted in :attr:`PeerInbox.counters` by reason: ``own`` (our own sysid: an echo),
``no_sender`` (sysid 0: not from the air), ``stale`` (captured more than ``max_age_us`` before now),
``future`` (more than ``max_future_us`` after now), ``duplicate`` (the same part or request already held: the
radio duplicates packets), ``fused_for_gcs`` (LIF_FUSED_BOXES are for the ground station), ``evicted`` (parts
and requests dropped by the memory bound), ``inconsistent`` (a part whose part_count disagrees with the one its
frame's first part of that kind announced) and ``invalid`` (not a decoded LIF item, or a part index outside
its part_count). Kept items are counted by kind in :attr:`PeerInbox.accepted`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lifcore.mavlink.codec import BoxesPart, CentersPart, Decoded, NodeStatus, UncertaintyRequest
from lifcore.mavlink.collector import KEPT, FrameKey, PartCollector

F64 = NDArray[np.float64]

DROP_REASONS = ("own", "no_sender", "stale", "future", "duplicate", "fused_for_gcs", "evicted", "inconsistent",
                "invalid")
REQUEST = "request"  # the collector channel of requests (a sender's answer parts use the default channel)
BOXES, CENTRES, REQUESTS = "boxes_3d", "centers_2d", "uncertainty_request"  # the collector streams: item kinds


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
        if isinstance(item, BoxesPart | CentersPart):  # part index and count: checked by the collector
            h = item.header
            if not (_is_uint(h.sender_sysid, 255) and _is_uint(h.t_capture_us, 2**64 - 1)
                    and _is_uint(h.frame_seq, 2**16 - 1)):
                return False
            if isinstance(item, BoxesPart):
                b, s = np.asarray(item.boxes_world), np.asarray(item.scores)
                return b.ndim == 2 and b.shape[1] == 7 and s.shape == (len(b),)
            c, s = np.asarray(item.centres_xy_world_m), np.asarray(item.confidences)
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
        self.accepted: Counter[str] = Counter()  # kept items by kind
        self._drops: Counter[str] = Counter()  # the inbox's own drop reasons; the collector counts the rest
        self._held: PartCollector[BoxesPart | CentersPart | UncertaintyRequest] = PartCollector(
            self.max_frames, self.max_age_us, streams=(BOXES, CENTRES, REQUESTS))
        self._status: dict[int, tuple[NodeStatus, int]] = {}
        self._last_heard: dict[int, int] = {}

    @property
    def counters(self) -> Counter[str]:
        """Dropped items by reason (:data:`DROP_REASONS`; evictions count the parts they drop), a fresh copy."""
        return self._drops + self._held.counters

    def __len__(self) -> int:
        """Frames and requests held (what ``max_frames`` bounds)."""
        return len(self._held)

    @property
    def n_items(self) -> int:
        """Box parts, centre parts and requests held (node statuses not included)."""
        return self._held.n_parts

    # --- input ---------------------------------------------------------------------------------------------------

    def _drop(self, reason: str) -> bool:
        self._drops[reason] += 1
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
        if isinstance(item, UncertaintyRequest):
            key = FrameKey(sender, int(item.t_capture_us), int(item.frame_seq), REQUEST)
            index, count = 0, 1
        else:
            key = FrameKey(sender, int(item.header.t_capture_us), int(item.header.frame_seq))
            index, count = item.header.part_index, item.header.part_count
        if key.t_capture_us > now + self.max_future_us:
            return self._drop("future")
        # stale (older than max_age_us), duplicate, inconsistent, invalid index and evicted: counted by the collector
        if self._held.add(key, item, index, count, now, stream=item.kind) not in KEPT:
            return False
        return self._keep(sender, item.kind, now)

    def _keep(self, sender: int, kind: str, now: int) -> bool:
        self.accepted[kind] += 1
        self._last_heard[sender] = max(self._last_heard.get(sender, now), now)
        return True

    def prune(self, now_us: int) -> None:
        """Forget frames and requests captured more than ``max_age_us`` before ``now_us``, and statuses that
        arrived that long ago (the last-heard times stay, for :meth:`peers_heard`)."""
        self._held.prune(now_us)
        oldest = int(now_us) - self.max_age_us
        for s in [s for s, (_, arrival) in self._status.items() if arrival < oldest]:
            del self._status[s]

    # --- output --------------------------------------------------------------------------------------------------

    def requests_for(self, t_capture_us: int, tolerance_us: int) -> list[UncertaintyRequest]:
        """Each peer's latest request captured within ``tolerance_us`` of the ego frame's ``t_capture_us``,
        by ascending sysid."""
        t, tol = int(t_capture_us), int(tolerance_us)
        out = []
        for sender in self._held.senders():
            near = [f for f in self._held.frames(sender)
                    if f.key.channel == REQUEST and abs(f.key.t_capture_us - t) <= tol]
            if near:  # the latest capture (then arrival, then frame_seq)
                best = max(near, key=lambda f: (f.key.t_capture_us, f.first_arrival_us, f.key.frame_seq))
                out.append(best.parts_of(REQUESTS)[0])
        return out

    def collect(self, t_capture_us: int, tolerance_us: int) -> PeerData:
        """Every received box and centre of each peer's frame closest to ``t_capture_us`` (within
        ``tolerance_us``; ties: the later capture). Missing parts contribute nothing; the rest still counts."""
        t, tol = int(t_capture_us), int(tolerance_us)
        boxes, scores, pts, confs = [], [], [], []
        peers, counts, arrival, t_cap, missing = [], {}, {}, {}, {}
        for sender in self._held.senders():
            near = [f for f in self._held.frames(sender)
                    if f.key.channel != REQUEST and abs(f.key.t_capture_us - t) <= tol]
            if not near:
                continue
            f = min(near, key=lambda f: (abs(f.key.t_capture_us - t), -f.key.t_capture_us, -f.n_parts,
                                         f.key.frame_seq))
            nb = nc = 0
            for p in f.parts_of(BOXES):
                boxes.append(np.asarray(p.boxes_world, dtype=np.float64).reshape(-1, 7))
                scores.append(np.asarray(p.scores, dtype=np.float64).reshape(-1))
                nb += len(p.scores)
            for p in f.parts_of(CENTRES):
                pts.append(np.asarray(p.centres_xy_world_m, dtype=np.float64).reshape(-1, 2))
                confs.append(np.asarray(p.confidences, dtype=np.float64).reshape(-1))
                nc += len(p.confidences)
            peers.append(sender)
            counts[sender] = (nb, nc)
            arrival[sender] = f.last_arrival_us
            t_cap[sender] = f.key.t_capture_us
            missing[sender] = f.missing_parts  # announced by part_count, per kind that arrived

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
