"""The ground station: signed LIF messages in, one aggregated world picture per instant out.

    link (signed MAVLink) -> decode -> fused-box parts grouped per UAV frame (lifcore.mavlink.collector)
    -> frames of one instant grouped into a slot -> at the slot's deadline: merge + track (gcs.aggregate)
    -> one store transaction (gcs.store, SQLite or PostgreSQL: the slot's messages, the objects, the tracker
       state) -> the live page

A slot is every UAV frame whose capture time lies within ``match_tolerance_ms`` of the slot's first, at most
one capture time per UAV (a UAV's next frame is the next instant, even when it arrives before this one closed);
it closes when every UAV heard recently has reported, or ``frame_wait_ms`` after its first message.
A frame older than the last committed instant is late: counted, stored nowhere. Every packet goes
through the hardened signed receive path: forged, unsigned, replayed and malformed packets are
counted (one reject per datagram, by reason) and nothing they carried reaches the store. A UDP link
is drained in batches, a datagram's first bytes reject junk and unsigned frames before any HMAC or
parse, and each source address has a budget for the rest (small until one of its frames verified),
so a flood from one or many ports does not crowd out the UAVs; the heartbeat goes only to a source
whose frame verified. A batch of datagrams (what one wake-up read) is verified in one pass and its box
frames are decoded together (:func:`lifcore.mavlink.codec.decode_box_frames`: every record of the batch in
one numpy pass, no pymavlink parse per box packet).

Every instant is one store transaction (its messages, objects, statuses, signing marks); the tracker itself
(~0.7 MB at 200 UAVs: tracker state version 2, its columns as base64) is stored as a snapshot every
``snapshot_every`` instants, written when no instant is waiting (or before the next commit at the latest), not
with every instant. After a crash (even ``kill -9``)
the station resumes from the newest snapshot and replays the instants committed after it from their stored
messages -- the same decode, merge and track, so the tracker and its track ids are exactly those of a station
that never stopped (each replayed instant is checked against its stored objects) -- and from the signing marks
stored with them: a datagram captured before the restart and sent again is rejected as a replay.

With ``idle_upkeep`` (``lif gcs run``, ``lif bench gcs``) the work that need not delay an instant waits for a
moment when none is waiting: SQLite's WAL checkpoint and Python's cyclic garbage collection (automatic collection
off; the generation CPython would have collected, :func:`due_gc_generation`), each at the latest after
:data:`UPKEEP_MAX_DEFERRED_INSTANTS` instants of a station that is never idle.
"""

from __future__ import annotations

import gc
import math
import socket
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs.aggregate import DISPLAY_MIN_SCORE, AggregatedFrame, Aggregator, Tracker, UavFrame
from gcs.shards import ShardRole
from gcs.store import HandoverRow, MessageRow, ObjectColumns, StatusRow, Store, StoreError
from lifcore.clock import now_us
from lifcore.errors import LifError
from lifcore.geodesy import DEFAULT_ORIGIN, GeoOrigin
from lifcore.mavlink import codec
from lifcore.mavlink.admission import Source, SourceBudgets
from lifcore.mavlink.collector import KEPT, FrameKey, PartCollector
from lifcore.mavlink.secure_link import REJECT_REASONS, SecureLink
from lifcore.mavlink.transport import RECV_BATCH

