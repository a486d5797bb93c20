"""One UAV's LIF node: a frame from its cameras in, its fused boxes out (DESIGN §2).

Per frame (``t`` = capture time on the synchronised clock)::

    perceive   detector on 5 images with the live pose -> own boxes, 2D centres, S
    request    U = 1 - |S - φ| -> LIF_UNCERTAINTY_REQUEST, broadcast            (at once)
    answer     peers' requests heard by t + request_wait -> boxes and centres
               ranked by R_ij under the byte budget -> LIF_BOXES_3D / LIF_CENTERS_2D
    fuse       peers' answers heard by t + deadline -> VPE + BoBEV -> fused boxes
    report     LIF_FUSED_BOXES to the ground station; LIF_NODE_STATUS about every second

The steps are methods, so two drivers share them: :meth:`EdgeNode.process` runs them in real
time on sockets (``lif edge``), and :mod:`edge.swarm` steps several nodes in lockstep on
in-memory links (reproducible evaluation). Every packet goes through the signed receive path
(:class:`~lifcore.mavlink.secure_link.SecureLink`) and the decoders; a malformed, unsigned or
replayed packet is counted and dropped, never raised.
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.camera import CameraFrame
from edge.config import TimingConfig
from edge.detector import Detector, Fused, Perception
from edge.exchange import ExchangeConfig, Selection, answer_messages, budget_left, build_request, select_answer
from edge.inbox import PeerData, PeerInbox
from lifcore.camera import Camera
from lifcore.clock import now_us
from lifcore.mavlink import codec
from lifcore.mavlink.secure_link import SecureLink

F64 = NDArray[np.float64]
LIF_NODE_STATE_RUNNING, LIF_NODE_STATE_DEGRADED = 1, 2
RECENT_FRAMES = 32  # frames behind the status message's rate and latency
DRAIN_MAX = 1024  # datagrams a pump takes past its end time: what already arrived, bounded against a flood


@dataclass
class FrameState:
    """One frame in flight through the node's steps."""

    frame_seq: int
    t_capture_us: int
    frame_index: int
    perception: Perception
    uncertainty: NDArray[np.float32]
    t_start_us: int
    latency_ms: dict[str, float] = field(default_factory=dict)
    bytes_out: Counter[str] = field(default_factory=Counter)
    selection: Selection | None = None
    late: bool = False  # its perceive + answer ended after t + deadline_ms (see EdgeNode.process)


@dataclass(frozen=True)
class FrameRecord:
    """What one frame did: kept in :attr:`EdgeNode.history` and written as one JSON line."""

    uav_sysid: int
    frame_seq: int
    frame_index: int
    t_capture_us: int
    single_boxes_world: F64
    single_scores: F64
    fused_boxes_world: F64
    fused_scores: F64
    method: str  # "lif", "late" or "single"
    peers: tuple[int, ...]
    peer_boxes: int
    peer_centres: int
    sent_boxes: int
    sent_centres: int
    ranking: str
    latency_ms: dict[str, float]
    bytes_out: dict[str, int]
    capture_to_output_ms: float
    bytes_in: int = 0  # radio bytes received since the previous frame (framing and signatures included)
    drops: dict[str, int] = field(default_factory=dict)  # cumulative: rejected packets, dropped messages, frames
    late: bool = False  # its perceive + answer ended after t + deadline_ms (counted in counters["frames_late"])

    @property
    def bytes_to_peers(self) -> int:
        """Signed bytes this frame sent the peers: its request and its answer (not the ground-station report)."""
        return self.bytes_out.get("request", 0) + self.bytes_out.get("answer", 0)

    def log_line(self) -> str:
        """The record as one JSON line (no box arrays: counts only)."""
        return json.dumps({
            "uav": self.uav_sysid, "frame_seq": self.frame_seq, "frame_index": self.frame_index,
            "t_capture_us": self.t_capture_us, "method": self.method, "peers": list(self.peers),
            "boxes_single": len(self.single_scores), "boxes_fused": len(self.fused_scores),
            "peer_boxes": self.peer_boxes, "peer_centres": self.peer_centres, "sent_boxes": self.sent_boxes,
            "sent_centres": self.sent_centres, "ranking": self.ranking,
            "latency_ms": {k: round(v, 2) for k, v in self.latency_ms.items()}, "bytes_out": self.bytes_out,
            "bytes_in": self.bytes_in, "drops": self.drops, "capture_to_output_ms": round(self.capture_to_output_ms, 1),
            "late": self.late,
        }, sort_keys=True)

    def predictions_line(self) -> str:
        """Single-agent and fused boxes (world frame, [x, y, z, l, w, h, yaw] metres/radians) as one JSON line."""
        return json.dumps({
            "uav": self.uav_sysid, "frame_index": self.frame_index, "t_capture_us": self.t_capture_us,
            "method": self.method, "single_boxes": _rounded(self.single_boxes_world),
            "single_scores": _rounded(self.single_scores, 4), "fused_boxes": _rounded(self.fused_boxes_world),
            "fused_scores": _rounded(self.fused_scores, 4),
        })


