"""Ground-station aggregation: merging the UAVs' views in the world frame and tracking objects over frames."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.aggregate import AggObject, AggregatedFrame, Aggregator, Tracker, UavFrame, merge_views
from lifcore.mavlink import codec
from lifcore.mavlink.bindings import new_mavlink

T0_US = 1_700_000_000_000_000  # a Unix time in µs
FRAME_US = 500_000  # 0.5 s between frames


def car(x: float, y: float, yaw: float = 0.0) -> list[float]:
    """A car box in the world frame: centre (x, y, 0.75 m), 4.5 x 1.9 x 1.5 m."""
    return [x, y, 0.75, 4.5, 1.9, 1.5, yaw]


def frame(sysid: int, boxes: list[list[float]], scores: list[float], t_us: int = T0_US) -> UavFrame:
    return UavFrame(sysid, t_us, (0.0, 0.0), np.array(boxes, dtype=np.float64).reshape(-1, 7), np.array(scores))


def det(x: float, y: float, score: float = 0.9, seen_by: tuple[int, ...] = (1,)) -> tuple:
    """One merged detection as the tracker takes it."""
    return (np.array(car(x, y)), score, seen_by)


# --- merging --------------------------------------------------------------------------------------------------

def test_duplicates_from_three_uavs_merge_into_one_score_weighted_object():
    xs, scores = [10.0, 10.5, 11.0], [0.9, 0.6, 0.5]
    frames = [frame(sid, [car(x, 20.0 + 0.1 * k, 0.05 * k)], [s]) for k, (sid, x, s) in
              enumerate(zip((3, 1, 2), xs, scores, strict=True))]
    out = Aggregator().aggregate(T0_US, frames)
    assert isinstance(out, AggregatedFrame)
    assert out.uavs == (1, 2, 3) and out.n_input_boxes == 3 and len(out.objects) == 1
    obj = out.objects[0]
    w = np.array(scores) / sum(scores)
    assert obj.seen_by == (1, 2, 3) and obj.track_id == 1 and obj.score == 0.9
    assert obj.box_world[0] == pytest.approx(float(w @ xs))
    assert obj.box_world[1] == pytest.approx(float(w @ [20.0, 20.1, 20.2]))
    assert obj.age_frames == 1 and obj.hits == 1 and obj.velocity_xy_m_s.tolist() == [0.0, 0.0]


def test_two_cars_six_metres_apart_stay_two():
    frames = [frame(1, [car(0, 0), car(6, 0)], [0.8, 0.7]), frame(2, [car(0.3, 0), car(6.2, 0.1)], [0.6, 0.9])]
    merged = merge_views(frames)
    assert len(merged) == 2
    assert all(seen == (1, 2) for _, _, seen in merged)
    xs = sorted(b[0] for b, _, _ in merged)
    assert xs[0] == pytest.approx((0.8 * 0 + 0.6 * 0.3) / 1.4) and xs[1] == pytest.approx((0.7 * 6 + 0.9 * 6.2) / 1.6)


def test_min_score_drops_boxes_and_their_uav_from_seen_by():
    frames = [frame(1, [car(0, 0)], [0.8]), frame(2, [car(0.5, 0)], [0.2]), frame(3, [], [])]
    merged = merge_views(frames, min_score=0.3)
    assert len(merged) == 1 and merged[0][2] == (1,) and merged[0][0][0] == 0.0
    out = Aggregator().aggregate(T0_US, frames)
    assert out.uavs == (1, 2, 3) and out.n_input_boxes == 2  # counted before the cut
    assert merge_views([]) == [] and merge_views([frame(2, [car(0, 0)], [0.1])], min_score=0.3) == []


def test_every_score_is_kept_by_default_for_scoring():
    """The protocol ranks by score: a 0.1 box is a (low) detection, not nothing; the 0.3 cut is the live page's."""
    frames = [frame(1, [car(0, 0), car(20, 0)], [0.8, 0.1])]
    out = Aggregator().aggregate(T0_US, frames)
    assert sorted(o.score for o in out.objects) == [0.1, 0.8]
    assert [s for _, s, _ in merge_views(frames)] == [0.8, 0.1]


