"""The communication benchmarks' mechanics on a hand-made two-UAV world (no models): real packets, real
budget, the link model's losses, the latency and pose perturbations."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the [train] extra")

from edge.results import FrameResults
from export.cache import CacheEntry
from lif import bench_comm as bc
from lifcore.bev_grid import BevGrid
from lifcore.mavlink import codec, sizes

CAR = [4.5, 1.9, 1.6, 0.0]


def _entry(u: int, origin, cars_xy, scores) -> CacheEntry:
    b = np.array([[x, y, 0.8, *CAR] for x, y in cars_xy]).reshape(-1, 7)
    res = FrameResults(b, np.asarray(scores, float), b[:, :2].copy(), np.asarray(scores, float),
                       np.zeros(len(b), np.int64), np.zeros((128, 128), np.float32))
    gt = np.array([[x, y, 0.8, *CAR] for x, y in [(10.0, 0.0), (-20.0, 15.0)]])
    return CacheEntry(("scene_0001", 0, u), np.asarray(origin, float), np.zeros((64, 128, 128), np.float16), res,
                      {}, gt)


def _setup(velocity=None) -> bc.Setup:
    cache = {("scene_0001", 0, 0): _entry(0, (0, 0), [(10.0, 0.0)], [0.9]),  # each UAV sees one of the two cars
             ("scene_0001", 0, 1): _entry(1, (5, 5), [(-20.0, 15.0)], [0.8])}
    meta = {"bev_grid": {"x_min_m": -102.4, "x_max_m": 102.4, "y_min_m": -102.4, "y_max_m": 102.4, "cell_m": 1.6},
            "image_width_px": 400, "image_height_px": 224, "n_cameras": 5,
            "thresholds": {"box_score": 0.1, "centre_score": 0.2, "max_boxes": 500, "max_centres_per_camera": 100}}
    return bc.Setup(cache, BevGrid(), 2, {}, None, velocity or {}, meta=meta)


def test_late_fusion_gets_the_peer_car_through_real_packets():
    alone = bc.no_fusion(_setup())
    late = bc.run_lif_like(_setup(), "Late fusion", bc.Condition())
    assert late["mAP"] > alone["mAP"]
    # Per UAV and frame (both UAVs alike), signed MAVLink 2 frames of payload + 10 header + 2 CRC + 13 signature:
    # - its request: LIF_UNCERTAINTY_REQUEST's 25-byte header + the mask data. The zero heatmap is uncertain
    #   everywhere (U = 1 - |0 - 0.15| = 0.85 > 0.5), so the 32 x 32 mask (the 128 x 128 grid / request_factor 4)
    #   is all set: runs (clear 0, set 1024) = 1 + 2 varint bytes, shorter than the 128-byte bitmap -> 28 + 25 = 53 B;
    # - its answer: one LIF_BOXES_3D, 21-byte header + one 10-byte box record whose last byte (the score code) is
    #   non-zero, so MAVLink truncates nothing -> 31 + 25 = 56 B.
    req = next(m for m in sizes.message_sizes() if m.name == "LIF_UNCERTAINTY_REQUEST")
    request_b = sizes.frame_bytes(req.max_payload_b - req.fields[-1].size_b
                                  + len(codec.mask_to_runs(np.ones((32, 32), bool))))
    answer_b = sizes.frame_bytes(codec.HEADER_B + codec.BOX_RECORD_B)
    assert (request_b, answer_b) == (53, 56)
    assert late["wire_bytes"] == request_b + answer_b == 109
    assert late["paper_bytes"] == 32  # one box, no centre (Late fusion sends boxes only)


def test_total_loss_sends_nothing_useful_and_budget_bounds_the_bytes():
    lost = bc.run_lif_like(_setup(), "Late fusion", bc.Condition(loss=0.999))
    assert lost["mAP"] == pytest.approx(bc.no_fusion(_setup())["mAP"])
    tight = bc.run_lif_like(_setup(), "Late fusion", bc.Condition(budget_bytes=60))
    assert tight["wire_bytes"] <= 60


def test_latency_moves_only_moving_cars_back_along_their_velocity():
    key = ("scene_0001", 0, 0)
    vel = {("scene_0001", 0): (np.array([[10.0, 0.0], [50.0, 50.0]]), np.array([[12.0, 0.0], [0.0, 0.0]]))}
    r = bc._perturbed(_setup(vel), key, bc.Condition(latency_ms=400), np.random.default_rng(0))
    np.testing.assert_allclose(r.boxes_world[0, :2], [10.0 - 12.0 * 0.4, 0.0])
    parked = {("scene_0001", 0): (np.array([[10.0, 0.0]]), np.array([[0.0, 0.0]]))}
    r = bc._perturbed(_setup(parked), key, bc.Condition(latency_ms=400), np.random.default_rng(0))
    np.testing.assert_allclose(r.boxes_world[0, :2], [10.0, 0.0])


def test_pose_noise_moves_what_a_peer_sends_rigidly():
    key = ("scene_0001", 0, 1)
    r = bc._perturbed(_setup(), key, bc.Condition(pose_sigma=0.6), np.random.default_rng(3))
    assert not np.allclose(r.boxes_world[0, :2], [-20.0, 15.0])
    np.testing.assert_allclose(r.boxes_world[0, :2], r.centres_xy_world_m[0])  # box and centre move together


def test_bursty_condition_builds_a_gilbert_link():
    assert bc.Condition(loss=0.3, mean_burst=4.0).link().expected_loss == pytest.approx(0.3)
    assert bc.Condition(loss=0.3).link().loss == 0.3
