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