def test_merged_centre_stays_within_twice_the_radius_of_each_member():
    """The score-weighted centre is a convex combination of members within radius of the seed: a member can end
    up to 2 x radius from it (never further). This pins the bound the property test below relies on."""
    frames = [frame(1, [car(0, 0)], [0.9]), frame(2, [car(2, 0)], [0.35]), frame(3, [car(-2, 0)], [0.8])]
    (box, score, seen), = merge_views(frames, radius_m=2.0)
    assert seen == (1, 2, 3) and score == 0.9
    assert 2.0 < abs(2.0 - box[0]) <= 4.0


@st.composite
def view_sets(draw: st.DrawFn) -> list[UavFrame]:
    n_uav = draw(st.integers(0, 5))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    frames = []
    for sid in range(1, n_uav + 1):
        n = int(rng.integers(0, 12))
        boxes = np.column_stack([rng.uniform(-20, 20, (n, 2)), np.full(n, 0.75), rng.uniform(0.5, 5, (n, 3)),
                                 rng.uniform(-np.pi, np.pi, n)])
        frames.append(UavFrame(sid, T0_US, (0.0, 0.0), boxes, rng.uniform(0, 1, n)))
    return frames


@settings(max_examples=60, deadline=None)
@given(view_sets(), st.floats(0.5, 5.0), st.floats(0.0, 0.9))
def test_merging_never_adds_boxes_and_covers_every_kept_input(frames, radius_m, min_score):
    merged = merge_views(frames, radius_m=radius_m, min_score=min_score)
    n_in = sum(len(f.scores) for f in frames)
    kept = [(f.sysid, b) for f in frames for b, s in zip(f.boxes_world, f.scores, strict=True) if s >= min_score]
    assert len(merged) <= len(kept) <= n_in
    out_xy = np.array([b[:2] for b, _, _ in merged]).reshape(-1, 2)
    for sysid, b in kept:
        d = np.hypot(*(out_xy - b[:2]).T)
        # the box's own cluster centre is within 2 x radius (see the test above), and it saw the object
        near = np.flatnonzero(d <= 2 * radius_m + 1e-9)
        assert any(sysid in merged[k][2] for k in near)
    for _, s, seen in merged:
        assert 0 <= s <= 1 and list(seen) == sorted(set(seen)) and seen


# --- tracking -------------------------------------------------------------------------------------------------

def test_car_at_ten_metres_per_second_keeps_one_id_and_its_velocity_converges():
    rng = np.random.default_rng(0)
    agg = Aggregator()
    ids, v = set(), None
    for k in range(5):
        t = T0_US + k * FRAME_US
        x = -20.0 + 10.0 * k * 0.5
        views = [frame(sid, [car(x + rng.normal(0, 0.1), 5 + rng.normal(0, 0.1))], [0.8], t) for sid in (1, 2)]
        out = agg.aggregate(t, views)
        assert len(out.objects) == 1
        obj = out.objects[0]
        ids.add(obj.track_id)
        v = obj.velocity_xy_m_s
        assert obj.hits == k + 1 and obj.age_frames == k + 1 and obj.seen_by == (1, 2)
    assert ids == {1}
    assert v[0] == pytest.approx(10.0, abs=0.6) and abs(v[1]) < 0.6


def test_exponential_velocity_filter_alpha_half():
    tr = Tracker()
    tr.update(T0_US, [det(0, 0)])
    (o,) = tr.update(T0_US + FRAME_US, [det(5, 0)])  # first velocity: the measurement itself
    assert o.velocity_xy_m_s.tolist() == pytest.approx([10.0, 0.0])
    (o,) = tr.update(T0_US + 2 * FRAME_US, [det(11, 0)])  # measured 12 m/s -> 0.5 * 12 + 0.5 * 10
    assert o.velocity_xy_m_s.tolist() == pytest.approx([11.0, 0.0])