GCS_SYSID, GCS_COMPID = 255, 190
HEARTBEAT_PERIOD_S = 1.0
FRAME_WAIT_MS = 600  # an instant closes this long after its first packet at the latest (lif gcs run's default)
# instants between tracker snapshots: a restart replays at most this many (~1 s of CPU at 200 UAVs); the snapshot
# (~30 ms of JSON at 200 UAVs) is then written once per 10 s at 10 Hz instead of with every instant
SNAPSHOT_EVERY = 100
PUBLISH_PERIOD_S = 0.25
# with idle_upkeep, at most this many instants go without a WAL checkpoint / a due garbage collection when the
# station is never idle (behind): then they run after a commit, as they would have without it
UPKEEP_MAX_DEFERRED_INSTANTS = 10  # ~8 MB of WAL at 200 UAVs: about twice SQLite's own cadence
RATE_WINDOW_S = 5.0
TRAIL_POINTS = 40
# UDP receive buffer the station asks for: every UAV reports the same instant, so 100 UAVs arrive as a burst of
# ~200 datagrams within a few ms; Linux's default (208 KiB: ~200 datagrams of ~1 KiB kernel accounting each)
# overflows and drops some. The buffer must also hold what a flood puts in it while the station commits an instant
# (~10-80 ms, not reading): at ~50k datagrams/s that is up to ~4000 datagrams. Linux grants twice the request
# (8 MiB: ~8000 datagrams) capped at twice net.core.rmem_max (raise that with sysctl where it is lower); a bigger
# buffer would only turn a sustained overload into seconds of queueing instead of drops.
RCVBUF_BYTES = 4 << 20
# frames one slot holds: every UAV (sysid 1..255) reports once per instant (a few frames may share a sysid and a
# capture time: several components, or resent frames); beyond this, a flooding sender's oldest frames go first
SLOT_MAX_FRAMES = 4 * 256
# collector outcome -> station counter
_PART_DROPS = {"duplicate": "duplicate_parts", "inconsistent": "inconsistent_parts", "invalid": "invalid_parts",
               "stale": "late", "evicted": "evicted_parts"}


class ResumeError(LifError):
    """Replaying the instants after the last tracker snapshot did not give what the store holds (a store written
    by another aggregator configuration, or a changed decoder): the station refuses to start rather than go on
    with track ids that differ from the stored ones."""


@dataclass
class UavLinkStats:
    """What the station knows of one UAV's link (for the live panel)."""

    sysid: int
    last_rx_us: int = 0
    rx_times: deque = field(default_factory=lambda: deque(maxlen=512))  # (t_us, bytes)
    seqs: set = field(default_factory=set)
    first_seq: int | None = None
    xy: tuple[float, float] | None = None
    prev_xy: tuple[float, float] | None = None
    heading_rad: float = 0.0
    status: codec.NodeStatus | None = None
    frames: int = 0
    n_msgs: int = 0
    n_bytes: int = 0

    def note(self, t_us: int, nbytes: int) -> None:
        self.last_rx_us = t_us
        self.rx_times.append((t_us, nbytes))
        self.n_msgs += 1
        self.n_bytes += nbytes

    def note_origin(self, xy: tuple[float, float]) -> None:
        if xy == self.xy:  # a frame's later parts: not moved
            return
        if self.xy is not None and math.hypot(xy[0] - self.xy[0], xy[1] - self.xy[1]) > 0.5:
            self.prev_xy = self.xy
            self.heading_rad = math.atan2(xy[1] - self.prev_xy[1], xy[0] - self.prev_xy[0])
        self.xy = xy

    def panel(self, t_us: int) -> dict[str, Any]:
        recent = [(t, b) for t, b in self.rx_times if t_us - t <= RATE_WINDOW_S * 1e6]
        age_s = (t_us - self.last_rx_us) / 1e6
        expected = (max(self.seqs) - min(self.seqs) + 1) if self.seqs else 0
        return {
            "sysid": self.sysid, "x": self.xy[0] if self.xy else 0.0, "y": self.xy[1] if self.xy else 0.0,
            "heading_rad": self.heading_rad, "link": "ok" if age_s < 2 else "stale" if age_s < 5 else "lost",
            "msg_rate_hz": len(recent) / RATE_WINDOW_S, "bytes_per_s": sum(b for _, b in recent) / RATE_WINDOW_S,
            "loss_pct": 100.0 * (1 - len(self.seqs) / expected) if expected else 0.0,
            "latency_ms": self.status.latency_p50_ms if self.status else None,
            "frames": self.status.frames_done if self.status else self.frames,
            "peers": self.status.peers_heard if self.status else None,
            "msgs": self.n_msgs, "bytes": self.n_bytes,
        }


