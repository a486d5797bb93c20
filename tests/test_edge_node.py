"""EdgeNode's steps on in-memory links with stub detectors: what a node sends, keeps, fuses and survives."""

from __future__ import annotations

import time

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.camera import CameraFrame
from edge.config import TimingConfig
from edge.detector import BoxDetectorAdapter
from edge.exchange import ExchangeConfig
from edge.node import EdgeNode
from edge.swarm import SWARM_KEY, MemoryBus, SimClock, deliver
from lifcore.bev_grid import BevGrid
from lifcore.mavlink import codec
from lifcore.mavlink.secure_link import REJECT_REASONS, SecureLink

T0_US = 1_700_000_000_000_000
CAR = (4.5, 1.9, 1.6)


def _car(x: float, y: float) -> list[float]:
    return [x, y, 0.8, *CAR, 0.3]


def _stub(boxes: list[list[float]], scores: list[float]) -> BoxDetectorAdapter:
    b, s = np.array(boxes, float).reshape(-1, 7), np.array(scores, float)
    return BoxDetectorAdapter(lambda imgs, cams, origin: (b, s, np.zeros((0, 2)), np.zeros(0)), BevGrid(), "stub")


def _frame(t_us: int, index: int = 0) -> CameraFrame:
    img = np.zeros((8, 8, 3), np.uint8)
    K = np.array([[4.0, 0, 4], [0, 4.0, 4], [0, 0, 1]])
    return CameraFrame(t_us, index, (img,) * 5, np.stack([K] * 5), np.stack([np.eye(4)] * 5), "test")


def _pose(x: float, y: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, 60.0]
    return T


def _swarm(detectors, exchange=None):
    bus, clock = MemoryBus(), SimClock()
    transports = [bus.endpoint() for _ in detectors]
    nodes = [EdgeNode(d, SecureLink(t, SWARM_KEY, u, u + 1, 191), exchange, TimingConfig(), clock_us=clock)
             for u, (d, t) in enumerate(zip(detectors, transports, strict=True))]
    return nodes, transports, clock


def _lockstep(nodes, transports, clock, t_us, poses):
    clock.t_us = t_us
    states = [n.perceive(_frame(t_us), p) for n, p in zip(nodes, poses, strict=True)]
    deliver(nodes, transports)
    for n, s in zip(nodes, states, strict=True):
        n.answer(s)
    deliver(nodes, transports)
    recs = [n.finish(s) for n, s in zip(nodes, states, strict=True)]
    deliver(nodes, transports)
    return recs


def test_each_node_gets_the_car_only_its_peer_saw():
    nodes, transports, clock = _swarm([_stub([_car(10, 0)], [0.9]), _stub([_car(-20, 30)], [0.8])])
    a, b = _lockstep(nodes, transports, clock, T0_US, [_pose(0, 0), _pose(5, 5)])
    assert a.method == b.method == "late" and a.peers == (2,) and b.peers == (1,)
    for rec, other in ((a, (-20, 30)), (b, (10, 0))):
        d = np.hypot(*(rec.fused_boxes_world[:, :2] - other).T)
        assert d.min() < 0.02  # the peer's car, through the 2 cm wire format
        assert len(rec.fused_scores) == 2 and len(rec.single_scores) == 1


def test_a_lone_node_degrades_to_its_own_result():
    nodes, transports, clock = _swarm([_stub([_car(10, 0)], [0.9])])
    (rec,) = _lockstep(nodes, transports, clock, T0_US, [_pose(0, 0)])
    assert rec.method == "single" and rec.peers == ()
    np.testing.assert_array_equal(rec.fused_boxes_world, rec.single_boxes_world)


def test_the_budget_bounds_what_a_node_sends_its_peers():
    many = [_car(4.0 * i - 60, 4.0 * j - 60) for i in range(30) for j in range(4)]
    for budget in (300, 800, 2000):
        nodes, transports, clock = _swarm([_stub(many, [0.5] * len(many)), _stub([], [])],
                                          ExchangeConfig(budget_bytes=budget))
        a, b = _lockstep(nodes, transports, clock, T0_US, [_pose(0, 0), _pose(0, 0)])
        sent = a.bytes_out["request"] + a.bytes_out["answer"]
        assert 0 < sent <= budget
        assert b.peer_boxes == a.sent_boxes > 0


def test_stale_and_future_peer_frames_are_dropped_not_fused():
    nodes, transports, clock = _swarm([_stub([], []), _stub([_car(10, 0)], [0.9])])
    clock.t_us = T0_US
    old = nodes[1].perceive(_frame(T0_US - 5_000_000), _pose(0, 0))  # 5 s old: past max_age
    nodes[1].answer(old)
    ahead = nodes[1].perceive(_frame(T0_US + 2_000_000), _pose(0, 0))  # 2 s ahead of the clock
    nodes[1].answer(ahead)
    deliver(nodes, transports)
    assert nodes[0].inbox.counters["stale"] > 0 and nodes[0].inbox.counters["future"] > 0
    st_ = nodes[0].perceive(_frame(T0_US), _pose(0, 0))
    rec = nodes[0].finish(st_)
    assert rec.method == "single" and rec.peers == ()