@pytest.mark.parametrize(("missed", "same_id"), [(2, True), (3, False)])
def test_a_track_missed_more_than_max_misses_ends_and_a_new_id_starts(missed, same_id):
    tr = Tracker(max_misses=2)
    t = T0_US
    for _ in range(2):
        (o,) = tr.update(t, [det(0, 0)])
        t += FRAME_US
    assert o.track_id == 1
    for _ in range(missed):
        assert tr.update(t, []) == []
        t += FRAME_US
    assert tr.n_live == (1 if same_id else 0)
    (o,) = tr.update(t, [det(0.2, 0)])
    assert o.track_id == (1 if same_id else 2)
    assert o.hits == (3 if same_id else 1)


def test_ids_are_never_reused():
    tr = Tracker(max_misses=0)
    seen = []
    for k in range(6):
        out = tr.update(T0_US + k * FRAME_US, [det(100.0 * k, 0)])  # each far from the last: a new track
        seen.append(out[0].track_id)
    assert seen == [1, 2, 3, 4, 5, 6]


def test_a_crossing_keeps_ids_thanks_to_motion_prediction():
    """A drives along +x on y = 0, B along +y on x = 0, both at 10 m/s, B through the crossing 0.1 s after A.
    Frames every 0.1 s: when B reaches the crossing point, A's last position is exactly where B now is, so
    nearest-neighbour association without prediction would swap them."""
    tr = Tracker()
    ids_a, ids_b = set(), set()
    for k in range(21):
        s = k * 0.1
        a, b = (-10.0 + 10 * s, 0.0), (0.0, -11.0 + 10 * s)
        out = tr.update(T0_US + k * 100_000, [det(*b, 0.8, (2,)), det(*a, 0.9, (1,))])
        assert len(out) == 2
        for o in out:
            (ids_a if o.seen_by == (1,) else ids_b).add(o.track_id)
            want = a if o.seen_by == (1,) else b
            assert o.box_world[:2].tolist() == pytest.approx(list(want))
    assert len(ids_a) == 1 and len(ids_b) == 1 and ids_a != ids_b


def test_the_gate_refuses_a_jump():
    tr = Tracker(gate_m=3.0)
    t = T0_US
    for k in range(3):
        tr.update(t + k * FRAME_US, [det(0, 0)])
    # 0.5 s later a stationary track may move 3 m + 2 m/s x 0.5 s = 4 m
    (o,) = tr.update(t + 3 * FRAME_US, [det(3.9, 0)])
    assert o.track_id == 1
    # the filtered velocity is now 0.5 x 7.8 m/s: predicted 3.9 + 1.95 = 5.85 m, the detection is 7.55 m off
    out = tr.update(t + 4 * FRAME_US, [det(13.4, 0)])
    assert [o.track_id for o in out] == [2]


def test_min_hits_hides_unconfirmed_tracks():
    tr = Tracker(min_hits=2)
    assert tr.update(T0_US, [det(0, 0)]) == []
    (o,) = tr.update(T0_US + FRAME_US, [det(0.1, 0)])
    assert o.track_id == 1 and o.hits == 2


def test_out_of_order_update_raises_and_changes_nothing():
    tr = Tracker()
    tr.update(T0_US + FRAME_US, [det(0, 0)])
    before = json.dumps(tr.state())
    with pytest.raises(ValueError, match="out-of-order"):
        tr.update(T0_US, [det(0, 0)])
    assert json.dumps(tr.state()) == before
    agg = Aggregator(tracker=tr)
    with pytest.raises(ValueError, match="out-of-order"):
        agg.aggregate(T0_US, [frame(1, [car(0, 0)], [0.9], T0_US)])
    assert json.dumps(tr.state()) == before
    assert len(tr.update(T0_US + FRAME_US, [det(0, 0)])) == 1  # the same instant again is accepted