def _rounded(a: F64, decimals: int = 3) -> list:
    return np.round(np.asarray(a, np.float64), decimals).tolist()


def frame_cameras(frame: CameraFrame, world_from_body: F64) -> list[Camera]:
    """The frame's cameras in the world: world_from_cam = world_from_body @ body_from_cam (DESIGN §2 step 2)."""
    cams = []
    for K, body_from_cam, img in zip(frame.K, frame.body_from_cam, frame.images_bgr, strict=True):
        cams.append(Camera(K, world_from_body @ body_from_cam, img.shape[1], img.shape[0]))
    return cams


class EdgeNode:
    """The LIF steps of one UAV on one signed radio link (and an optional separate GCS link).

    ``clock_us`` is the synchronised clock (µs) that capture times and deadlines are on.
    """

    def __init__(
        self,
        detector: Detector,
        link: SecureLink,
        exchange: ExchangeConfig | None = None,
        timing: TimingConfig | None = None,
        gcs_link: SecureLink | None = None,
        clock_us: Callable[[], int] = now_us,
        log_path: str | Path | None = None,
        history: int = 256,
        predictions_path: str | Path | None = None,
    ) -> None:
        self.detector = detector
        self.link = link
        self.gcs_link = gcs_link
        self.exchange = exchange or ExchangeConfig()
        self.timing = timing or TimingConfig()
        self.clock_us = clock_us
        self.sysid = int(link.mav.srcSystem)
        self.inbox = PeerInbox(self.sysid, self.timing.max_age_ms * 1000, self.timing.max_future_ms * 1000)
        self.decode_rejects = codec.RejectCounters()
        self.counters: Counter[str] = Counter()
        self.history: deque[FrameRecord] = deque(maxlen=history)
        self._recent: deque[tuple[int, float]] = deque(maxlen=RECENT_FRAMES)  # (end time µs, capture->output ms)
        self._seq = 0
        self._bytes_in_seen = 0
        self._t0_us = clock_us()
        self._cpu0 = (time.process_time(), time.monotonic())
        self._log = open(log_path, "a", encoding="utf-8") if log_path else None
        self._pred = open(predictions_path, "a", encoding="utf-8") if predictions_path else None

    # --- receive ---------------------------------------------------------------------------

    def receive(self, data: bytes) -> int:
        """Check, decode and keep what one datagram carries; returns how many LIF items were kept."""
        return self.receive_many([data])

    def receive_many(self, datagrams: Sequence[bytes]) -> int:
        """:meth:`receive` of each datagram in turn, their box records decoded in one pass; returns the items kept."""
        msgs = [m for data in datagrams for m in self.link.accept_frames(data)]
        kept = 0
        now = self.clock_us()
        for _, item in codec.decode_accepted(msgs, self.decode_rejects, self.counters):
            kept += self.inbox.add(item, now)
        return kept

    def pump(self, timeout_s: float) -> int:
        """Receive from the radio link for up to ``timeout_s``, then what is already queued (at most
        :data:`DRAIN_MAX` datagrams more, so a node that is behind its deadlines still hears every answer that
        came in time, not one datagram per wait); returns the items kept."""
        t_end = time.monotonic() + max(0.0, timeout_s)
        kept = 0
        while True:  # bounded by t_end
            data = self.link.transport.recv(max(0.0, min(0.02, t_end - time.monotonic())))
            if data:
                kept += self.receive(data)
            if time.monotonic() >= t_end:
                break
        queued = []
        for _ in range(DRAIN_MAX):
            data = self.link.transport.recv(0.0)
            if not data:
                break
            queued.append(data)
        return kept + self.receive_many(queued)

    def pump_until(self, t_us: int) -> int:
        """Receive until the clock reaches ``t_us`` (returns at once if it has)."""
        return self.pump(max(0.0, (t_us - self.clock_us()) / 1e6))

    # --- send ------------------------------------------------------------------------------

    def _send(self, link: SecureLink, msgs: Sequence[Any], what: str, st: FrameState | None = None) -> int:
        before = link.counters()["bytes_sent"]
        for m in msgs:
            link.send(m)
        n = link.counters()["bytes_sent"] - before
        self.counters[f"bytes_out_{what}"] += n
        self.counters[f"msgs_out_{what}"] += len(msgs)
        if st is not None:
            st.bytes_out[what] += n
        return n

    # --- the steps -------------------------------------------------------------------------

    def perceive(self, frame: CameraFrame, world_from_body: F64) -> FrameState:
        """Detector on one frame with the pose at its capture time; builds and broadcasts the request."""
        t_start = self.clock_us()
        seq = self._seq
        self._seq = (self._seq + 1) % 65536
        origin = np.asarray(world_from_body, np.float64)[:2, 3].copy()
        perception = self.detector.perceive(frame.images_bgr, frame_cameras(frame, world_from_body), origin)
        t0 = time.perf_counter()
        request, u = build_request(perception.results.heatmap, self.detector.grid, origin, frame.t_capture_us, seq,
                                   self.exchange)
        st = FrameState(seq, frame.t_capture_us, frame.frame_index, perception, u, t_start,
                        dict(perception.latency_ms))
        st.latency_ms["request"] = (time.perf_counter() - t0) * 1e3
        self._send(self.link, [request], "request", st)
        return st

    def answer(self, st: FrameState) -> Selection:
        """Answer the peers' requests heard so far with this frame's boxes and centres, within the budget."""
        t0 = time.perf_counter()
        tol = self.timing.match_tolerance_ms * 1000
        requests = self.inbox.requests_for(st.t_capture_us, tol)
        left = budget_left(self.exchange, st.bytes_out["request"])
        shared = st.perception.shared_results
        sel = select_answer(shared, st.uncertainty, self.detector.grid, st.perception.origin_xy_world_m, requests,
                            self.exchange, left)
        msgs = answer_messages(shared, sel, st.perception.origin_xy_world_m, st.t_capture_us, st.frame_seq)
        st.latency_ms["select"] = (time.perf_counter() - t0) * 1e3
        self._send(self.link, msgs, "answer", st)
        st.selection = sel
        return sel

    def finish(self, st: FrameState) -> FrameRecord:
        """Fuse what the peers sent for this frame, report it to the ground station, log the frame."""
        peers = self.inbox.collect(st.t_capture_us, self.timing.match_tolerance_ms * 1000)
        fused = self.detector.fuse(st.perception, peers)
        st.latency_ms.update(fused.latency_ms)
        self._report(st, fused)
        return self._record(st, fused, peers)

    def _report(self, st: FrameState, fused: Fused) -> None:
        origin = st.perception.origin_xy_world_m
        try:
            msgs = codec.encode_fused_boxes(fused.boxes_world, fused.scores, origin, st.t_capture_us, st.frame_seq)
        except ValueError:  # a box the codec cannot carry (far outside the grid, NaN): send the rest
            keep = codec.codable_boxes(fused.boxes_world, fused.scores, origin)
            self.counters["gcs_encode_errors"] += 1
            self.counters["gcs_dropped_boxes:ValueError"] += int((~keep).sum())
            msgs = codec.encode_fused_boxes(fused.boxes_world[keep], fused.scores[keep], origin, st.t_capture_us,
                                            st.frame_seq)
        self._send(self.gcs_link or self.link, msgs, "gcs", st)

    def _record(self, st: FrameState, fused: Fused, peers: PeerData) -> FrameRecord:
        end = self.clock_us()
        sel = st.selection
        rec = FrameRecord(
            uav_sysid=self.sysid, frame_seq=st.frame_seq, frame_index=st.frame_index, t_capture_us=st.t_capture_us,
            single_boxes_world=st.perception.results.boxes_world, single_scores=st.perception.results.box_scores,
            fused_boxes_world=fused.boxes_world, fused_scores=fused.scores, method=fused.method,
            peers=tuple(peers.peers), peer_boxes=len(peers.box_scores), peer_centres=len(peers.centre_confidences),
            sent_boxes=len(sel.box_indices) if sel else 0, sent_centres=len(sel.centre_indices) if sel else 0,
            ranking=sel.ranking if sel else "", latency_ms=dict(st.latency_ms), bytes_out=dict(st.bytes_out),
            capture_to_output_ms=(end - st.t_capture_us) / 1e3, bytes_in=self._bytes_in_since_last(),
            drops=self.drops(), late=st.late,
        )
        self.history.append(rec)
        self._recent.append((end, rec.capture_to_output_ms))
        self.counters["frames_done"] += 1
        self.counters[f"frames_{fused.method}"] += 1
        if self._log is not None:
            self._log.write(rec.log_line() + "\n")
            self._log.flush()
        if self._pred is not None:
            self._pred.write(rec.predictions_line() + "\n")
            self._pred.flush()
        return rec

    def _bytes_in_since_last(self) -> int:
        total = self.link.counters()["bytes_received"]
        n, self._bytes_in_seen = total - self._bytes_in_seen, total
        return n

    def drops(self) -> dict[str, int]:
        """Everything dropped so far, by reason (non-zero only): link rejects, decode rejects, inbox drops, frames."""
        link = self.link.counters()
        out = {f"rx_{k}": link[k] for k in ("unsigned", "bad_signature", "replay", "unknown_id", "crc", "malformed")}
        out["rx_undecodable"] = self.decode_rejects.total_rejects
        out.update({f"inbox_{k}": int(v) for k, v in self.inbox.counters.items()})
        out.update({k: int(v) for k, v in self.counters.items() if k.startswith("dropped_")})
        return {k: v for k, v in out.items() if v}

    def process(self, frame: CameraFrame, world_from_body: F64) -> FrameRecord:
        """All steps of one frame in real time: waits for requests and answers up to the deadlines.

        It takes max(``deadline_ms`` after the capture, the node's own work) plus the fusion, so the node runs
        at most at 1000 / ``deadline_ms`` Hz. A frame whose perceive and answer end after t + ``deadline_ms`` is
        late (``counters["frames_late"]``, ``"late"`` in its log line): the peers fused that instant without
        its answer (they count it ``stale``), and it fuses at once with what has arrived.
        """
        st = self.perceive(frame, world_from_body)
        self.pump_until(st.t_capture_us + self.timing.request_wait_ms * 1000)
        self.answer(st)
        deadline_us = st.t_capture_us + self.timing.deadline_ms * 1000
        if self.clock_us() > deadline_us:
            st.late = True
            self.counters["frames_late"] += 1
        self.pump_until(deadline_us)
        rec = self.finish(st)
        self.inbox.prune(self.clock_us())
        return rec

    def drop_frame(self, reason: str) -> None:
        """Count a camera frame that was not processed (``busy``: a newer frame came before the node could start
        it; ``no_pose``, ``stale_pose``)."""
        self.counters["frames_dropped"] += 1
        self.counters[f"dropped_{reason}"] += 1

    # --- status ----------------------------------------------------------------------------

    def status(self) -> codec.NodeStatus:
        """LIF_NODE_STATUS of this node now (counters cumulative)."""
        now = self.clock_us()
        link = self.link.counters()
        lat = sorted(ms for _, ms in self._recent)
        recent = [t for t, _ in self._recent if now - t <= 5_000_000]
        rate = (len(recent) - 1) / ((recent[-1] - recent[0]) / 1e6) if len(recent) >= 2 and recent[-1] > recent[0] \
            else 0.0
        cpu_s, wall_s = time.process_time() - self._cpu0[0], time.monotonic() - self._cpu0[1]
        self._cpu0 = (time.process_time(), time.monotonic())
        heard = self.inbox.peers_heard(now)
        bytes_out = sum(v for k, v in self.counters.items() if k.startswith("bytes_out_"))
        msgs_out = sum(v for k, v in self.counters.items() if k.startswith("msgs_out_"))
        return codec.NodeStatus(
            uptime_ms=max(0, (now - self._t0_us) // 1000), frames_done=self.counters["frames_done"],
            frames_dropped=self.counters["frames_dropped"], bytes_in=link["bytes_received"], bytes_out=bytes_out,
            msgs_in=link["accepted"], msgs_out=msgs_out, frame_rate_hz=max(0.0, rate),
            latency_p50_ms=int(lat[len(lat) // 2]) if lat else 0, latency_max_ms=int(lat[-1]) if lat else 0,
            peers_heard=heard, state=LIF_NODE_STATE_RUNNING if heard else LIF_NODE_STATE_DEGRADED,
            rejects_bad_signature=link["bad_signature"], rejects_old_timestamp=link["replay"],
            rejects_unsigned=link["unsigned"], rejects_unknown_id=link["unknown_id"], rejects_bad_crc=link["crc"],
            rejects_malformed=link["malformed"] + self.decode_rejects.total_rejects,
            msgs_late=self.inbox.counters["stale"],
            cpu_load_pct=min(255, int(100 * cpu_s / wall_s / (os.cpu_count() or 1))) if wall_s > 0 else 0,
        )

    def send_status(self) -> None:
        """Send LIF_NODE_STATUS to the ground station."""
        self._send(self.gcs_link or self.link, [codec.encode_node_status(self.status())], "status")

    def close(self) -> None:
        for f in (self._log, self._pred):
            if f is not None:
                f.close()
        self._log = self._pred = None