@dataclass
class _Slot:
    """The UAV frames of one instant, as they arrive. A part is held as (arrival number, part, its message row)."""

    t_us: int
    first_rx_wall_s: float
    frames: PartCollector[tuple[int, codec.BoxesPart, MessageRow]] = field(
        default_factory=lambda: PartCollector(SLOT_MAX_FRAMES))
    n_rx: int = 0  # parts taken, for the message rows' arrival order
    blocker: tuple[Any, int] = (None, 0)  # (last_frame, sysid): the UAV of it this slot waited for last check
    # sysid -> the capture time of its frames here: a UAV's frame of another time belongs to another instant (a
    # station that fell behind would otherwise merge a UAV's consecutive frames, 100 ms apart at 10 Hz, into one
    # instant, twice the boxes per UAV, and fall further behind)
    captured: dict[int, int] = field(default_factory=dict)

    def takes(self, sysid: int, t_capture_us: int, tol_us: int) -> bool:
        """Whether a frame of ``sysid`` captured at ``t_capture_us`` belongs to this instant."""
        return abs(self.t_us - t_capture_us) <= tol_us and self.captured.get(sysid, t_capture_us) == t_capture_us

    def rows(self) -> list[MessageRow]:
        """The message rows of the parts held, in arrival order."""
        held = sorted(p for f in self.frames for p in f.parts.values())  # arrival numbers are unique
        return [row for _, _, row in held]