def test_a_long_gap_ends_tracks():
    tr = Tracker(max_gap_s=5.0)
    tr.update(T0_US, [det(0, 0)])
    (o,) = tr.update(T0_US + 6_000_000, [det(0, 0)])
    assert o.track_id == 2


def test_state_round_trip_through_json_gives_the_same_next_update():
    rng = np.random.default_rng(3)
    tr = Tracker(gate_m=2.5, max_misses=1, min_hits=1)
    for k in range(6):
        dets = [det(10.0 * k * 0.5 + rng.normal(0, 0.2), 0.0), det(40.0, -8.0 * k * 0.5 + rng.normal(0, 0.2))]
        tr.update(T0_US + k * FRAME_US, dets[: 1 + (k % 3 != 1)])
    restored = Tracker.from_state(json.loads(json.dumps(tr.state())))
    assert restored.state() == tr.state()
    nxt = [det(30.2, 0.1), det(40.0, -24.1), det(-50, -50)]
    a = [o.to_dict() for o in tr.update(T0_US + 6 * FRAME_US, nxt)]
    b = [o.to_dict() for o in restored.update(T0_US + 6 * FRAME_US, nxt)]
    assert a == b and len(a) == 3 and max(o["track_id"] for o in a) == tr.state()["next_id"] - 1


def test_a_state_taken_for_later_is_the_state_of_when_it_was_taken():
    tr = Tracker(gate_m=2.5)
    tr.update(T0_US, [det(0.0, 0.0), det(20.0, 0.0)])
    now = tr.state()
    later = tr.state_later()
    tr.update(T0_US + FRAME_US, [det(0.5, 0.0), det(60.0, 0.0)])  # one moves, one is born, one is missed
    assert later() == now and later() != tr.state()


def test_from_state_rejects_bad_dicts():
    good = Tracker().state()
    with pytest.raises(ValueError, match="version"):
        Tracker.from_state({**good, "version": 99})
    with pytest.raises(ValueError, match="malformed"):
        Tracker.from_state({k: v for k, v in good.items() if k != "params"})
    tr = Tracker()
    tr.update(T0_US, [det(0, 0)])
    st_ = tr.state()
    with pytest.raises(ValueError, match="next_id"):
        Tracker.from_state({**st_, "next_id": 1})
    cols = st_["tracks"]
    bad_box = np.array([[0, 0, 0, -1, 1, 1, 0]], dtype="<f8")
    with pytest.raises(ValueError, match="positive"):
        Tracker.from_state({**st_, "tracks": {**cols, "box_world": base64.b64encode(bad_box.tobytes()).decode()}})
    with pytest.raises(ValueError, match="not base64"):
        Tracker.from_state({**st_, "tracks": {**cols, "score": "*not base64*"}})
    with pytest.raises(ValueError, match="holds 8 bytes, 2 tracks need 16"):
        Tracker.from_state({**st_, "tracks": {**cols, "n": 2}})
    with pytest.raises(ValueError, match="seen_by"):
        Tracker.from_state({**st_, "tracks": {**cols, "seen_by": [[300]]}})
    with pytest.raises(ValueError, match="counters"):
        zero = base64.b64encode(np.zeros(1, dtype="<i8").tobytes()).decode()
        Tracker.from_state({**st_, "tracks": {**cols, "hits": zero}})
    v1 = {**st_, "version": 1, "tracks": [_v1_track(tr, 0)]}
    Tracker.from_state(v1)
    with pytest.raises(ValueError, match="positive"):  # a stored version-1 state is checked as it was
        Tracker.from_state({**v1, "tracks": [{**v1["tracks"][0], "box_world": [0, 0, 0, -1, 1, 1, 0]}]})
    with pytest.raises(ValueError):
        Tracker.from_state("not a dict")  # type: ignore[arg-type]


