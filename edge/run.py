"""``lif edge run``: one UAV's node in real time, assembled from its config.

    lif edge run --config /etc/lif/edge-0.toml [--set exchange.budget_bytes=1500] [--duration 60]

Startup: the offline checks (models, key, paths, cameras: :mod:`edge.checks`), then the
autopilot link (a HEARTBEAT and pose telemetry within ``autopilot.silent_timeout_s``). Then, until
stopped (SIGTERM/SIGINT, ``--duration``, ``--frames`` or ``timing.frame_timeout_s`` without a frame):
receive from the radio, turn camera frames into :meth:`EdgeNode.process` calls with the pose at
their capture time, and send LIF_NODE_STATUS every ``node.status_period_s``. A frame whose pose is
not available within :data:`POSE_WAIT_US` is dropped and counted (``no_pose``); one whose pose would
be older than ``autopilot.max_pose_age_ms`` is dropped at once (``stale_pose``).

Under load the node never queues frames (:func:`newest_frame`): at most one waits, the newest; every
frame that came while the node was busy and is not the newest is dropped and counted (``busy``), so a
frame starts at most one frame's work after its capture and the latency does not grow. The counts are
in every frame's log line (``drops``: ``dropped_busy``...), LIF_NODE_STATUS (``frames_dropped``) and the
exit summary; frames that missed their own deadline are counted as ``frames_late`` (:meth:`EdgeNode.process`).
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from edge.camera import CameraFrame, OpenCvCameraSource, ReplayCameraSource, Rig
from edge.checks import run_startup_checks, wait_for_autopilot
from edge.config import EdgeConfig
from edge.detector import LifOnnxDetector
from edge.node import EdgeNode, FrameRecord
from edge.pose.buffer import PoseTooOldError, PoseUnavailableError
from edge.pose.gates import MotionLimits
from edge.pose.source import MavlinkPoseSource
from lifcore.clock import now_us
from lifcore.mavlink.secure_link import SecureLink, TimestampStore, load_key
from lifcore.mavlink.transport import open_transport

POSE_WAIT_US = 300_000  # a capture time the pose buffer does not cover yet: wait this long for telemetry
IDLE_POLL_S = 0.01
ALL_LIF_MESSAGE_IDS = range(60100, 60105)


@dataclass
class RunSummary:
    """What one ``lif edge run`` did."""

    startup: list[str]
    frames: int = 0
    dropped: dict[str, int] = field(default_factory=dict)  # camera frames not processed, by reason
    late: int = 0  # frames processed whose perceive + answer ended after their deadline
    link: dict[str, int] = field(default_factory=dict)
    inbox: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    reason: str = ""
    autopilot: dict[str, Any] = field(default_factory=dict)  # the pose source's status (clock, lock, rejects)


def build_detector(cfg: EdgeConfig) -> Any:
    """The config's detector: the ONNX pair of ``models`` (``fusion = ""``: late fusion)."""
    return LifOnnxDetector(cfg.models.dir, cfg.models.encoder, cfg.models.fusion, cfg.models.threads)


def open_link(url: str, cfg: EdgeConfig) -> Any:
    """A signed link for the node on ``url`` (key, link id, system/component id and timestamp store of ``cfg``)."""
    key = load_key(cfg.radio.key_file) if cfg.radio.key_file else bytes(32)
    store = TimestampStore(cfg.radio.state_file) if cfg.radio.state_file else None
    accept = ALL_LIF_MESSAGE_IDS if cfg.radio.accept_unsigned else ()
    return SecureLink(open_transport(url), key, cfg.link_id, cfg.node.system_id, cfg.node.component_id,
                      timestamp_store=store, accept_unsigned_ids=accept)


def open_pose_source(cfg: EdgeConfig, log: Callable[[str], None] | None = None) -> MavlinkPoseSource:
    """The autopilot link of ``cfg.autopilot``: its URL, age limit, motion gates and signing key (if any)."""
    a = cfg.autopilot
    key = load_key(a.key_file) if a.key_file else None
    return MavlinkPoseSource.open(a.url, max_pose_age_ms=a.max_pose_age_ms,
                                  limits=MotionLimits(a.max_speed_m_s, a.max_accel_m_s2),
                                  key=key, link_id=cfg.link_id, log=log)


def frame_pose(pose_source: Any, t_capture_us: int) -> tuple[Any, str | None]:
    """``(world_from_body, None)`` at a capture time; ``(None, "stale_pose")`` to drop the frame now (its pose
    would be older than ``autopilot.max_pose_age_ms``); ``(None, None)`` when the telemetry may still come."""
    try:
        return pose_source.pose_at(t_capture_us).world_from_body, None
    except PoseTooOldError:
        return None, "stale_pose"
    except PoseUnavailableError:
        return None, None


def newest_frame(waiting: CameraFrame | None, polled: Sequence[CameraFrame]) -> tuple[CameraFrame | None, int]:
    """The one frame to keep (the newest by capture time of the one waiting and those just polled) and how
    many older ones to drop: the node works on the newest frame and never builds a queue."""
    frames = [*([waiting] if waiting is not None else []), *polled]
    if not frames:
        return None, 0
    return max(frames, key=lambda f: f.t_capture_us), len(frames) - 1