class GroundStation:
    """Aggregates every UAV's fused boxes; ``store`` and ``live`` (a :class:`gcs.web.LiveServer`) optional."""

    def __init__(self, link: SecureLink, store: Store | None = None, live: Any = None,
                 aggregator: Aggregator | None = None, frame_wait_ms: int = FRAME_WAIT_MS,
                 match_tolerance_ms: int = 100,
                 origin: GeoOrigin = DEFAULT_ORIGIN, gt_at: Callable[[dict[int, tuple[float, float]]], list] | None
                 = None, clock_us: Callable[[], int] = now_us, shard: ShardRole | None = None,
                 snapshot_every: int = SNAPSHOT_EVERY, idle_upkeep: bool = False) -> None:
        self.link = link
        self.store = store
        self.live = live
        self.aggregator = aggregator or Aggregator()
        self.frame_wait_s = frame_wait_ms / 1e3
        self.tol_us = match_tolerance_ms * 1000
        self.origin = origin
        self.gt_at = gt_at
        self.clock_us = clock_us
        if isinstance(snapshot_every, bool) or not isinstance(snapshot_every, int) or snapshot_every < 1:
            raise ValueError(f"snapshot_every must be an integer >= 1 (instants), got {snapshot_every!r}")
        self.snapshot_every = snapshot_every
        self._since_snapshot = 0  # instants committed since the last snapshot (or the start)
        # (frame id, the tracker state after it, built when written: Tracker.state_later)
        self._pending_snapshot: tuple[int, Callable[[], dict[str, Any]]] | None = None
        # idle_upkeep: the store's WAL checkpoint and Python's cyclic garbage collector run when no instant waits
        # (step), not inside a commit; it turns the process's automatic collection off (lif gcs run, lif bench gcs)
        self.idle_upkeep = idle_upkeep
        self._deferred_instants = 0  # instants committed since the last upkeep
        self._box_ids = codec.box_message_ids()
        # what the live page draws; the store and the score keep every object, with its score
        self.display_min_score = DISPLAY_MIN_SCORE
        self.counters: Counter[str] = Counter()
        self.uavs: dict[int, UavLinkStats] = {}
        self.slots: list[_Slot] = []
        self._rx_slot: _Slot | None = None  # the slot the last part of this receive batch went to (_slot_for)
        self.statuses: list[StatusRow] = []
        self.last_t_us = -1
        self.last_frame: AggregatedFrame | None = None
        self.history: deque[AggregatedFrame] = deque(maxlen=32)  # the latest instants (the store has them all)
        self.trails: dict[int, deque] = {}
        self.stage_ms: dict[str, float] = {}  # CPU ms of the last commit's steps (lif bench gcs --instant-costs)
        self.decode_rejects = codec.RejectCounters()
        # per-source budgets for the checking work (a flooding source cannot starve the UAVs: lifcore.mavlink.admission)
        self.budgets = SourceBudgets()
        self.last_error = ""
        self._next_hb = 0.0
        self._next_pub = 0.0
        self.rcvbuf_bytes = self._grow_rcvbuf()
        self.shard = shard  # one shard of a layout (gcs.shards): area filter, swarm-wide ids, handover; None: all
        if shard is not None:
            if store is None:
                raise ValueError("a shard needs a store: its track ids and handover rows live there")
            self.aggregator.area = (shard.track_area.x_min, shard.track_area.x_max, shard.track_area.y_min,
                                    shard.track_area.y_max)
        if store is not None:
            self._resume(store)
            # MAVLink keeps the last timestamp per stream; ours outlive the process, or replays of frames
            # captured before a restart would pass as new streams within the 60 s window
            link.verifier.restore_streams(store.signing_streams())
        if shard is not None and store is not None:  # the resumed tracker is the one that draws the swarm-wide ids
            self.aggregator.tracker.id_source = store.allocate_track_ids
            shard.resume(store)
        if idle_upkeep:  # last: a station that failed to start leaves the process's collector as it was
            if store is not None:
                store.defer_checkpoints()
            gc.disable()

    def _resume(self, store: Store) -> None:
        """Continue where the last run committed: the newest tracker snapshot, then every instant after it replayed
        from its stored messages (ResumeError if one does not give the stored track ids). A shard's replay names
        its tracks from the instant's stored rows (:meth:`gcs.shards.ShardRole.replay`), its tracker drawing
        placeholder ids meanwhile: a replay takes nothing from the swarm's id sequence but the ids of the tracks
        that no stored row names (born after the snapshot, never stored, still alive), drawn at the end."""
        snap = store.last_snapshot()
        after_id = 0
        if snap is not None:
            after_id, self.last_t_us, state = snap
            self.aggregator.tracker = Tracker.from_state(state)
        tracker = self.aggregator.tracker
        placeholders = iter(range(-1, -(1 << 62), -1))  # below every real id (>= 1): never stored, never matched
        if self.shard is not None:
            tracker.id_source = lambda n: [next(placeholders) for _ in range(n)]
        replayed = 0
        for frame in store.iter_frames(after_id=after_id):
            uav_frames = replay_frames(store.messages_of(frame.id))
            if self.shard is not None:  # as _commit heard them
                uav_frames = [f for f in uav_frames if self.shard.hears(f.origin_xy_world_m)]
            agg = self.aggregator.aggregate(frame.t_us, uav_frames)
            if self.shard is not None:
                agg = self.shard.replay(agg, tracker, store, frame.id)
            stored = [o.track_id for o in store.objects_of(frame.id)]
            if agg.track_ids.tolist() != stored:
                raise ResumeError(f"{store.path}: replaying frame {frame.id} (t_us={frame.t_us}) after the snapshot "
                                  f"of frame {after_id} gives track ids {agg.track_ids[:8].tolist()}..., "
                                  f"the store holds {stored[:8]}...: not resuming with different track ids (was "
                                  "it written with other aggregator settings?)")
            self.last_t_us = frame.t_us
            replayed += 1
        if self.shard is not None:
            unnamed = [i for i in tracker.track_ids() if i < 0]
            if unnamed:
                tracker.relabel(dict(zip(unnamed, store.allocate_track_ids(len(unnamed)), strict=True)))
            tracker.id_source = None
        if snap is not None or replayed:
            self.counters["resumed"] += 1
            self.counters["replayed_frames"] += replayed
        self._since_snapshot = replayed

    def _grow_rcvbuf(self) -> int | None:
        """Ask for :data:`RCVBUF_BYTES` of receive buffer on a UDP link; the size granted (None: not UDP)."""
        sock = getattr(self.link.transport, "sock", None)
        if not isinstance(sock, socket.socket) or sock.type != socket.SOCK_DGRAM:
            return None
        try:
            if sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) < RCVBUF_BYTES:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
            return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
        except OSError:  # a platform that refuses: keep its default
            return None

    # --- receive -----------------------------------------------------------------------------

    def receive(self, data: bytes, source: Source | None = None) -> None:
        """Check and use one datagram from ``source`` (host, port; None: unknown), or a chunk of a byte stream on a
        TCP or serial link (never raises on its content)."""
        self.receive_batch([(data, source)])

    def receive_batch(self, batch: list[tuple[bytes, Source | None]]) -> None:
        """Check and use a batch of (datagram, source) pairs, as :meth:`receive` would one at a time: one verify
        pass (one reject per bad datagram, budgets per source), the box frames decoded together. The arrival time
        of the batch is read once, before any of it is checked."""
        now = self.clock_us()
        self._rx_slot = None  # close_due may have removed it since the last batch
        if not self.link.transport.is_datagram:  # a byte stream: chunks, parsed as they complete
            for data, _ in batch:
                self._use_messages(self.link.accept_frames(data), now)
            return
        msgs, raw = self.link.accept_datagrams(batch, self.budgets, self._box_ids)
        if msgs:
            self._use_messages([m for m, _ in msgs], now)
        if raw:  # what a flood mostly is not: verified box frames
            frames = [f for f, _ in raw]
            for frame, part in zip(frames, codec.decode_box_frames(frames, self.decode_rejects), strict=True):
                if part is not None:
                    self._use_item(part, frame, part.header.sender_sysid, now)

    def _use_messages(self, msgs: list[Any], now: int) -> None:
        for msg, item in codec.decode_accepted(msgs, self.decode_rejects, self.counters):
            self._use_item(item, bytes(msg.get_msgbuf()), int(msg.get_srcSystem()), now)

    def _use_item(self, item: Any, raw: bytes, sysid: int, now: int) -> None:
        stats = self.uavs.get(sysid) or self.uavs.setdefault(sysid, UavLinkStats(sysid))  # built once
        stats.note(now, len(raw))
        if isinstance(item, codec.BoxesPart) and item.fused:
            self._add_part(item, raw, now, stats)
        elif isinstance(item, codec.NodeStatus):
            stats.status = item
            self.statuses.append(StatusRow.from_status(now, sysid, item))
            self.counters["status"] += 1
        else:
            self.counters[f"ignored_{item.kind}"] += 1  # peer-to-peer traffic on a shared radio

    def _add_part(self, part: codec.BoxesPart, raw: bytes, now: int, stats: UavLinkStats) -> None:
        h = part.header
        stats.seqs.add(h.frame_seq)  # heard, even if late: the page's loss is the radio's; lateness is counted apart
        if len(stats.seqs) > 4096:
            stats.seqs = set(sorted(stats.seqs)[-2048:])
        if h.t_capture_us <= self.last_t_us:
            self.counters["late"] += 1
            return
        stats.note_origin(h.origin_xy_world_m)
        sysid, t = h.sender_sysid, h.t_capture_us
        slot = self._slot_for(sysid, t)
        row = MessageRow.of_part(now, sysid, part.kind, raw, t, h.frame_seq, h.part_index, h.part_count,
                                 len(part.scores))  # = MessageRow.from_decoded(now, raw, part)
        outcome = slot.frames.add(FrameKey(sysid, t, h.frame_seq), (slot.n_rx, part, row), h.part_index,
                                  h.part_count, now)
        if outcome not in KEPT:
            self.counters[_PART_DROPS[outcome]] += 1
            return
        slot.n_rx += 1
        slot.captured.setdefault(sysid, t)
        self._rx_slot = slot
        self.counters["fused_parts"] += 1

    def _slot_for(self, sysid: int, t_capture_us: int) -> _Slot:
        """The first slot that takes a frame of ``sysid`` captured at ``t_capture_us``, a new one if none does."""
        # the slot that last kept a part in this batch, if it holds this frame: no slot before it can take the
        # frame (a slot's ``captured`` only grows, so one that refused it once refuses it still)
        slot = self._rx_slot
        if slot is not None and slot.captured.get(sysid) == t_capture_us:
            return slot
        for slot in self.slots:
            if slot.takes(sysid, t_capture_us, self.tol_us):
                return slot
        slot = _Slot(t_capture_us, time.monotonic())
        self.slots.append(slot)
        return slot

    # --- aggregate ---------------------------------------------------------------------------

    def _slot_done(self, slot: _Slot, now_wall_s: float) -> bool:
        if now_wall_s - slot.first_rx_wall_s >= self.frame_wait_s:
            return True
        if self.last_frame is None:  # who is out there is not known yet: wait the deadline
            return False
        # early when every UAV of the previous instant that is still heard has sent all its parts (one clock
        # reading per check, and the slot keeps its complete senders: O(UAVs) per check, not O(UAVs x parts))
        now = self.clock_us()
        frame, b = slot.blocker  # the expected UAV found incomplete last time usually still is: O(1) per check
        if frame is self.last_frame and now - self.uavs[b].last_rx_us < 3e6 and not slot.frames.n_complete(b):
            return False
        any_expected = False
        for s in self.last_frame.uavs:
            if now - self.uavs[s].last_rx_us < 3e6:
                if not slot.frames.n_complete(s):
                    slot.blocker = (self.last_frame, s)
                    return False
                any_expected = True
        return any_expected

    def close_due(self, force: bool = False) -> list[AggregatedFrame]:
        """Aggregate, store and publish every slot whose deadline passed (all of them with ``force``)."""
        out = []
        now_wall = time.monotonic()
        for slot in sorted(self.slots, key=lambda s: s.t_us):
            if not (force or self._slot_done(slot, now_wall)):
                continue
            self.slots.remove(slot)
            if slot.t_us <= self.last_t_us:
                self.counters["late"] += slot.frames.n_parts
                continue
            try:
                out.append(self._commit(slot))
            except ValueError as exc:  # a frame the aggregator refuses (bad values, out of order): drop it
                self.counters["refused_frames"] += 1
                self.last_error = str(exc)
        return out

    def _commit(self, slot: _Slot) -> AggregatedFrame:
        c0 = time.thread_time()
        groups, keys = [], []
        for f in slot.frames:  # by (sysid, t_capture_us, frame_seq); a missing part only loses its boxes
            groups.append([part for _, part, _ in f.parts_of()])
            keys.append((f.key.sender_sysid, f.complete))
        frames = []
        for frame, (sysid, complete) in zip(UavFrame.batch_from_parts(groups), keys, strict=True):
            if self.shard is not None and not self.shard.hears(frame.origin_xy_world_m):
                self.counters["outside_area_frames"] += 1  # a UAV too far away to report on this shard's core
                continue
            frames.append(frame)
            self.uavs[sysid].frames += 1
            if not complete:
                self.counters["incomplete_frames"] += 1
        c1 = time.thread_time()
        agg = self.aggregator.aggregate(slot.t_us, frames)
        c2 = time.thread_time()
        handover: list[HandoverRow] = []
        if self.shard is not None:  # the neighbours' ids for the objects they had, then only the owned objects
            agg, handover = self.shard.resolve(agg, self.aggregator.tracker)
        c3 = c4 = time.thread_time()
        if self.store is not None:
            self.save_snapshot()  # one still waiting goes first: the snapshots stay in frame order
            c3 = time.thread_time()
            objs = ObjectColumns.of_arrays(agg.track_ids, agg.boxes_world, agg.scores, agg.seen_by,
                                           agg.velocities_xy_m_s)
            # the signing marks go in the same transaction: every message and status in it was accepted before
            # now, so its timestamp is <= its stream's mark. A crash between commits loses only frames accepted
            # since the last one, whose rows were lost with them: a replay of those stores them once, not twice.
            marks = self.link.verifier.unsaved_streams()
            c4 = time.thread_time()
            fid = self.store.commit_frame(slot.rows(), slot.t_us, objs, agg.uavs, None, self.statuses, marks,
                                          handover)
            self.link.verifier.mark_saved(marks)
            self.statuses = []
            self._since_snapshot += 1
            if self._since_snapshot >= self.snapshot_every:  # the state now; written when nothing waits
                self._pending_snapshot = (fid, self.aggregator.tracker.state_later())
                self._since_snapshot = 0
        c5 = time.thread_time()
        self.last_t_us = slot.t_us
        self.last_frame = agg
        self.history.append(agg)
        self._add_trails(agg)
        self.counters["frames"] += 1
        c6 = time.thread_time()
        self.stage_ms = {"join": 1e3 * (c1 - c0), **self.aggregator.stage_ms, "shard": 1e3 * (c3 - c2),
                         "rows": 1e3 * (c4 - c3), "store": 1e3 * (c5 - c4), "trails": 1e3 * (c6 - c5)}
        if self.idle_upkeep:
            self._deferred_instants += 1
            if self._deferred_instants >= UPKEEP_MAX_DEFERRED_INSTANTS:  # never idle: do not put it off for ever
                self.upkeep()
        return agg

    def _add_trails(self, agg: AggregatedFrame) -> None:
        """Append the instant's displayed objects (score >= display_min_score) to their trails (centres rounded to
        1 cm, as ``round(x, 2)``); trails of tracks not displayed now end."""
        keep = np.flatnonzero(agg.scores >= self.display_min_score)
        xy = round_cm(agg.boxes_world[keep, :2])
        trails = self.trails
        live_ids = agg.track_ids[keep].tolist()
        live = set(live_ids)
        new = live - trails.keys()
        for tid in filter(new.__contains__, live_ids) if new else ():  # in the objects' order, as the page lists them
            trails[tid] = deque(maxlen=TRAIL_POINTS)
        # one append per object, iterated in C (~4,000 per instant at 200 UAVs)
        deque(map(deque.append, map(trails.__getitem__, live_ids), map(tuple, xy.tolist())), maxlen=0)
        if len(trails) > len(live):  # tracks not displayed now
            for tid in trails.keys() - live:
                del trails[tid]

    # --- live ---------------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """The live page's state (schema: gcs.web)."""
        t = self.clock_us()
        agg = self.last_frame
        objects = []
        if agg is not None:  # from the columns: no object per row
            keep = np.flatnonzero(agg.scores >= self.display_min_score)
            seen = agg.seen_by
            objects = [{"id": i, "x": x, "y": y, "l": length, "w": w, "yaw": yaw, "score": s, "seen_by": list(seen[k])}
                       for k, i, (x, y, _, length, w, _, yaw), s in
                       zip(keep.tolist(), agg.track_ids[keep].tolist(), agg.boxes_world[keep].tolist(),
                           agg.scores[keep].tolist(), strict=True)]
        if self.shard is not None:  # the swarm-wide picture: each neighbour's own objects (each object once)
            objects += self.shard.remote_objects(self.display_min_score)
        gt = []
        if self.gt_at is not None:
            origins = {s: st.xy for s, st in self.uavs.items() if st.xy is not None}
            gt = [{"x": float(b[0]), "y": float(b[1]), "l": float(b[3]), "w": float(b[4]), "yaw": float(b[6])}
                  for b in self.gt_at(origins)] if origins else []
        link = self.link.counters()
        return {"t_us": agg.t_us if agg else t, "origin": {"lat": self.origin.lat_deg, "lon": self.origin.lon_deg},
                "uavs": [st.panel(t) for _, st in sorted(self.uavs.items())], "objects": objects,
                "trails": {str(k): list(v) for k, v in self.trails.items()}, "gt": gt,
                "counters": {**self.link_counters(link), **dict(self.counters)}}

    def link_counters(self, link: dict[str, int] | None = None) -> dict[str, int]:
        """``accepted`` (frames), ``rejected`` (datagrams) and every reject reason of
        :data:`~lifcore.mavlink.secure_link.REJECT_REASONS`, zeros included (the live page and the exit line)."""
        link = self.link.counters() if link is None else link
        reasons = {k: link[k] for k in REJECT_REASONS}
        return {"accepted": link["accepted"], "rejected": sum(reasons.values()), **reasons}

    # --- loop ---------------------------------------------------------------------------------

    def step(self, timeout_s: float = 0.05) -> None:
        """Receive for up to ``timeout_s`` (every datagram already queued, up to RECV_BATCH), close due slots,
        heartbeat and publish when due."""
        recv_batch = getattr(self.link.transport, "recv_batch", None)
        if recv_batch is not None:  # one wake-up drains a burst: a flood is read as fast as it is rejected
            batch = recv_batch(timeout_s, RECV_BATCH)
            if batch:
                self.receive_batch(batch)
        else:
            data = self.link.transport.recv(timeout_s)
            if data:
                self.receive(data)
        self.close_due()
        if not self.slots:  # no instant is waiting for us
            if self._pending_snapshot is not None:
                self.save_snapshot()
            if self.idle_upkeep:
                self.upkeep()
        now = time.monotonic()
        if now >= self._next_hb:  # a GCS heartbeat: routers and the radio emulator learn where we are
            self._next_hb = now + HEARTBEAT_PERIOD_S
            self.link.send(self.link.mav.heartbeat_encode(6, 8, 0, 0, 4))  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
        if self.live is not None and now >= self._next_pub:
            self._next_pub = now + PUBLISH_PERIOD_S
            self.publish()

    def publish(self) -> None:
        """Hand the live page the current picture (a bad value costs one update, never the station)."""
        try:
            self.live.publish(self.snapshot())
        except (TypeError, ValueError) as exc:
            self.counters["publish_errors"] += 1
            self.last_error = str(exc)

    def run(self, duration_s: float, stop: Callable[[], bool] = lambda: False) -> None:
        """Serve for ``duration_s`` seconds (or until ``stop()``), then commit what is pending."""
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end and not stop():  # bounded by t_end
            self.step(min(0.05, max(0.0, t_end - time.monotonic())))
        self.close_due(force=True)
        self.save_snapshot()
        self.save_signing_streams()
        if self.live is not None:
            self.publish()

    def save_snapshot(self) -> None:
        """Write the tracker snapshot taken at the last due instant, if one waits (a failure is counted and costs
        only a longer replay after a restart: the instants themselves are committed)."""
        pending, self._pending_snapshot = self._pending_snapshot, None
        if pending is None or self.store is None:
            return
        try:
            self.store.save_snapshot(pending[0], pending[1]())
            self.counters["snapshots"] += 1
        except StoreError as exc:
            self.counters["snapshot_errors"] += 1
            self.last_error = str(exc)

    def upkeep(self) -> None:
        """With ``idle_upkeep``: the store's checkpoint (a failure is counted: the frames are committed) and the
        garbage collection Python would have run by now, of the generation it would have chosen."""
        if self.store is not None and self._deferred_instants:
            try:
                self.store.checkpoint()
            except StoreError as exc:
                self.counters["checkpoint_errors"] += 1
                self.last_error = str(exc)
        self._deferred_instants = 0
        generation = due_gc_generation(gc.get_count(), gc.get_threshold())
        if generation is not None:
            gc.collect(generation)

    def save_signing_streams(self) -> None:
        """Store the signing marks that moved since the last commit (at shutdown: heartbeats and the like commit
        nothing else, and a clean restart should not accept their replays either)."""
        if self.store is None:
            return
        marks = self.link.verifier.unsaved_streams()
        if marks:
            self.store.save_signing_streams(marks)
            self.link.verifier.mark_saved(marks)