def _v1_track(tr: Tracker, k: int) -> dict:
    """Track k of ``tr`` as a version-1 state held it (a dict per track: snapshots stored before version 2)."""
    t = tr._tracks
    return {"track_id": int(t.ids[k]), "box_world": t.box[k].tolist(), "score": float(t.score[k]),
            "seen_by": list(t.seen[k]), "velocity_xy_m_s": t.vel[k].tolist(), "t_us": int(t.t_us[k]),
            "age_frames": int(t.age[k]), "hits": int(t.hits[k]), "misses": int(t.misses[k])}


def test_a_version_1_state_resumes_as_its_version_2_state_does():
    rng = np.random.default_rng(5)
    tr = Tracker(gate_m=2.5, max_misses=1)
    for k in range(5):
        tr.update(T0_US + k * FRAME_US, [det(3.0 * k + rng.normal(0, 0.2), 0.0), det(40.0, rng.normal(0, 0.2))])
    st_ = json.loads(json.dumps(tr.state()))
    assert st_["version"] == 2 and st_["tracks"]["n"] == tr.n_live
    v1 = {**st_, "version": 1, "tracks": [_v1_track(tr, k) for k in range(tr.n_live)]}
    a, b = Tracker.from_state(json.loads(json.dumps(v1))), Tracker.from_state(st_)
    assert a.state() == b.state() == tr.state()
    nxt = [det(15.1, 0.1), det(40.0, 0.3), det(-50, -50)]
    assert [o.to_dict() for o in a.update(T0_US + 5 * FRAME_US, nxt)] == \
        [o.to_dict() for o in b.update(T0_US + 5 * FRAME_US, nxt)]


def test_aggregated_frame_dict_round_trip():
    agg = Aggregator()
    agg.aggregate(T0_US, [frame(1, [car(0, 0)], [0.9])])
    out = agg.aggregate(T0_US + FRAME_US, [frame(1, [car(5, 0)], [0.9]), frame(4, [car(5.2, 0), car(30, 3)],
                                                                            [0.7, 0.5])])
    d = json.loads(json.dumps(out.to_dict()))
    back = AggregatedFrame.from_dict(d)
    assert back.to_dict() == out.to_dict()
    assert [o.track_id for o in back.objects] == [1, 2] and back.objects[0].seen_by == (1, 4)
    with pytest.raises(ValueError):
        AggregatedFrame.from_dict({"t_us": 1})
    with pytest.raises(ValueError):
        AggObject.from_dict({**d["objects"][0], "box_world": [1, 2, 3]})


# --- bad input ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("kwargs", "match"), [
    ({"boxes_world": np.full((1, 7), np.nan)}, "NaN"),
    ({"boxes_world": np.zeros((1, 6))}, "shape"),
    ({"scores": np.array([0.5, 0.5])}, "scores"),
    ({"scores": np.array([np.inf])}, "infinite"),
    ({"sysid": 0}, "system id"),
    ({"t_capture_us": -1}, "Unix microseconds"),
    ({"origin_xy_world_m": (1.0,)}, "origin"),
])
def test_bad_uav_frames_are_refused_clearly(kwargs, match):
    args = {"sysid": 1, "t_capture_us": T0_US, "origin_xy_world_m": (0.0, 0.0),
            "boxes_world": np.array([car(0, 0)]), "scores": np.array([0.5])}
    with pytest.raises(ValueError, match=match):
        UavFrame(**{**args, **kwargs})


def test_bad_detections_and_parameters_are_refused():
    tr = Tracker()
    with pytest.raises(ValueError, match=r"merged\[0\]"):
        tr.update(T0_US, [(np.zeros(3), 0.5, (1,))])
    with pytest.raises(ValueError, match="seen_by"):
        tr.update(T0_US, [(np.array(car(0, 0)), 0.5, (300,))])
    with pytest.raises(ValueError, match="must be"):
        tr.update(T0_US, [42])  # type: ignore[list-item]
    assert tr.last_t_us is None and tr.n_live == 0
    with pytest.raises(ValueError):
        Tracker(gate_m=0)
    with pytest.raises(ValueError):
        Tracker(max_misses=-1)
    with pytest.raises(ValueError):
        Aggregator(radius_m=float("nan"))
    with pytest.raises(ValueError, match="UavFrame"):
        merge_views([{"boxes": []}])  # type: ignore[list-item]


