"""The station's per-instant path on columns (issue 15: 200 UAVs on one core) gives exactly what the per-object
path gives: on a random 60-UAV stream, the UAV frames, the tracked objects (ids, boxes, scores, seen_by, velocities,
ages, hits), the stored rows (both stores), the live page's objects and trails are those built one object at a time
with the checking constructors, compared value for value on this machine (no stored float bits)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gcs.aggregate import AggObject, Tracker, UavFrame, merge_views
from gcs.station import TRAIL_POINTS, GroundStation, round_cm
from gcs.store import ObjectColumns, ObjectRow
from gcs.stores import open_store
from lifcore.boxes import as_boxes
from lifcore.mavlink import codec
from lifcore.mavlink.secure_link import SecureLink
from lifcore.mavlink.transport import CaptureTransport

KEY = bytes(range(32))
T0 = 1_800_000_000_000_000
N_UAVS, INSTANTS = 60, 4


def _stream(seed: int = 7) -> list[list[tuple[int, tuple[float, float], bytes]]]:
    """Per instant, per UAV (sysid, origin, one signed datagram per packet): random cars around each UAV, partly
    shared with its neighbours, moving between instants; scores on both sides of the display cut."""
    rng = np.random.default_rng(seed)
    cars = np.column_stack([rng.uniform(0, 600, 900), rng.uniform(0, 120, 900)])
    vel = rng.normal(0, 6, (900, 2))
    yaw = rng.uniform(-np.pi, np.pi, 900)
    origins = [(float(10 * u), float(60 + 20 * math.sin(u))) for u in range(N_UAVS)]
    links = [(CaptureTransport(), u) for u in range(N_UAVS)]
    links = [(sink, SecureLink(sink, KEY, u, u + 1, 191)) for sink, u in links]
    out = []
    for k in range(INSTANTS):
        xy = cars + vel * 0.1 * k
        per = []
        for u, (sink, link) in enumerate(links):
            ox, oy = origins[u]
            near = np.flatnonzero(np.hypot(xy[:, 0] - ox, xy[:, 1] - oy) < 45)[:40]  # up to 2 packets
            b = np.zeros((len(near), 7))
            b[:, :2] = xy[near] + rng.normal(0, 0.2, (len(near), 2))
            b[:, 2:6] = (0.8, 4.5, 1.9, 1.6)
            b[:, 6] = yaw[near] + rng.normal(0, 0.05, len(near))
            sink.sent.clear()
            for m in codec.encode_fused_boxes(b, rng.uniform(0.05, 0.95, len(near)), (ox, oy), T0 + k * 100_000, k):
                link.send(m)
            per.append((u + 1, (ox, oy), list(sink.sent)))
        out.append(per)
    return out


def _reference_frame(sysid: int, datagrams: list[bytes]) -> UavFrame:
    """One UAV frame as the per-part code built it: each part checked, then the checking constructor."""
    parts = sorted((p for p in codec.decode_box_frames(datagrams) if p is not None),
                   key=lambda p: p.header.part_index)
    h = parts[0].header
    assert h.sender_sysid == sysid
    return UavFrame(h.sender_sysid, h.t_capture_us, tuple(h.origin_xy_world_m),
                    np.concatenate([as_boxes(p.boxes_world) for p in parts]),
                    np.concatenate([np.asarray(p.scores, dtype=np.float64) for p in parts]))


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def test_columnar_instants_give_the_objects_rows_and_live_page_of_the_per_object_path(store_db):
    stream = _stream()
    store = open_store(store_db)
    station = GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), store,
                            clock_us=lambda: T0 + 10**9)
    ref_tracker = Tracker()
    ref_trails: dict[int, deque] = {}
    try:
        for k, per in enumerate(stream):
            t = T0 + k * 100_000
            station.receive_batch([(d, ("127.0.0.1", 7000 + s)) for s, _, ds in per for d in ds])
            (agg,) = station.close_due(force=True)

            # the UAV frames: one batch join == a checked frame per UAV
            ref_frames = [_reference_frame(s, ds) for s, _, ds in per if ds]
            frames = UavFrame.batch_from_parts([
                sorted((p for p in codec.decode_box_frames(ds) if p is not None), key=lambda p: p.header.part_index)
                for _, _, ds in per if ds])
            for f, r in zip(frames, ref_frames, strict=True):
                assert (f.sysid, f.t_capture_us, f.origin_xy_world_m) == (r.sysid, r.t_capture_us,
                                                                         r.origin_xy_world_m)
                assert _same_bits(f.boxes_world, r.boxes_world) and _same_bits(f.scores, r.scores)

            # the objects: the public per-object API (merge list, tracker update -> AggObject list)
            ref = ref_tracker.update(t, merge_views(ref_frames))
            assert len(ref) == len(agg) > 300 and agg.uavs == tuple(range(1, N_UAVS + 1))
            assert agg.track_ids.tolist() == [o.track_id for o in ref]
            assert _same_bits(agg.boxes_world, np.array([o.box_world for o in ref]))
            assert agg.scores.tolist() == [o.score for o in ref]
            assert list(agg.seen_by) == [o.seen_by for o in ref]
            assert _same_bits(agg.velocities_xy_m_s, np.array([o.velocity_xy_m_s for o in ref]))
            assert agg.ages.tolist() == [o.age_frames for o in ref] and agg.hits.tolist() == [o.hits for o in ref]
            lazy = agg.objects  # made on demand: the same AggObject values
            assert [o.to_dict() for o in lazy] == [o.to_dict() for o in ref] and isinstance(lazy[0], AggObject)

            # the stored rows: what one ObjectRow per object (the checking constructor) holds
            ref_rows = [ObjectRow(o.track_id, *o.box_world.tolist(), float(o.score), tuple(o.seen_by),
                                  *o.velocity_xy_m_s.tolist()) for o in ref]
            fid = store.newest_frame()[0]
            assert store.objects_of(fid) == ref_rows
            assert ObjectColumns.of_arrays(agg.track_ids, agg.boxes_world, agg.scores, agg.seen_by,
                                           agg.velocities_xy_m_s).rows() == ref_rows

            # the live page: objects and trails as the per-object loops made them
            for o in ref:
                if o.score < station.display_min_score:
                    continue
                trail = ref_trails.setdefault(o.track_id, deque(maxlen=TRAIL_POINTS))
                trail.append((round(float(o.box_world[0]), 2), round(float(o.box_world[1]), 2)))
            shown = {o.track_id for o in ref if o.score >= station.display_min_score}
            for tid in [t for t in ref_trails if t not in shown]:
                del ref_trails[tid]
            page = station.snapshot()
            assert page["objects"] == [
                {"id": o.track_id, "x": float(o.box_world[0]), "y": float(o.box_world[1]),
                 "l": float(o.box_world[3]), "w": float(o.box_world[4]), "yaw": float(o.box_world[6]),
                 "score": float(o.score), "seen_by": list(o.seen_by)}
                for o in ref if o.score >= station.display_min_score]
            assert page["trails"] == {str(k): list(v) for k, v in ref_trails.items()}
        assert set(station.stage_ms) >= {"join", "merge", "track", "rows", "store", "trails"}
    finally:
        store.close()


def test_a_bad_part_in_a_batch_is_named_as_the_checking_constructor_names_it():
    parts = [p for p in codec.decode_box_frames(_stream()[0][0][2]) if p is not None]
    nan_boxes = np.array(parts[0].boxes_world)
    nan_boxes[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        UavFrame.batch_from_parts([parts, [replace(parts[0], boxes_world=nan_boxes)]])
    other = replace(parts[1], header=replace(parts[1].header, frame_seq=99))
    with pytest.raises(ValueError, match="parts of different frames"):
        UavFrame.batch_from_parts([parts[:1], [parts[0], other]])
    assert len(UavFrame.batch_from_parts([parts[:1], parts[1:]])) == 2


@given(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
       | st.integers(-10**8, 10**8).map(lambda k: k / 200))  # exact and near half centimetres too
def test_round_cm_is_pythons_round_to_two_places(v: float):
    got = float(round_cm(np.array([v]))[0])
    want = round(v, 2)
    assert got == want and math.copysign(1, got) == math.copysign(1, want)


def test_object_columns_store_exact_values_on_both_stores(store_db):
    # the block's arrays (PostgreSQL's binary COPY, SQLite's BLOBs) keep every value as given: zeros, subnormal
    # and huge floats, seen_by of every length (none included: padding to the longest), ids at the int64 ends
    rows = [ObjectRow(1, -0.0, 5e-324, 1e300, 0.0, 4.5, 1.9, -math.pi, 0.0, (), -0.0, 1e-310),
            ObjectRow(2**63 - 1, 123456.789, -9876.54321, 0.8, 4.5, 1.9, 1.6, 3.0, 1.0, tuple(range(1, 60)), 2.5, -1.0),
            ObjectRow(-(2**63 - 1), 0.1, 0.2, 0.3, 1e-9, 1e9, 2.0, 1e-300, 0.5, (255,), 0.0, 0.0)]
    cols = ObjectColumns.of_rows(rows)
    assert cols.rows() == rows and len(cols) == 3
    with open_store(store_db) as store:
        fid = store.commit_frame([], T0, cols, [1], None)
        back = store.objects_of(fid)
        assert back == sorted(rows, key=lambda r: r.track_id)  # a block is stored by track id
        assert store.objects_of(fid, (-1e7, -1e7, 1e7, 1e7)) == back  # the area query's own path
        assert store.objects_of(store.commit_frame([], T0 + 1, ObjectColumns.of_rows([]), [1], None)) == []
