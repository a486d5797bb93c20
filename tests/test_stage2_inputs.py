"""Stage 2 trains on what each UAV's node receives in a lockstep run of the nodes (export.replay.received_pass):
the peers' selections after the codec, never the ego's own results, with the augmentation applied by the
links and by what a peer shares."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the [train] extra")

from edge.exchange import ExchangeConfig
from export.cache import CacheEntry
from export.config import FusionAugment
from export.replay import received_pass
from tests.test_edge_exchange import ORIGIN, random_results
from tests.test_lockstep import META

EGO = ("scene_0001", 1, 0)


def _cache(n_uavs: int = 3, frames: int = 2) -> dict:
    cache = {}
    for f in range(frames):
        for u in range(n_uavs):
            key = ("scene_0001", f, u)
            cache[key] = CacheEntry(key, ORIGIN + [40.0 * u, 0.0], np.zeros((1, 1, 1), np.float16),
                                    random_results(10 * f + u, 30, 20), {}, np.zeros((0, 7)))
    return cache


def _matches(got: np.ndarray, sent: np.ndarray, atol: float) -> np.ndarray:
    """For each received row, whether some sent row equals it within ``atol`` (quantisation)."""
    return np.any(np.all(np.abs(got[:, None, :] - sent[None, :, :]) <= atol, axis=-1), axis=1)


def test_the_ego_receives_its_peers_selections_after_the_codec_and_never_its_own():
    cache = _cache()
    peers = received_pass(cache, META)[EGO]
    assert peers.peers == (2, 3) and len(peers.box_scores) > 0 and len(peers.centre_confidences) > 0
    sent = np.concatenate([cache[("scene_0001", 1, u)].results.boxes_world for u in (1, 2)])
    own = cache[EGO].results.boxes_world
    assert _matches(peers.boxes_world[:, :2], sent[:, :2], 0.011).all()  # 2 cm positions
    assert not _matches(peers.boxes_world[:, :2], own[:, :2], 1e-6).any()
    assert not _matches(peers.boxes_world[:, :2], sent[:, :2], 1e-9).all()  # really quantised, not passed through
    assert np.all(peers.box_scores >= ExchangeConfig().min_box_score - 1 / 255)


def test_a_budget_cuts_what_arrives():
    cache = _cache()
    free = received_pass(cache, META)[EGO]
    tight = received_pass(cache, META, ExchangeConfig(budget_bytes=400))[EGO]
    assert 0 < len(tight.box_scores) + len(tight.centre_confidences) < len(free.box_scores) + len(
        free.centre_confidences)


def test_dropout_on_every_packet_leaves_the_ego_alone():
    peers = received_pass(_cache(), META, aug=FusionAugment(peer_dropout=1.0, pose_noise_m=0.0, pose_noise_deg=0.0,
                                                            latency_prob=0.0))[EGO]
    assert peers.empty and peers.peers == ()


def test_latency_sends_the_previous_keyframes_view_and_pose_noise_moves_it():
    cache = _cache()
    old = FusionAugment(peer_dropout=0.0, pose_noise_m=0.0, pose_noise_deg=0.0, latency_prob=1.0)
    peers = received_pass(cache, META, aug=old)[EGO]
    previous = np.concatenate([cache[("scene_0001", 0, u)].results.boxes_world for u in (1, 2)])
    assert len(peers.box_scores) > 0 and _matches(peers.boxes_world[:, :2], previous[:, :2], 0.011).all()
    noisy = FusionAugment(peer_dropout=0.0, pose_noise_m=1.0, pose_noise_deg=1.0, latency_prob=0.0)
    moved = received_pass(cache, META, aug=noisy, seed=3)[EGO]
    now = np.concatenate([cache[("scene_0001", 1, u)].results.boxes_world for u in (1, 2)])
    assert not _matches(moved.boxes_world[:, :2], now[:, :2], 0.011).all()


def test_a_pass_is_reproducible_from_its_seed():
    aug = FusionAugment(peer_dropout=0.5)
    a = received_pass(_cache(), META, aug=aug, seed=1)[EGO]
    b = received_pass(_cache(), META, aug=aug, seed=1)[EGO]
    np.testing.assert_array_equal(a.boxes_world, b.boxes_world)


def test_the_fused_heads_targets_are_the_cars_some_uav_shows_and_the_rest_are_ignored():
    from export.augment import stage1_targets
    from export.cache import fused_targets, seen_by_any
    from lifcore.bev_grid import BevGrid

    grid = BevGrid()
    gt = np.array([[10.0, 0.0, 0.8, 4.5, 1.9, 1.5, 0.0], [30.0, 20.0, 0.8, 4.5, 1.9, 1.5, 0.0],
                   [-40.0, -8.0, 0.8, 4.5, 1.9, 1.5, 0.0]])
    origin = np.array([5.0, 5.0])
    base = {"gt_boxes_world": gt, "origin_xy": origin, **stage1_targets(gt[:, :] - [*origin, 0, 0, 0, 0, 0], grid, 8)}
    n, d, w = 5, 2, grid.width
    base |= {"sample_grid": np.zeros((n, d * grid.height, w, 2), np.float32),
             "sample_valid": np.zeros((n, d, grid.height, w), bool)}
    exs = [dict(base, key=np.array([3, 1, u]), gt_seen=np.array(seen)) for u, seen in
           enumerate([[True, False, False], [False, True, False]])]  # car 2: no UAV shows it
    seen = seen_by_any(exs)
    assert seen[(3, 1)].tolist() == [True, True, False]
    t = fused_targets(exs[0], seen[(3, 1)], grid)
    assert t["bev_mask"].sum() == 2 and t["heatmap"].max() == 1.0
    rc, _ = grid.xy_to_cell(gt[:, :2] - origin)
    assert t["heatmap"][0, rc[2, 0], rc[2, 1]] == 0.0 and t["heat_ignore"][0, rc[2, 0], rc[2, 1]] == 1.0
    assert t["heatmap"][0, rc[1, 0], rc[1, 1]] == 1.0  # seen by the other UAV only: a positive for this ego
    every = fused_targets(exs[0], None, grid)  # the switch off: every car in range, nothing ignored
    assert every["bev_mask"].sum() == 3 and "heat_ignore" not in every


def test_early_fusions_targets_follow_the_same_rule_under_a_symmetry():
    from export.augment import stage1_targets, transform_boxes_bev
    from export.baselines import early_targets
    from lifcore.bev_grid import BevGrid

    grid = BevGrid()
    gt = np.array([[10.0, 0.0, 0.8, 4.5, 1.9, 1.5, 0.3], [-40.0, -8.0, 0.8, 4.5, 1.9, 1.5, 0.0],
                   [400.0, 0.0, 0.8, 4.5, 1.9, 1.5, 0.0]])  # the third is out of range
    ex = {"gt_boxes_world": gt, "origin_xy": np.array([5.0, 5.0]), "bev_mask": np.zeros(8, np.float32)}
    sym = (True, False, True)
    t = early_targets(ex, np.array([True, False, True]), grid, sym)
    local = gt - [5.0, 5.0, 0, 0, 0, 0, 0]
    want = stage1_targets(transform_boxes_bev(local[:1], *sym), grid, 8)
    for k in want:
        np.testing.assert_array_equal(t[k], want[k])
    rc, _ = grid.xy_to_cell(transform_boxes_bev(local[1:2], *sym)[:, :2])
    r, c = rc[0]
    assert t["heat_ignore"][0, r, c] == 1.0 and t["heatmap"][0, r, c] == 0.0
    every = early_targets(ex, None, grid, sym)
    assert every["bev_mask"].sum() == 2 and "heat_ignore" not in every