def test_frames_are_read_only_copies():
    boxes = np.array([car(0, 0)])
    f = frame(1, boxes.tolist(), [0.5])
    with pytest.raises(ValueError):
        f.boxes_world[0, 0] = 3.0


def test_uav_frame_from_decoded_fused_packets():
    """A 30-box fused frame goes over (unsigned) MAVLink as 2 LIF_FUSED_BOXES parts and is joined back."""
    rng = np.random.default_rng(1)
    origin = (120.0, -40.0)
    boxes_world = np.column_stack([rng.uniform(-80, 80, (30, 2)) + origin, np.full(30, 0.75),
                                   np.tile([4.5, 1.9, 1.5], (30, 1)), rng.uniform(-3, 3, 30)])
    msgs = codec.encode_fused_boxes(boxes_world, rng.uniform(0.3, 1, 30), origin, T0_US, frame_seq=7)
    tx, rx = new_mavlink(5, 191), codec.LifPacketDecoder()
    parts = [p for m in msgs for p in rx.feed(m.pack(tx))]
    assert len(parts) == 2 and all(p.fused for p in parts)
    f = UavFrame.from_parts(parts)
    assert (f.sysid, f.t_capture_us, len(f.scores)) == (5, T0_US, 30)
    assert f.origin_xy_world_m == pytest.approx(origin, abs=0.01)
    assert np.allclose(f.boxes_world[:, :2], boxes_world[:, :2], atol=0.02)
    with pytest.raises(ValueError, match="different frames"):
        other = codec.encode_fused_boxes(boxes_world[:1], [0.5], origin, T0_US, frame_seq=8)
        UavFrame.from_parts([parts[0], *rx.feed(other[0].pack(tx))])
    with pytest.raises(ValueError, match="at least one"):
        UavFrame.from_parts([])


# --- headings and association (issue 15: an aggregate better than any UAV) ------------------------------------

@settings(max_examples=60, deadline=None)
@given(st.floats(-np.pi, np.pi), st.lists(st.tuples(st.booleans(), st.floats(0.05, 1.0)), min_size=1, max_size=6))
def test_merged_heading_keeps_the_members_axis_and_takes_the_heavier_side(yaw, members):
    """Members that agree on a car's axis but not on its front (a half turn apart) merge to that axis, pointing
    the way the heavier-scored side points -- never sideways, as a circular mean of yaw and yaw + pi would."""
    from gcs.aggregate import merge_headings

    flips = np.array([f for f, _ in members])
    w = np.array([s for _, s in members])
    yaws = yaw + np.where(flips, np.pi, 0.0)
    (out,) = merge_headings(yaws, w, np.zeros(len(w), dtype=np.int64), 1)
    fwd, back = w[~flips].sum(), w[flips].sum()
    if abs(fwd - back) > 1e-6:
        expect = yaw if fwd > back else yaw + np.pi
        assert abs(np.angle(np.exp(1j * (out - expect)))) < 1e-6
    assert -np.pi <= out < np.pi


def test_a_moving_car_points_where_it_goes_and_a_parked_one_keeps_its_box_yaw():
    tr = Tracker()
    back = np.pi  # the detector's box points backwards
    for k in range(4):  # 10 m/s along +x, then a parked car at y = 50
        objs = tr.update(T0_US + k * FRAME_US, [(np.array(car(5.0 * k, 0.0, back)), 0.9, (1,)),
                                                (np.array(car(0.0, 50.0, back)), 0.9, (1,))])
    moving, parked = sorted(objs, key=lambda o: o.box_world[1])
    assert abs(np.angle(np.exp(1j * moving.box_world[6]))) < 1e-9  # turned to +x, its motion
    assert abs(abs(parked.box_world[6]) - np.pi) < 1e-9  # no motion to tell: the box's own yaw


