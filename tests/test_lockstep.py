"""The lockstep engine (edge.swarm.Lockstep, run_lockstep): the node's steps at its deadlines over
in-memory links that follow the radio emulator's model, and the recorded-perception detector."""

from __future__ import annotations

import numpy as np
import pytest

from edge.camera import CameraFrame
from edge.detector import BoxDetectorAdapter, Perception, RecordedDetector
from edge.results import FrameResults
from edge.swarm import Lockstep, SwarmFrame, run_lockstep
from lifcore.bev_grid import BevGrid
from lifcore.link_model import LinkParams

T0_US = 1_700_000_000_000_000
CAR = (4.5, 1.9, 1.6)
META = {"bev_grid": {"x_min_m": -102.4, "x_max_m": 102.4, "y_min_m": -102.4, "y_max_m": 102.4, "cell_m": 1.6},
        "image_width_px": 400, "image_height_px": 224, "n_cameras": 5,
        "thresholds": {"box_score": 0.1, "centre_score": 0.2, "max_boxes": 500, "max_centres_per_camera": 100}}


def _stub(x: float, y: float) -> BoxDetectorAdapter:
    b = np.array([[x, y, 0.8, *CAR, 0.3]])
    return BoxDetectorAdapter(lambda imgs, cams, origin: (b, np.array([0.9]), np.zeros((0, 2)), np.zeros(0)),
                              BevGrid(), "stub")


def _frames(t_us: int, n: int, index: int = 0) -> list[SwarmFrame]:
    cam = CameraFrame(t_us, index, (), np.zeros((0, 3, 3)), np.zeros((0, 4, 4)), "test")
    return [SwarmFrame(cam, np.eye(4), np.zeros((0, 7))) for _ in range(n)]


def test_a_perfect_link_delivers_each_peers_car():
    swarm = Lockstep([_stub(10, 0), _stub(-20, 30)])
    a, b = swarm.step(_frames(T0_US, 2))
    assert a.method == b.method == "late" and a.peer_boxes == b.peer_boxes == 1
    assert np.hypot(*(a.fused_boxes_world[:, :2] - (-20, 30)).T).min() < 0.02


def test_a_dead_link_leaves_each_node_alone():
    swarm = Lockstep([_stub(10, 0), _stub(-20, 30)], link=LinkParams(loss=1.0))
    a, b = swarm.step(_frames(T0_US, 2))
    assert a.method == b.method == "single" and a.peer_boxes == 0
    counters = swarm.close()
    assert all(c["link_accepted"] == 0 for c in counters)


def test_latency_past_the_deadline_misses_the_frame_and_is_dropped_later():
    """A 400 ms link: requests arrive after the 120 ms wait and answers after the 250 ms deadline."""
    swarm = Lockstep([_stub(10, 0), _stub(-20, 30)], link=LinkParams(latency_ms=400.0))
    a, _ = swarm.step(_frames(T0_US, 2))
    assert a.method == "single"
    a2, _ = swarm.step(_frames(T0_US + 500_000, 2, index=1))  # last frame's answers arrive now: not this frame's
    assert a2.method == "single" and a2.peer_boxes == 0


def test_duplicated_packets_change_nothing():
    clean = Lockstep([_stub(10, 0), _stub(-20, 30)]).step(_frames(T0_US, 2))
    dup = Lockstep([_stub(10, 0), _stub(-20, 30)], link=LinkParams(duplicate=1.0)).step(_frames(T0_US, 2))
    for c, d in zip(clean, dup, strict=True):
        np.testing.assert_array_equal(c.fused_boxes_world, d.fused_boxes_world)
        assert c.peer_boxes == d.peer_boxes


def test_a_lossy_link_is_reproducible_from_its_seed():
    def run(seed: int) -> list[int]:
        swarm = Lockstep([_stub(10, 0), _stub(-20, 30), _stub(5, 5)], link=LinkParams(loss=0.5), seed=seed)
        return [r.peer_boxes for k in range(6) for r in swarm.step(_frames(T0_US + k * 500_000, 3, k))]

    assert run(3) == run(3)
    assert run(3) != run(4)


def _recorded(x: float, origin: tuple[float, float], shared_x: float | None = None) -> Perception:
    def res(xx: float) -> FrameResults:
        return FrameResults(np.array([[xx, 0.0, 0.8, *CAR, 0.0]]), np.array([0.8]), np.zeros((0, 2)), np.zeros(0),
                            np.zeros(0, np.int64), np.zeros(BevGrid(cell_m=1.6).shape, np.float32))
    return Perception(res(x), np.array(origin, float), None, {}, res(shared_x) if shared_x is not None else None)


def test_a_recorded_detector_replays_in_order_and_shares_what_it_is_told():
    # UAV 0 keeps a car at x = 10 but shares one at x = 12 (a peer whose pose is off); UAV 1 sees x = -30
    d0 = RecordedDetector(META, [_recorded(10.0, (0, 0), shared_x=12.0)], None, "rec0")
    d1 = RecordedDetector(META, [_recorded(-30.0, (0, 0))], None, "rec1")
    r0, r1 = Lockstep([d0, d1]).step(_frames(T0_US, 2))
    assert r0.single_boxes_world[0, 0] == 10.0  # its own output is what it keeps
    assert np.isclose(sorted(r1.fused_boxes_world[:, 0])[-1], 12.0, atol=0.02)  # the peer got the shared box
    with pytest.raises(ValueError, match="no recorded frame left"):
        d0.perceive((), (), np.zeros(2))


def test_a_recorded_detector_out_of_step_is_an_error():
    d = RecordedDetector(META, [_recorded(10.0, (50.0, 0.0))], None, "rec")
    with pytest.raises(ValueError, match="out of step"):
        d.perceive((), (), np.zeros(2))


def test_run_lockstep_scores_every_uav_of_every_keyframe():
    scenes = [(f"scene_{s}", [_frames(T0_US + k * 500_000, 2, k) for k in range(3)]) for s in range(2)]
    run = run_lockstep(scenes, lambda scene: [_stub(10, 0), _stub(-20, 30)], progress=False)
    assert sorted(run.records) == sorted((f"scene_{s}", k, u) for s in range(2) for k in range(3) for u in range(2))
    assert run.specs == ["stub", "stub"] and len(run.counters) == 2
    assert all(r.method == "late" for r in run.records.values())