def due_gc_generation(counts: tuple[int, int, int], thresholds: tuple[int, ...]) -> int | None:
    """The generation CPython's collector would collect now (``gc.get_count()``, ``gc.get_threshold()``): none
    before generation 0 holds ``threshold0`` new objects, then the oldest generation whose count would pass its
    threshold with this collection (CPython 3.11 also defers full collections while few long-lived objects are
    pending; here a full collection runs on the counts alone, in idle time). None when collection is off
    (``threshold0`` 0)."""
    t0, t1, t2 = (list(thresholds) + [0, 0])[:3]
    if t0 <= 0 or counts[0] < t0:
        return None
    if counts[1] + 1 <= t1:
        return 0
    return 2 if counts[2] + 1 > t2 else 1


def replay_frames(rows: list[MessageRow]) -> list[UavFrame]:
    """The UAV frames of one committed instant from its stored messages, as the station built them: the fused box
    parts grouped per (sender, capture time, frame seq) in that order, each frame's parts by part index (a slot
    stores only the parts it kept, so each index once)."""
    raws = [m.raw for m in rows if m.msg_type == "fused_boxes"]
    groups: dict[tuple[int, int, int], list[codec.BoxesPart]] = {}
    for part in codec.decode_box_frames(raws):
        if part is not None:
            h = part.header
            groups.setdefault((h.sender_sysid, h.t_capture_us, h.frame_seq), []).append(part)
    return UavFrame.batch_from_parts([sorted(groups[k], key=lambda p: p.header.part_index) for k in sorted(groups)])


def round_cm(xy_m: np.ndarray) -> np.ndarray:
    """``round(v, 2)`` of every value (metres to the centimetre, half to even on the exact binary value, as Python
    rounds), vectorised: ``rint(100 v) / 100`` is that wherever ``100 v`` is not within rounding error of a half
    centimetre; those few values are rounded by Python."""
    v = np.asarray(xy_m, dtype=np.float64)
    scaled = v * 100.0
    out = np.rint(scaled) / 100.0
    # fl(100 v) is within 2^-52 |100 v| of 100 v: a margin of 1e-9 |100 v| (>= 1e-9) leaves no doubtful value out
    near_half = np.abs(np.abs(scaled - np.floor(scaled)) - 0.5) <= 1e-9 * np.maximum(1.0, np.abs(scaled))
    for idx in zip(*np.nonzero(near_half), strict=True):
        out[idx] = round(float(v[idx]), 2)
    return out