def open_camera(cfg: EdgeConfig, pose_source: Any) -> Any:
    """The config's camera source (replay: the dataset at the autopilot's CAMERA_TRIGGERs; opencv: 5 devices)."""
    c = cfg.camera
    if c.source == "replay":
        return ReplayCameraSource(c.dataset, c.split, c.scene, cfg.node.uav_index, pose_source)
    return OpenCvCameraSource(c.devices, Rig.load(c.calibration) if c.calibration else None, c.rate_hz)


class NodeRunner:
    """The real-time loop of one node (its sockets, threads and camera are opened by :meth:`start`)."""

    def __init__(self, cfg: EdgeConfig, log: Callable[[str], None] | None = None,
                 on_frame: Callable[[FrameRecord], None] | None = None) -> None:
        self.cfg = cfg
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.on_frame = on_frame
        self.stop_event = threading.Event()
        self.node: EdgeNode | None = None
        self.pose_source: Any = None
        self.camera: Any = None
        self.summary = RunSummary([])

    def start(self) -> None:
        """Checks, then models, links, autopilot and camera. Raises StartupError (or ConfigError) on a failure."""
        cfg = self.cfg
        lines = run_startup_checks(cfg)
        for line in lines:
            self.log(f"check: {line}")
        detector = build_detector(cfg)
        link = open_link(cfg.radio.url, cfg)
        gcs = open_link(cfg.gcs.url, cfg) if cfg.gcs.url else None
        self.node = EdgeNode(detector, link, cfg.exchange, cfg.timing, gcs, log_path=cfg.node.log_path or None,
                             predictions_path=cfg.node.predictions_path or None)
        self.node.send_status()  # the radio (emulator, router) learns where this node is
        self.pose_source = open_pose_source(cfg, self.log)
        self.pose_source.start()
        self.log(f"ready: models loaded, waiting for the autopilot on {cfg.autopilot.url}")
        lines.append(wait_for_autopilot(self.pose_source, cfg.autopilot.silent_timeout_s, cfg.autopilot.url))
        self.log(f"check: {lines[-1]}")
        self.camera = open_camera(cfg, self.pose_source)
        self.summary.startup = lines
        self.log(f"node {cfg.node.system_id} ({detector.name}) running: radio {cfg.radio.url}, "
                 f"autopilot {cfg.autopilot.url}, camera {cfg.camera.source}")

    def run(self, duration_s: float | None = None, max_frames: int | None = None) -> RunSummary:
        """Serve until stopped; returns the summary (the node stays open until :meth:`close`)."""
        assert self.node is not None, "start() first"
        node, cfg = self.node, self.cfg
        t_start = time.monotonic()
        t_end = t_start + duration_s if duration_s else float("inf")
        next_status = time.monotonic() + cfg.node.status_period_s
        last_frame = time.monotonic()
        waiting: CameraFrame | None = None  # the newest frame not processed yet (its pose may still come)
        reason = "stopped"
        while not self.stop_event.is_set():  # bounded by t_end / stop / frame limits
            now = time.monotonic()
            if now >= t_end:
                reason = "duration reached"
                break
            if max_frames is not None and self.summary.frames >= max_frames:
                reason = f"{max_frames} frames done"
                break
            if cfg.timing.frame_timeout_s and now - last_frame > cfg.timing.frame_timeout_s:
                reason = f"no camera frame for {cfg.timing.frame_timeout_s:g} s"
                break
            waiting, skipped = newest_frame(waiting, self.camera.poll(0.0))
            for _ in range(skipped):
                node.drop_frame("busy")
            pose = None
            if waiting is not None:
                pose, drop = frame_pose(self.pose_source, waiting.t_capture_us)
                if pose is not None:
                    frame, waiting = waiting, None
                    rec = node.process(frame, pose)
                    self.summary.frames += 1
                    last_frame = time.monotonic()
                    if self.on_frame is not None:
                        self.on_frame(rec)
                elif drop is not None or now_us() - waiting.t_capture_us > POSE_WAIT_US:
                    node.drop_frame(drop or "no_pose")
                    waiting = None
            if pose is None:  # nothing was processed: listen to the radio before looking again
                node.pump(IDLE_POLL_S)
            if time.monotonic() >= next_status:
                next_status += cfg.node.status_period_s
                node.send_status()
        self.summary.reason = reason
        self.summary.wall_s = time.monotonic() - t_start
        self.summary.dropped = {k[8:]: v for k, v in node.counters.items() if k.startswith("dropped_")}
        self.summary.late = node.counters["frames_late"]
        self.summary.link = node.link.counters()
        self.summary.inbox = dict(node.inbox.counters)
        self.summary.autopilot = self.pose_source.status()
        return self.summary

    def close(self) -> None:
        for part in (self.camera, self.pose_source):
            if part is not None:
                part.close()
        if self.node is not None:
            self.node.close()
            self.node.link.close()
            if self.node.gcs_link is not None:
                self.node.gcs_link.close()


def run_from_config(cfg: EdgeConfig, duration_s: float | None = None, max_frames: int | None = None) -> RunSummary:
    """Start a node, serve until stopped (SIGTERM/SIGINT too), close; the summary."""
    runner = NodeRunner(cfg)
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda *_: runner.stop_event.set())
    try:
        runner.start()
        return runner.run(duration_s, max_frames)
    finally:
        runner.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