def _valid_datagrams() -> list[bytes]:
    """What node 0 (sysid 1) sends in one frame, as node 1 receives it: request, answer, fused boxes, status."""
    nodes, transports, clock = _swarm([_stub([_car(10, 0), _car(30, 3)], [0.9, 0.5]), _stub([], [])])
    clock.t_us = T0_US
    st_ = nodes[0].perceive(_frame(T0_US), _pose(0, 0))
    nodes[0].answer(st_)
    nodes[0].finish(st_)
    nodes[0].send_status()
    sent = []
    while data := transports[1].recv(0.0):
        sent.append(data)
    return sent


VALID = _valid_datagrams()  # node 0 (sysid 1): its request, answer, fused boxes and status, one frame each
VALID_SIGNED_S = time.time()  # a receiver on this clock finds VALID's signing timestamps fresh (a new stream)


def _fresh_peer() -> EdgeNode:
    """Node 1 (sysid 2), hearing sysid 1 for the first time, its link clock at VALID's signing time (so whether a
    VALID frame is fresh or a replay does not depend on how long the test session has run)."""
    clock = SimClock()
    clock.t_us = T0_US
    link = SecureLink(MemoryBus().endpoint(), SWARM_KEY, 1, 2, 191, clock=lambda: VALID_SIGNED_S)
    return EdgeNode(_stub([], []), link, None, TimingConfig(), clock_us=clock)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=400),
                 st.tuples(st.sampled_from(range(len(VALID))), st.integers(0, 300), st.integers(0, 255)).map(
                     lambda t: bytearray(VALID[t[0]])[:t[1]] + bytes([t[2]]) + bytearray(VALID[t[0]])[t[1] + 1:])))
def test_a_node_never_raises_on_what_it_receives(data):
    data = bytes(data)
    node = _fresh_peer()
    reasons = (*REJECT_REASONS, "accepted")
    c0 = node.link.counters()
    node.receive(data)  # must not raise
    c1 = node.link.counters()
    node.receive(data)  # the same again: a replay
    c2 = node.link.counters()
    first = {k: c1[k] - c0[k] for k in reasons}
    second = {k: c2[k] - c1[k] for k in reasons}
    # a datagram that starts with an intact valid frame (unchanged, or with one byte appended) is accepted once;
    # any changed byte of a frame (header, payload, CRC, signature) gets it refused: the CRC or the HMAC catches it
    intact = next((v for v in VALID if data.startswith(v)), None)
    if intact is None:
        assert first["accepted"] == 0
        assert (sum(first.values()) > 0) == (len(data) > 0)  # every non-empty datagram is counted somewhere
        assert not node.inbox.accepted and not node.inbox.counters
        heard_boxes = False
    else:
        assert first == {**dict.fromkeys(reasons, 0), "accepted": 1, "malformed": len(data) - len(intact)}
        (item,) = codec.LifPacketDecoder().feed(intact)
        if isinstance(item, codec.BoxesPart) and item.fused:  # for the ground station: counted, not kept
            assert node.inbox.counters == {"fused_for_gcs": 1} and not node.inbox.accepted
        else:
            assert node.inbox.accepted == {item.kind: 1} and not node.inbox.counters
        heard_boxes = isinstance(item, codec.BoxesPart) and not item.fused
    # the second copy: what was accepted is now a replay; everything else is refused again for the same reason
    assert second == {**first, "accepted": 0, "replay": first["replay"] + first["accepted"]}
    assert node.decode_rejects.total_rejects == 0
    st_ = node.perceive(_frame(T0_US), _pose(0, 0))
    node.answer(st_)
    rec = node.finish(st_)  # and the node goes on, with the peer's boxes if those were what arrived intact
    assert rec.peers == ((1,) if heard_boxes else ())


def test_status_reports_frames_bytes_and_rejects():
    nodes, transports, clock = _swarm([_stub([_car(10, 0)], [0.9]), _stub([], [])])
    _lockstep(nodes, transports, clock, T0_US, [_pose(0, 0), _pose(0, 0)])
    nodes[1].receive(b"\xfd\x05not a frame at all")
    s = nodes[1].status()
    assert s.frames_done == 1 and s.bytes_out > 0 and s.bytes_in > 0 and s.msgs_in > 0
    assert s.rejects_malformed >= 1 and s.peers_heard == 1
    msg = codec.encode_node_status(s)  # it packs
    assert msg.frames_done == 1