def test_a_weak_box_closer_to_a_track_does_not_steal_it_from_the_car():
    """Two association rounds (ByteTrack): detections of score >= first_score first, then the weak ones."""
    tr = Tracker()
    (first,) = tr.update(T0_US, [det(0.0, 0.0, 0.9)])
    objs = tr.update(T0_US + FRAME_US, [det(0.3, 0.0, 0.1), det(1.8, 0.0, 0.8)])
    by_id = {o.track_id: o for o in objs}
    assert by_id[first.track_id].box_world[0] == 1.8
    assert by_id[first.track_id].score == pytest.approx(0.7 * 0.8 + 0.3 * 0.9)  # with its memory of the 0.9
    assert len(objs) == 2  # the weak box is still reported (a new track), with its score


def test_a_track_score_remembers_its_past_and_a_new_track_has_its_detections_score():
    """score = (1 - m) * detection + m * the track's previous score: known values over three instants."""
    tr = Tracker(score_memory=0.3)
    (a,) = tr.update(T0_US, [det(0.0, 0.0, 0.9)])
    assert a.score == 0.9
    objs = tr.update(T0_US + FRAME_US, [det(0.2, 0.0, 0.4), det(30.0, 0.0, 0.6)])
    by_id = {o.track_id: o.score for o in objs}
    assert by_id[a.track_id] == pytest.approx(0.7 * 0.4 + 0.3 * 0.9) and sorted(by_id.values())[1] == 0.6
    (c, _) = tr.update(T0_US + 2 * FRAME_US, [det(0.4, 0.0, 0.5), det(30.0, 0.0, 0.6)])
    assert c.track_id == a.track_id and c.score == pytest.approx(0.7 * 0.5 + 0.3 * (0.7 * 0.4 + 0.3 * 0.9))
    plain = Tracker(score_memory=0.0)
    plain.update(T0_US, [det(0.0, 0.0, 0.9)])
    assert plain.update(T0_US + FRAME_US, [det(0.2, 0.0, 0.4)])[0].score == 0.4
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="score_memory"):
            Tracker(score_memory=bad)


def test_tracker_state_of_before_the_new_parameters_still_loads():
    tr = Tracker()
    tr.update(T0_US, [det(0.0, 0.0)])
    state = json.loads(json.dumps(tr.state()))
    for k in ("first_score", "moving_m_s"):
        del state["params"][k]
    back = Tracker.from_state(state)
    assert back.first_score == tr.first_score and back.moving_m_s == tr.moving_m_s
    assert [o.track_id for o in back.update(T0_US + FRAME_US, [det(0.5, 0.0)])] == [1]


def test_seen_by_is_the_distinct_sysids_of_each_merged_cluster_on_a_random_crowded_instant():
    """merge_views' seen_by (one sort over the instant) against the per-cluster sets it replaced: 60 UAVs
    whose views of 400 objects overlap; a UAV's boxes within the radius of each other stay apart."""
    from lifcore.merge import weighted_merge, weighted_merge_flat

    rng = np.random.default_rng(7)
    objects = rng.uniform(0, 150, (400, 2))
    frames = []
    for sysid in range(1, 61):
        pick = rng.choice(400, 40, replace=False)
        boxes = np.zeros((40, 7))
        boxes[:, :2] = objects[pick] + rng.normal(0, 0.4, (40, 2))
        boxes[:, 2:6] = (0.8, 4.5, 1.9, 1.6)
        frames.append(UavFrame(sysid, 1, (75.0, 75.0), boxes, rng.uniform(0.1, 0.95, 40)))
    merged = merge_views(frames, duplicate_factor=1.0)  # in cluster order (the soft-NMS reorders)
    boxes = np.concatenate([f.boxes_world for f in frames])
    sysids = np.concatenate([np.full(len(f.scores), f.sysid) for f in frames]).tolist()
    scores = np.concatenate([f.scores for f in frames])
    _, _, free_members = weighted_merge(boxes, scores, 2.0)
    assert any(len(m) > len({sysids[i] for i in m.tolist()}) for m in free_members)  # without groups: a UAV twice
    _, _, flat, sizes, _ = weighted_merge_flat(boxes, scores, 2.0, np.array(sysids))
    members = np.split(flat, np.cumsum(sizes)[:-1])
    assert all(len(m) == len({sysids[i] for i in m.tolist()}) for m in members)
    assert [s for _, _, s in merged] == [tuple(sorted({sysids[i] for i in m.tolist()})) for m in members]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(st.integers(1, 255), min_size=1, max_size=7), max_size=40), st.randoms(use_true_random=False))
