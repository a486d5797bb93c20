"""A node under load (``lif edge run``'s loop, :class:`edge.run.NodeRunner`): a camera faster than the node can
process, on a real loopback radio socket. The node must work on the newest frame, skip (and count) the ones that
came while it was busy and never let a queue, and so the latency, grow."""

from __future__ import annotations

import itertools
import time
from types import SimpleNamespace

import numpy as np

from edge.camera import CameraFrame
from edge.config import EdgeConfig, NodeConfig, TimingConfig
from edge.detector import BoxDetectorAdapter
from edge.node import EdgeNode
from edge.run import NodeRunner, newest_frame
from edge.swarm import SWARM_KEY
from lifcore.bev_grid import BevGrid
from lifcore.clock import now_us
from lifcore.mavlink.secure_link import SecureLink
from lifcore.mavlink.transport import UdpTransport

CAMERA_PERIOD_S = 0.02  # a 50 Hz camera
WORK_S = 0.06  # the detector's time per frame: the node can do ~15 frames/s, so it must skip ~2 of every 3
RUN_S = 2.0  # a queue would reach (WORK_S - CAMERA_PERIOD_S) / CAMERA_PERIOD_S * RUN_S = 4 s of latency
LATENCY_BOUND_MS = 500.0  # newest-frame policy: <= 2 * (WORK_S + CAMERA_PERIOD_S) = 160 ms, slack for a busy CI


def _frame(t_us: int, index: int) -> CameraFrame:
    img = np.zeros((8, 8, 3), np.uint8)
    K = np.array([[4.0, 0, 4], [0, 4.0, 4], [0, 0, 1]])
    return CameraFrame(t_us, index, (img,) * 5, np.stack([K] * 5), np.stack([np.eye(4)] * 5), "test")


class FastCamera:
    """Every frame due since the last poll, each stamped with its own capture time (as the replay source
    returns every trigger that came while the node was busy): the worst case for a queue."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.t0 = time.monotonic()
        self.t0_us = now_us()
        self.emitted = 0
        self.newest_index = -1

    def poll(self, timeout_s: float = 0.0) -> list[CameraFrame]:
        due = int((time.monotonic() - self.t0) / self.period_s) + 1
        frames = [_frame(self.t0_us + int(i * self.period_s * 1e6), i) for i in range(self.emitted, due)]
        self.emitted = max(self.emitted, due)
        self.newest_index = self.emitted - 1
        return frames

    def close(self) -> None:
        pass


class FixedPose:
    """A pose for every capture time (the pose buffer is not what is under test)."""

    def pose_at(self, t_capture_us: int) -> SimpleNamespace:
        T = np.eye(4)
        T[2, 3] = 60.0
        return SimpleNamespace(world_from_body=T)

    def status(self) -> dict:
        return {}

    def close(self) -> None:
        pass


def _loopback_link(sysid: int, to: UdpTransport) -> SecureLink:
    """A signed link of system ``sysid`` sending to ``to``'s socket on 127.0.0.1."""
    return SecureLink(UdpTransport(("127.0.0.1", 0), to.local_address), SWARM_KEY, sysid - 1, sysid, 191)


def test_a_node_behind_its_camera_works_on_the_newest_frame_and_counts_what_it_skips():
    camera = FastCamera(CAMERA_PERIOD_S)
    started_on: list[int] = []  # the camera's newest frame index when the detector started each frame

    def slow_detect(images, cameras, origin):
        started_on.append(camera.newest_index)
        time.sleep(WORK_S)
        return np.zeros((0, 7)), np.zeros(0), np.zeros((0, 2)), np.zeros(0)

    sink = UdpTransport(("127.0.0.1", 0), None)  # the radio: hears the node, says nothing
    cfg = EdgeConfig(node=NodeConfig(status_period_s=0.25), timing=TimingConfig(deadline_ms=30, request_wait_ms=10))
    runner = NodeRunner(cfg, log=lambda line: None)
    node = EdgeNode(BoxDetectorAdapter(slow_detect, BevGrid(), "slow"), _loopback_link(1, sink), cfg.exchange,
                    cfg.timing)
    runner.node, runner.pose_source, runner.camera = node, FixedPose(), camera
    records = []
    runner.on_frame = records.append
    try:
        summary = runner.run(duration_s=RUN_S)
        status = node.status()
    finally:
        runner.close()
        sink.close()

    done = [r.frame_index for r in records]
    assert len(done) >= 5 and summary.frames == len(done)
    assert done == started_on, "every frame processed was the camera's newest when the node started it"
    assert all(b > a for a, b in itertools.pairwise(done))
    dropped = node.counters["dropped_busy"]
    assert dropped >= len(done), "a camera 3x faster than the node: most frames skipped"
    assert camera.emitted - len(done) - dropped in (0, 1)  # at most the newest one still waiting at the exit
    # the same count everywhere it is said: exit summary, LIF_NODE_STATUS, the frames' log lines
    assert summary.dropped == {"busy": dropped} and status.frames_dropped == dropped
    assert records[-1].drops["dropped_busy"] <= dropped and '"dropped_busy"' in records[-1].log_line()
    # no backlog: the latency stays bounded by one frame's wait plus its own work, however long the node runs
    worst = max(r.capture_to_output_ms for r in records)
    assert worst < LATENCY_BOUND_MS, f"capture to output grew to {worst:.0f} ms"
    # the detector alone overruns the 30 ms deadline: every frame is late, and says so
    assert summary.late == len(done) == node.counters["frames_late"] and all(r.late for r in records)
    assert '"late": true' in records[-1].log_line()


def test_newest_frame_keeps_one_frame_and_counts_the_rest():
    a, b, c = _frame(1, 0), _frame(2, 1), _frame(3, 2)
    assert newest_frame(None, []) == (None, 0)
    assert newest_frame(a, []) == (a, 0)
    assert newest_frame(a, [b, c]) == (c, 2)
    assert newest_frame(c, [a]) == (c, 1)  # a late-delivered older frame never replaces a newer one


def test_a_node_behind_its_deadline_still_takes_every_datagram_already_queued():
    rx = UdpTransport(("127.0.0.1", 0), None)
    node = EdgeNode(BoxDetectorAdapter(lambda *a: (np.zeros((0, 7)), np.zeros(0), np.zeros((0, 2)), np.zeros(0)),
                                       BevGrid(), "stub"), SecureLink(rx, SWARM_KEY, 0, 1, 191), None, TimingConfig())
    peer = EdgeNode(node.detector, _loopback_link(2, rx), None, TimingConfig())
    try:
        for _ in range(5):
            peer.send_status()  # loopback: on rx's socket when sendto returns
        assert node.pump(0.0) == 5  # past its deadline (a zero wait): all of them, not one per wait
    finally:
        for n in (node, peer):
            n.close()
            n.link.close()
