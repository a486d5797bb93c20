"""edge.exchange: the uncertainty request, the budgeted answer and its MAVLink messages (over real signed frames)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.exchange import (
    RANKING_FALLBACK,
    ExchangeConfig,
    Selection,
    answer_messages,
    budget_left,
    build_request,
    message_wire_bytes,
    request_mask,
    select_answer,
)
from edge.results import FrameResults
from lifcore.bev_grid import BevGrid
from lifcore.mavlink import codec
from lifcore.mavlink.bindings import new_mavlink
from lifcore.mavlink.sizes import frame_wire_bytes
from lifcore.raster import uncertainty

KEY = bytes(range(32))
GRID = BevGrid()
ORIGIN = np.array([1234.56, -567.89])
EMPTY_PACKET_B = frame_wire_bytes(0, 0)


def signed_link(sysid: int = 3) -> object:
    mav = new_mavlink(sysid, 191)
    mav.signing.secret_key, mav.signing.link_id, mav.signing.sign_outgoing = KEY, 0, True
    mav.signing.timestamp = 1
    return mav


def signed_bytes(msgs: list) -> int:
    """Bytes of the messages as signed MAVLink 2 frames (as lif.bench_methods.signed_wire_bytes counts)."""
    mav = signed_link()
    return sum(len(m.pack(mav)) for m in msgs)


def over_the_wire(msgs: list, sysid: int = 3) -> list:
    tx, rx = signed_link(sysid), codec.LifPacketDecoder()
    out = []
    for m in msgs:
        out += rx.feed(m.pack(tx))
    assert rx.counters.total_rejects == 0, rx.counters.as_dict()
    return out


def results(boxes_world: np.ndarray, box_scores: np.ndarray, centres: np.ndarray | None = None,
            centre_scores: np.ndarray | None = None) -> FrameResults:
    centres = np.zeros((0, 2)) if centres is None else np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    centre_scores = np.zeros(0) if centre_scores is None else np.asarray(centre_scores, dtype=np.float64)
    return FrameResults(np.asarray(boxes_world, dtype=np.float64).reshape(-1, 7),
                        np.asarray(box_scores, dtype=np.float64), centres, centre_scores,
                        np.zeros(len(centres), np.int64), np.zeros(GRID.shape, np.float32))


def box_at(xy_bev: tuple[float, float], score: float = 0.9) -> tuple[np.ndarray, float]:
    return np.array([ORIGIN[0] + xy_bev[0], ORIGIN[1] + xy_bev[1], 0.8, 4.5, 1.9, 1.6, 0.3]), score


def random_results(seed: int, n_boxes: int, n_centres: int, far: float = 0.0) -> FrameResults:
    """Boxes and centres around ORIGIN (a share ``far`` of them beyond the codec's range)."""
    rng = np.random.default_rng(seed)
    bxy = rng.uniform(-110, 110, (n_boxes, 2))
    cxy = rng.uniform(-130, 130, (n_centres, 2))
    bxy[rng.random(n_boxes) < far] += 200.0
    cxy[rng.random(n_centres) < far] -= 200.0
    boxes = np.column_stack([bxy + ORIGIN, rng.uniform(0.5, 1.5, n_boxes), rng.uniform(3.5, 5.0, n_boxes),
                             rng.uniform(1.6, 2.1, n_boxes), rng.uniform(1.3, 1.8, n_boxes),
                             rng.uniform(-np.pi, np.pi, n_boxes)])
    return results(boxes, rng.uniform(0.0, 1.0, n_boxes), cxy + ORIGIN, rng.uniform(0.0, 1.0, n_centres))


def request(mask: np.ndarray, origin: np.ndarray = ORIGIN, cell_m: float = 6.4, sysid: int = 2) -> object:
    return codec.UncertaintyRequest(sender_sysid=sysid, t_capture_us=10, frame_seq=1,
                                    origin_xy_world_m=(float(origin[0]), float(origin[1])), cell_m=cell_m,
                                    mask=np.asarray(mask, dtype=bool), threshold=0.5)


def all_requested(origin: np.ndarray = ORIGIN) -> object:
    return request(np.ones((32, 32), bool), origin)


# --- the request ---------------------------------------------------------------------------------------------------

def test_request_blob_clear_far_cells_set_over_the_wire() -> None:
    heat = np.zeros(GRID.shape, np.float32)
    heat[80:92, 40:52] = 0.9  # a confident blob covering 3 x 3 whole request cells
    cfg = ExchangeConfig()
    msg, u = build_request(heat, GRID, ORIGIN, 123_456_789, 42, cfg)
    np.testing.assert_array_equal(u, uncertainty(heat, cfg.phi))
    (req,) = over_the_wire([msg], sysid=5)
    assert isinstance(req, codec.UncertaintyRequest)
    assert req.sender_sysid == 5 and req.t_capture_us == 123_456_789 and req.frame_seq == 42
    assert req.cell_m == pytest.approx(GRID.cell_m * cfg.request_factor)
    assert req.mask.shape == (32, 32)
    assert req.threshold == pytest.approx(cfg.request_threshold, abs=1 / 255)
    # blob centre: BEV cell (86, 46) -> world xy; the cells around it are clear
    centre = GRID.cell_to_xy(np.array([86.0, 46.0])) + ORIGIN
    for d in ((0, 0), (5, 5), (-5, -5), (5, -5), (-5, 5)):
        assert not codec.request_cells_at(req, centre + np.array(d, float))
    # the blob's request cells (rows 20..22 along +y, cols 10..12 along +x) are the only clear ones
    expect = np.ones((32, 32), bool)
    expect[20:23, 10:13] = False
    np.testing.assert_array_equal(req.mask, expect)
    for far in ((-90.0, -90.0), (90.0, 90.0), (0.0, 0.0), (-20.0, 80.0)):
        assert codec.request_cells_at(req, ORIGIN + np.array(far))
    assert not codec.request_cells_at(req, ORIGIN + np.array([300.0, 0.0]))  # outside the request grid


@pytest.mark.parametrize("grid", [BevGrid(), BevGrid(-51.2, 102.4, -102.4, 25.6, 1.6), BevGrid(-64, 64, -64, 64, 0.5)])
def test_request_orientation_matches_bev_cells(grid: BevGrid) -> None:
    """request_cells_at(request, world xy of a BEV cell centre) is that cell's coarse bit: no flip anywhere."""
    rng = np.random.default_rng(0)
    heat = (rng.random(grid.shape) ** 4).astype(np.float32)  # mostly low (uncertain) with confident spots
    heat[: grid.height // 2, : grid.width // 4] = 0.95  # an asymmetric confident region: south-west
    cfg = ExchangeConfig()
    msg, u = build_request(heat, grid, ORIGIN, 1, 0, cfg)
    (req,) = over_the_wire([msg])
    f = cfg.request_factor
    h, w = grid.height // f, grid.width // f
    coarse = (u.reshape(h, f, w, f) > cfg.request_threshold).any(axis=(1, 3))
    expect = np.repeat(np.repeat(coarse, f, axis=0), f, axis=1)
    got = codec.request_cells_at(req, grid.cell_centers_xy() + ORIGIN)
    np.testing.assert_array_equal(got, expect)
    assert not expect[: grid.height // 2, : grid.width // 4].any()  # the region really is clear (orientation seen)


def test_request_mask_rejects_misaligned_grid_and_shape() -> None:
    with pytest.raises(ValueError):
        request_mask(np.zeros((10, 10)), GRID, 4, 0.5)
    odd = BevGrid(-100.8, 104.0, -102.4, 102.4, 1.6)  # x range not on 6.4 m request cells
    with pytest.raises(ValueError):
        request_mask(np.zeros(odd.shape), odd, 4, 0.5)


def test_message_wire_bytes_and_budget_left() -> None:
    msg, _ = build_request(np.zeros(GRID.shape, np.float32), GRID, ORIGIN, 1, 0, ExchangeConfig())
    assert message_wire_bytes([msg]) == signed_bytes([msg])
    assert message_wire_bytes([msg], signed=False) == signed_bytes([msg]) - 13
    assert budget_left(ExchangeConfig(budget_bytes=0), 100) is None
    assert budget_left(ExchangeConfig(budget_bytes=500), 120) == 380


# --- the answer ----------------------------------------------------------------------------------------------------

U_ZERO = np.zeros(GRID.shape, np.float32)  # own U = 0 everywhere: every own item counts fully certain


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n_boxes=st.integers(0, 60), n_centres=st.integers(0, 120),
       budget=st.integers(-10, 1500), ranking=st.sampled_from(["uncertainty", "objectness"]),
       with_request=st.booleans())
def test_budget_never_exceeded_and_wire_bytes_exact(seed: int, n_boxes: int, n_centres: int, budget: int,
                                                    ranking: str, with_request: bool) -> None:
    r = random_results(seed, n_boxes, n_centres, far=0.1)
    rng = np.random.default_rng(seed + 1)
    u = rng.random(GRID.shape).astype(np.float32)
    reqs = [request(rng.random((32, 32)) < 0.5)] if with_request else []
    cfg = ExchangeConfig(budget_bytes=10_000, ranking=ranking)
    sel = select_answer(r, u, GRID, ORIGIN, reqs, cfg, budget)
    assert sel.wire_bytes <= max(budget, 0)
    msgs = answer_messages(r, sel, ORIGIN, 99, 7)
    if budget < EMPTY_PACKET_B:
        assert sel.wire_bytes == 0 and sel.n_items == 0 and msgs == []
    else:
        assert sel.wire_bytes == frame_wire_bytes(len(sel.centre_indices), len(sel.box_indices))
        assert signed_bytes(msgs) == sel.wire_bytes
    assert all(r.box_scores[i] >= cfg.min_box_score for i in sel.box_indices)
    assert all(r.centre_scores[i] >= cfg.min_centre_score for i in sel.centre_indices)
    assert len(set(sel.box_indices)) == len(sel.box_indices)
    assert len(set(sel.centre_indices)) == len(sel.centre_indices)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n_boxes=st.integers(1, 40), n_centres=st.integers(1, 80),
       radius=st.floats(0.5, 6.0), ranking=st.sampled_from(["uncertainty", "objectness"]))
def test_centres_near_a_sent_box_are_not_sent(seed: int, n_boxes: int, n_centres: int, radius: float,
                                               ranking: str) -> None:
    """``centre_box_radius_m``: no centre within the radius of a box of the answer goes out; every centre the
    plain answer sends that is farther than the radius from all of its boxes still does; the boxes are the same."""
    r = random_results(seed, n_boxes, n_centres)
    rng = np.random.default_rng(seed)
    r.centres_xy_world_m[: n_centres // 2] = r.boxes_world[rng.integers(0, n_boxes, n_centres // 2), :2] \
        + rng.normal(0.0, 0.5, (n_centres // 2, 2))  # half of them on a box, as a car's centre and box are
    reqs = [request(rng.random((32, 32)) < 0.7)]
    plain = select_answer(r, U_ZERO, GRID, ORIGIN, reqs, ExchangeConfig(ranking=ranking, centre_box_radius_m=0.0),
                          None)
    cut = select_answer(r, U_ZERO, GRID, ORIGIN, reqs, ExchangeConfig(ranking=ranking, centre_box_radius_m=radius),
                        None)
    assert cut.box_indices == plain.box_indices
    boxes_xy = r.boxes_world[list(cut.box_indices), :2]

    def dist(i: int) -> float:
        return float(np.min(np.hypot(*(r.centres_xy_world_m[i] - boxes_xy).T))) if len(boxes_xy) else np.inf

    assert all(dist(i) > radius for i in cut.centre_indices)
    assert set(cut.centre_indices) == {i for i in plain.centre_indices if dist(i) > radius}
    assert cut.wire_bytes == frame_wire_bytes(len(cut.centre_indices), len(cut.box_indices))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n_boxes=st.integers(0, 50), n_centres=st.integers(0, 80),
       b1=st.integers(0, 1200), extra=st.integers(0, 800), ranking=st.sampled_from(["uncertainty", "objectness"]),
       radius=st.sampled_from([0.0, 2.0, 8.0]))
def test_higher_budget_never_sends_fewer(seed: int, n_boxes: int, n_centres: int, b1: int, extra: int,
                                         ranking: str, radius: float) -> None:
    r = random_results(seed, n_boxes, n_centres)
    rng = np.random.default_rng(seed)
    u = rng.random(GRID.shape).astype(np.float32)
    reqs = [request(rng.random((32, 32)) < 0.6), request(rng.random((32, 32)) < 0.3, ORIGIN + 50.0, sysid=4)]
    cfg = ExchangeConfig(budget_bytes=1, ranking=ranking, centre_box_radius_m=radius)
    lo = select_answer(r, u, GRID, ORIGIN, reqs, cfg, b1)
    hi = select_answer(r, u, GRID, ORIGIN, reqs, cfg, b1 + extra)
    assert hi.n_items >= lo.n_items and hi.wire_bytes >= lo.wire_bytes
    # the ranked order is fixed, so the smaller answer is a prefix of the larger one
    assert hi.box_indices[: len(lo.box_indices)] == lo.box_indices
    assert hi.centre_indices[: len(lo.centre_indices)] == lo.centre_indices


def test_unlimited_budget_sends_every_candidate() -> None:
    r = random_results(3, 40, 70)
    every = dict(ranking="objectness", centre_box_radius_m=0.0)  # every centre is a candidate
    for cfg, left in ((ExchangeConfig(budget_bytes=0, **every), 50), (ExchangeConfig(budget_bytes=300, **every), None)):
        sel = select_answer(r, U_ZERO, GRID, ORIGIN, [], cfg, left)
        assert set(sel.box_indices) == set(np.flatnonzero(r.box_scores >= 0.2).tolist())
        assert set(sel.centre_indices) == set(np.flatnonzero(r.centre_scores >= 0.2).tolist())
        assert sel.wire_bytes == frame_wire_bytes(len(sel.centre_indices), len(sel.box_indices))


def test_requested_cells_win_over_unrequested() -> None:
    mask = np.zeros((32, 32), bool)
    mask[16:20, 16:20] = True  # requester unsure about BEV x, y in [0, 25.6) m around its origin
    rows = [box_at((5.0 + 3 * i, 5.0), 0.5) for i in range(4)]  # requested, low scores
    rows += [box_at((-60.0 + 5 * i, 40.0), 0.95) for i in range(6)]  # not requested, high scores
    r = results(np.stack([b for b, _ in rows]), np.array([s for _, s in rows]))
    cfg = ExchangeConfig(budget_bytes=1)
    sel = select_answer(r, U_ZERO, GRID, ORIGIN, [request(mask)], cfg, 10_000)
    assert sel.ranking == "uncertainty" and sel.requests_used == 1
    assert set(sel.box_indices) == {0, 1, 2, 3}  # nobody asked for the others: value 0, not sent
    tight = select_answer(r, U_ZERO, GRID, ORIGIN, [request(mask)], cfg, frame_wire_bytes(0, 2))
    assert len(tight.box_indices) == 2 and set(tight.box_indices) <= {0, 1, 2, 3}
    obj = select_answer(r, U_ZERO, GRID, ORIGIN, [request(mask)], ExchangeConfig(budget_bytes=1,
                        ranking="objectness"), frame_wire_bytes(0, 2))
    assert set(obj.box_indices) <= {4, 5, 6, 7, 8, 9}  # the baseline takes the high scores instead


def test_uncertainty_ranks_by_own_certainty_and_any_request() -> None:
    # three requested boxes; own U lowest (most certain) at the third -> it goes first
    rows = [box_at((-40.0, -40.0)), box_at((10.0, 10.0)), box_at((60.0, 60.0))]
    r = results(np.stack([b for b, _ in rows]), np.array([s for _, s in rows]))
    u = np.full(GRID.shape, 0.6, np.float32)
    for (b, _), val in zip(rows, (0.5, 0.3, 0.1), strict=True):
        (rc,), _ = GRID.xy_to_cell(b[None, :2] - ORIGIN)
        u[rc[0], rc[1]] = val
    left = np.zeros((32, 32), bool)
    left[:, :16] = True  # x < 0: box 0
    right = np.zeros((32, 32), bool)
    right[:, 16:] = True  # x >= 0: boxes 1, 2
    sel = select_answer(r, u, GRID, ORIGIN, [request(left, sysid=2), request(right, sysid=4)],
                        ExchangeConfig(), None)
    assert sel.box_indices == (2, 1, 0) and sel.requests_used == 2


def test_objectness_picks_top_scores() -> None:
    rng = np.random.default_rng(5)
    r = random_results(5, 30, 0)
    scores = rng.permutation(np.linspace(0.25, 0.99, 30))
    r = results(r.boxes_world, scores)
    cfg = ExchangeConfig(budget_bytes=1, ranking="objectness")
    for k in (1, 5, 23, 24, 30):
        sel = select_answer(r, U_ZERO, GRID, ORIGIN, [all_requested()], cfg, frame_wire_bytes(0, k))
        assert sel.ranking == "objectness" and sel.requests_used == 0
        assert sel.box_indices == tuple(np.argsort(-scores)[:k].tolist())


def test_ties_boxes_first() -> None:
    b, _ = box_at((1.0, 1.0), 0.7)
    r = results(b[None], np.array([0.7]), centres=ORIGIN[None] + 3.0, centre_scores=np.array([0.7]))
    cfg = ExchangeConfig(budget_bytes=1, ranking="objectness")
    sel = select_answer(r, U_ZERO, GRID, ORIGIN, [], cfg, frame_wire_bytes(0, 1))
    assert sel.box_indices == (0,) and sel.centre_indices == ()


def test_fallback_to_objectness_without_requests() -> None:
    r = random_results(11, 20, 30)
    u = np.random.default_rng(11).random(GRID.shape).astype(np.float32)
    budget = frame_wire_bytes(10, 6)
    fb = select_answer(r, u, GRID, ORIGIN, [], ExchangeConfig(budget_bytes=1), budget)
    obj = select_answer(r, u, GRID, ORIGIN, [], ExchangeConfig(budget_bytes=1, ranking="objectness"), budget)
    assert fb.ranking == RANKING_FALLBACK and fb.requests_used == 0
    assert (fb.box_indices, fb.centre_indices, fb.wire_bytes) == (obj.box_indices, obj.centre_indices, obj.wire_bytes)
    assert fb.n_items > 0


def test_items_beyond_codec_range_are_skipped() -> None:
    rows = [box_at((10.0, 10.0)), box_at((170.0, 0.0)), box_at((0.0, -163.9)), box_at((163.7, -163.7))]
    boxes = np.stack([b for b, _ in rows])
    boxes = np.vstack([boxes, boxes[0] + [0, 0, 12.0, 0, 0, 0, 0], boxes[0] * np.nan])  # z out of range; NaN
    centres = ORIGIN + np.array([[0.0, 0.0], [-200.0, 5.0], [5.0, 1e9], [np.inf, 0.0]])
    r = results(boxes, np.full(len(boxes), 0.9), centres, np.full(4, 0.9))
    wide = request(np.ones((64, 64), bool))  # a requester whose grid reaches beyond 163.84 m
    for cfg, reqs in ((ExchangeConfig(ranking="objectness"), []), (ExchangeConfig(), [wide])):
        sel = select_answer(r, U_ZERO, GRID, ORIGIN, reqs, cfg, None)
        assert set(sel.box_indices) == {0, 3} and sel.centre_indices == (0,)
        assert sel.skipped_out_of_range == 7
        msgs = answer_messages(r, sel, ORIGIN, 5, 6)
        got = over_the_wire(msgs)
        boxes_rx = np.concatenate([p.boxes_world for p in got if isinstance(p, codec.BoxesPart)])
        np.testing.assert_allclose(boxes_rx[:, :2], boxes[list(sel.box_indices), :2], atol=0.011)


def test_budget_below_empty_packet_sends_nothing_and_empty_answer_sends_one_packet() -> None:
    r = random_results(2, 10, 10)
    cfg = ExchangeConfig(budget_bytes=1)
    none = select_answer(r, U_ZERO, GRID, ORIGIN, [all_requested()], cfg, EMPTY_PACKET_B - 1)
    assert none == Selection((), (), 0, "uncertainty", 1, 0)
    assert answer_messages(r, none, ORIGIN, 1, 1) == []
    empty = select_answer(r, U_ZERO, GRID, ORIGIN, [all_requested()], cfg, frame_wire_bytes(1, 0) - 1)
    assert empty.n_items == 0 and empty.wire_bytes == EMPTY_PACKET_B
    msgs = answer_messages(r, empty, ORIGIN, 1, 1)
    assert len(msgs) == 1 and signed_bytes(msgs) == EMPTY_PACKET_B
    (part,) = over_the_wire(msgs)
    assert isinstance(part, codec.BoxesPart) and len(part.scores) == 0 and not part.fused
    # nobody asked for anything: still one empty packet (peers learn the frame ran)
    nobody = select_answer(r, U_ZERO, GRID, ORIGIN, [request(np.zeros((32, 32), bool))], cfg, 1000)
    assert nobody.n_items == 0 and nobody.wire_bytes == EMPTY_PACKET_B


def test_answer_round_trip_positions_and_order() -> None:
    r = random_results(8, 40, 60)
    sel = select_answer(r, U_ZERO, GRID, ORIGIN, [all_requested()], ExchangeConfig(budget_bytes=1),
                        frame_wire_bytes(30, 25))
    msgs = answer_messages(r, sel, ORIGIN, 777, 9)
    got = over_the_wire(msgs, sysid=9)
    assert all(p.header.t_capture_us == 777 and p.header.frame_seq == 9 for p in got)
    bparts = [p for p in got if isinstance(p, codec.BoxesPart)]
    cparts = [p for p in got if isinstance(p, codec.CentersPart)]
    b = np.concatenate([p.boxes_world for p in bparts]) if bparts else np.zeros((0, 7))
    c = np.concatenate([p.centres_xy_world_m for p in cparts]) if cparts else np.zeros((0, 2))
    np.testing.assert_allclose(b[:, :3], r.boxes_world[list(sel.box_indices), :3], atol=0.011)
    np.testing.assert_allclose(c, r.centres_xy_world_m[list(sel.centre_indices)], atol=0.011)


def test_out_of_grid_items_use_their_own_score() -> None:
    # a centre 120 m east: outside the own 102.4 m grid, inside codec range; its certainty is |s - phi|
    r = results(np.zeros((0, 7)), np.zeros(0), ORIGIN[None] + [[120.0, 0.0], [10.0, 0.0]], np.array([0.9, 0.9]))
    u = np.full(GRID.shape, 0.9, np.float32)  # own map: 1 - U = 0.1 inside the grid
    sel = select_answer(r, u, GRID, ORIGIN, [request(np.ones((64, 64), bool))], ExchangeConfig(), None)
    assert sel.centre_indices == (0, 1)  # 0.75 > 0.1


def test_bad_config_and_inputs_raise() -> None:
    r = random_results(1, 3, 3)
    with pytest.raises(ValueError):
        select_answer(r, U_ZERO, GRID, ORIGIN, [], ExchangeConfig(ranking="bogus"), None)
    with pytest.raises(ValueError):
        select_answer(r, np.zeros((4, 4)), GRID, ORIGIN, [], ExchangeConfig(), None)