def test_seen_by_is_each_clusters_distinct_sysids_ascending(clusters, rnd):
    # the flat form (members cluster after cluster, indices into the boxes' sysids, a UAV possibly twice: the merge
    # without one box per UAV) against a set per cluster
    from gcs.aggregate import _seen_by

    sysids = [s for c in clusters for s in c]
    where = list(range(len(sysids)))
    rnd.shuffle(where)  # the members point anywhere into the boxes
    box_sysids = np.zeros(len(sysids), dtype=np.int64)
    box_sysids[where] = sysids
    got = _seen_by(np.array(where, dtype=np.int64), np.array([len(c) for c in clusters], dtype=np.int64),
                   box_sysids)
    assert got == [tuple(sorted(set(c))) for c in clusters]
    assert all(type(t) is tuple and all(type(v) is int for v in t) for t in got)


def test_two_boxes_of_one_uav_stay_two_objects_and_the_weaker_is_softly_suppressed():
    """A UAV's two boxes 1.6 m apart (its decode kept them apart) are two objects, the weaker one's score halved
    (soft-NMS: ranked below, under the display cut); another UAV's box between them joins the nearer one."""
    car = [0.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0]
    two = frame(1, [car, [1.6, *car[1:]]], [0.9, 0.8])
    merged = merge_views([two])
    assert [round(s, 6) for _, s, _ in merged] == [0.9, 0.4] and [b[0] for b, _, _ in merged] == [0.0, 1.6]
    merged = merge_views([two, frame(2, [[0.5, *car[1:]]], [0.7])])
    assert [(round(s, 6), seen) for _, s, seen in merged] == [(0.9, (1, 2)), (0.4, (1,))]
    assert merged[0][0][0] == pytest.approx(0.5 * 0.7 / 1.6)  # score-weighted centre of 0.0 and 0.5
    assert [s for _, s, _ in merge_views([two], duplicate_factor=1.0)] == [0.9, 0.8]
    with pytest.raises(ValueError, match="duplicate_factor"):
        merge_views([two], duplicate_factor=1.5)


@pytest.mark.parametrize("still_m_s, same_id", [(2.0, True), (0.0, False)])
def test_a_slow_track_is_predicted_where_it_was(still_m_s, same_id):
    """A parked car's boxes jitter: 0.5 m in 0.5 s is 1 m/s of 'velocity'. Below still_m_s the prediction stays at
    the last box (0.5 m), so a detection 3.7 m away is inside the 4 m gate (3 m + 2 m/s x 0.5 s); predicted at
    1.0 m it is 4.2 m away and starts a new track."""
    tr = Tracker(still_m_s=still_m_s)
    (a,) = tr.update(T0_US, [det(0.0, 0.0)])
    tr.update(T0_US + FRAME_US, [det(0.5, 0.0)])
    (c,) = tr.update(T0_US + 2 * FRAME_US, [det(-3.2, 0.0)])
    assert (c.track_id == a.track_id) == same_id
    with pytest.raises(ValueError, match="still_m_s"):
        Tracker(still_m_s=-1.0)
