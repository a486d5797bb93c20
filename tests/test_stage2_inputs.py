"""Stage 2 and the methods table receive what the node's exchange delivers: selected, encoded, decoded."""

from __future__ import annotations

import numpy as np
import pytest

from edge.exchange import ExchangeConfig, decoded_answer, decoded_request
from lifcore.bev_grid import BevGrid
from lifcore.mavlink import codec
from tests.test_edge_exchange import ORIGIN, random_results

GRID = BevGrid()


def test_decoded_answer_is_the_selection_after_the_codec():
    res = random_results(3, 60, 40)
    heat = np.zeros(GRID.shape, np.float32)  # the ego is unsure everywhere: it asks for every cell
    req, req_bytes = decoded_request(heat, GRID, ORIGIN + [30.0, -20.0], ExchangeConfig())
    assert isinstance(req, codec.UncertaintyRequest) and req_bytes > 0
    b, s, c, _w, sel = decoded_answer(res, ORIGIN, [req], GRID, ExchangeConfig())
    bi, ci = list(sel.box_indices), list(sel.centre_indices)
    assert len(b) == len(bi) > 0 and len(c) == len(ci) > 0
    assert sel.ranking == "uncertainty" and sel.requests_used == 1
    # what arrives is what was selected, quantised by the codec (2 cm positions, 1/255 scores)
    np.testing.assert_allclose(b[:, :2], res.boxes_world[bi, :2], atol=0.011)
    np.testing.assert_allclose(s, res.box_scores[bi], atol=1 / 255)
    np.testing.assert_allclose(c, res.centres_xy_world[ci], atol=0.011)
    assert not np.array_equal(b[:, :2], res.boxes_world[bi, :2])  # really quantised, not passed through
    assert np.all(res.box_scores[bi] >= ExchangeConfig().min_box_score)


def test_a_budget_cuts_the_answer_to_what_fits_after_the_request():
    res = random_results(4, 80, 0)
    req, req_bytes = decoded_request(np.zeros(GRID.shape, np.float32), GRID, ORIGIN, ExchangeConfig())
    cfg = ExchangeConfig(budget_bytes=req_bytes + 200)
    _, _, _, _, sel = decoded_answer(res, ORIGIN, [req], GRID, cfg, request_bytes=req_bytes)
    assert 0 < sel.wire_bytes <= 200 and len(sel.box_indices) < (res.box_scores >= 0.2).sum()


def _cache(n_uavs=3, frames=2):
    from export.stage2 import CacheEntry

    cache = {}
    for f in range(frames):
        for u in range(n_uavs):
            origin = ORIGIN + [40.0 * u, 0.0]
            r = random_results(10 * f + u, 30, 20)
            cache[("scene_0001", f, u)] = CacheEntry(("scene_0001", f, u), origin, np.zeros((1, 1, 1), np.float16),
                                                     r, {}, np.zeros((0, 7)))
    return cache


def test_stage2_inputs_come_from_every_peer_but_never_the_ego():
    pytest.importorskip("torch", reason="needs the [train] extra")
    from export.config import FusionAugment
    from export.stage2 import received

    cache = _cache()
    rng = np.random.default_rng(0)
    b, _s, _c, _w, sels = received(cache, ("scene_0001", 1, 0), 3, GRID, None, rng)
    assert len(sels) == 2 and len(b) == sum(len(q.box_indices) for q in sels) > 0
    ego = cache[("scene_0001", 1, 0)].results.boxes_world
    assert not np.any(np.all(np.abs(b[:, None, :2] - ego[None, :, :2]) < 1e-6, axis=-1))  # no own box
    # every peer dropped out: nothing arrives
    none = received(cache, ("scene_0001", 1, 0), 3, GRID, FusionAugment(peer_dropout=1.0), rng)
    assert len(none[0]) == 0 and none[4] == []
