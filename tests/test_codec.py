"""The LIF codec: frame results <-> MAVLink messages, over real packed (signed) frames."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lifcore.bev_grid import BevGrid
from lifcore.mavlink import codec
from lifcore.mavlink.bindings import new_mavlink
from lifcore.mavlink.collector import COMPLETED, FrameKey, PartCollector

KEY = bytes(range(32))


def signed_link(sysid: int) -> object:
    mav = new_mavlink(sysid, 191)
    mav.signing.secret_key = KEY
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 0
    mav.signing.timestamp = 1
    return mav


def over_the_wire(msgs: list, sysid: int = 7, signed: bool = True) -> list:
    """Pack every message on a sender link and decode it with a fresh receiver."""
    tx = signed_link(sysid) if signed else new_mavlink(sysid, 191)
    rx = codec.LifPacketDecoder()
    out = []
    for m in msgs:
        got = rx.feed(m.pack(tx))
        assert len(got) == 1, rx.counters.as_dict()
        out.append(got[0])
    assert rx.counters.total_rejects == 0
    return out


def yaw_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (a - b))))


finite = {"allow_nan": False, "allow_infinity": False}


@st.composite
def box_frames(draw: st.DrawFn, max_boxes: int = 60) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """(boxes_world (N, 7), scores (N,), origin): every box within the codable +-163.8 m of the origin."""
    n = draw(st.integers(0, max_boxes))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    origin = (draw(st.floats(-1e5, 1e5, **finite)), draw(st.floats(-1e5, 1e5, **finite)))
    boxes = np.column_stack([
        rng.uniform(-163.8, 163.8, (n, 2)) + origin, rng.uniform(-10.2, 10.2, n),
        rng.uniform(0.03, 12.77, (n, 3)), rng.uniform(-10.0, 10.0, n)])
    scores = rng.uniform(0.0, 1.0, n)
    return boxes, scores, origin


@settings(max_examples=60, deadline=None)
@given(box_frames(), st.booleans(), st.booleans())
def test_boxes_round_trip_within_quantisation(frame: tuple, fused: bool, signed: bool) -> None:
    boxes, scores, origin = frame
    msgs = codec.encode_boxes(boxes, scores, origin, t_capture_us=1_765_000_000_000_000, frame_seq=65535, fused=fused)
    parts = over_the_wire(msgs, signed=signed)
    assert all(p.fused == fused for p in parts)
    assert [p.header.part_index for p in parts] == list(range(len(msgs)))
    got = np.concatenate([p.boxes_world for p in parts])
    got_s = np.concatenate([p.scores for p in parts])
    assert got.shape == boxes.shape
    assert np.all(np.abs(got[:, :2] - boxes[:, :2]) <= 0.01 + 1e-6)  # world in, world out: 2 cm step
    assert np.all(np.abs(got[:, 2] - boxes[:, 2]) <= 0.01 + 1e-9)
    want_size = np.clip(boxes[:, 3:6], 0.05, 12.75)  # documented clamp
    assert np.all(np.abs(got[:, 3:6] - want_size) <= 0.025 + 1e-9)  # 5 cm step
    assert np.all(yaw_error(got[:, 6], boxes[:, 6]) <= math.radians(0.5) / 2)
    assert np.all((got[:, 6] >= -math.pi) & (got[:, 6] < math.pi))
    assert np.all(np.abs(got_s - scores) <= 0.5 / 255 + 1e-12)
    for p in parts:
        assert p.header.sender_sysid == 7 and p.header.frame_seq == 65535
        assert p.header.t_capture_us == 1_765_000_000_000_000
        assert abs(p.header.origin_xy_world_m[0] - origin[0]) <= 0.005 + 1e-6


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 160), st.integers(0, 2**32 - 1))
def test_centers_round_trip_within_quantisation(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    origin = tuple(rng.uniform(-5000, 5000, 2))
    xy = rng.uniform(-163.8, 163.8, (n, 2)) + origin  # world frame
    conf = rng.uniform(-0.2, 1.2, n)  # out of [0, 1]: clamped
    msgs = codec.encode_centers_2d(xy, conf, origin, 123, 9)
    assert len(msgs) == max(1, math.ceil(n / codec.MAX_CENTERS_PER_PACKET))
    parts = over_the_wire(msgs)
    got = np.concatenate([p.centres_xy_world_m for p in parts])
    got_c = np.concatenate([p.confidences for p in parts])
    assert got.shape == (n, 2)
    assert np.all(np.abs(got - xy) <= 0.01 + 1e-6)
    assert np.all(np.abs(got_c - np.clip(conf, 0, 1)) <= 0.5 / 255 + 1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 300), st.integers(0, 2**32 - 1))
def test_split_frames_reassemble_and_a_lost_packet_loses_only_its_boxes(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(-100, 100, (n, 3)) / [1, 1, 20] + [10.0, 20.0, 0.0],
                             rng.uniform(1, 5, (n, 3)), rng.uniform(-3, 3, n)])  # world, around the origin
    scores = rng.uniform(0.01, 1, n)
    msgs = codec.encode_boxes_3d(boxes, scores, (10.0, 20.0), 5_000_000, 42)
    assert len(msgs) == max(1, math.ceil(n / codec.MAX_BOXES_PER_PACKET))
    parts = over_the_wire(msgs, sysid=3)

    def collect(given: list) -> tuple[PartCollector, list[str]]:
        frames: PartCollector = PartCollector()
        outcomes = []
        for i, p in enumerate(given):
            h = p.header
            key = FrameKey(h.sender_sysid, h.t_capture_us, h.frame_seq)
            outcomes.append(frames.add(key, p, h.part_index, h.part_count, now_us=1000 + i))
        return frames, outcomes

    frames, outcomes = collect(list(rng.permutation(parts)))
    assert outcomes[-1] == COMPLETED and COMPLETED not in outcomes[:-1] and len(frames) == 1
    (frame,) = frames.frames()
    got = np.concatenate([p.boxes_world for p in frame.parts_of()])
    assert np.all(np.abs(got[:, :2] - boxes[:, :2]) <= 0.01 + 1e-6)  # part order restored
    assert np.array_equal(np.concatenate([p.scores for p in frame.parts_of()]),
                          np.concatenate([p.scores for p in parts]))

    if len(parts) == 1:
        return
    lost = int(rng.integers(len(parts)))
    frames, outcomes = collect([p for i, p in enumerate(parts) if i != lost])
    assert COMPLETED not in outcomes
    (frame,) = frames.frames()
    assert not frame.complete and frame.missing_parts == 1
    got = np.concatenate([p.boxes_world for p in frame.parts_of()])
    keep = np.ones(n, dtype=bool)
    keep[lost * codec.MAX_BOXES_PER_PACKET:(lost + 1) * codec.MAX_BOXES_PER_PACKET] = False
    assert np.all(np.abs(got[:, :2] - boxes[keep, :2]) <= 0.01 + 1e-6)  # the other parts' boxes, all of them


def test_each_part_is_self_contained() -> None:
    boxes = np.tile([[150.0, 180.0, 0.8, 4.5, 1.8, 1.5, 0.3]], (30, 1))  # world: 50, -20 m from the origin
    msgs = codec.encode_boxes_3d(boxes, np.full(30, 0.9), (100.0, 200.0), 1, 2)
    second = over_the_wire(msgs[1:])[0]  # the first part never arrived
    assert second.header.part_index == 1 and second.header.part_count == 2
    assert np.allclose(second.boxes_world[:, :2], [150.0, 180.0], atol=0.01)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 128), st.integers(1, 128), st.floats(0.0, 1.0), st.integers(0, 2**32 - 1))
def test_uncertainty_request_round_trip(rows: int, cols: int, density: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.random((rows, cols)) < density
    try:
        msg = codec.encode_uncertainty_request(mask, 6.4, (3.0, 4.0), 77, 5, threshold=0.6)
    except ValueError as exc:  # only a mask that fits neither encoding may be refused
        assert "coarser grid" in str(exc)
        assert rows * cols > 8 * codec.MASK_DATA_FIELD_B
        return
    (req,) = over_the_wire([msg])
    assert np.array_equal(req.mask, mask)
    assert req.cell_m == pytest.approx(6.4) and req.threshold == pytest.approx(0.6, abs=0.002)
    assert req.frame_seq == 5 and req.t_capture_us == 77


def test_uncertainty_request_is_compact_and_maps_back_to_world_cells() -> None:
    grid = BevGrid()  # 128 x 128 at 1.6 m
    u = np.zeros(grid.shape)
    u[68:72, 8:12] = 0.9  # one uncertain patch, rows +y, cols +x
    mask = codec.coarse_mask(u, 4, 0.5)
    assert mask.shape == (32, 32) and mask.sum() == 1
    msg = codec.encode_uncertainty_request(mask, 4 * grid.cell_m, (1000.0, 2000.0), 1, 1)
    assert msg.encoding == codec.MASK_ENCODING_RUNS and msg.n_bytes <= 4
    (req,) = over_the_wire([msg])
    # the patch is coarse cell (17, 2): BEV x in [-89.6, -83.2), y in [6.4, 12.8)
    hit = codec.request_cells_at(req, np.array([[1000 - 86.0, 2000 + 10.0], [1000 + 86.0, 2000 + 10.0],
                                                [1000 - 86.0, 2000 - 10.0], [5000.0, 5000.0]]))
    assert hit.tolist() == [True, False, False, False]
    empty = codec.encode_uncertainty_request(np.zeros((32, 32), bool), 6.4, (0.0, 0.0), 1, 1)
    assert empty.n_bytes == 0 and not over_the_wire([empty])[0].mask.any()


def test_node_status_round_trip_including_extensions() -> None:
    status = codec.NodeStatus(uptime_ms=2**32 + 5, frames_done=10, frames_dropped=1, bytes_in=123456, bytes_out=654321,
                              msgs_in=7, msgs_out=8, frame_rate_hz=9.87, latency_p50_ms=85, latency_max_ms=70000,
                              peers_heard=4, state=1, rejects_bad_signature=3, rejects_old_timestamp=2,
                              rejects_unsigned=1, rejects_unknown_id=6, rejects_bad_crc=9, rejects_malformed=11,
                              msgs_late=12, cpu_load_pct=55)
    (got,) = over_the_wire([codec.encode_node_status(status)], sysid=12)
    assert got.uptime_ms == 5  # cumulative counters wrap at 2^32 as documented
    assert got.latency_max_ms == 65535  # saturates
    assert got.frame_rate_hz == pytest.approx(9.87)
    assert (got.rejects_bad_signature, got.rejects_malformed, got.msgs_late, got.cpu_load_pct) == (3, 11, 12, 55)
    assert got.sender_sysid == 12 and got.bytes_out == 654321
    with pytest.raises(ValueError, match="bytes_in"):
        codec.encode_node_status(codec.NodeStatus(bytes_in=-1))


BOX = [1.0, 2.0, 0.8, 4.5, 1.8, 1.5, 0.1]


@pytest.mark.parametrize(("col", "value", "match"), [
    (0, math.nan, r"boxes_world\[0, 0\] is nan"),
    (6, math.inf, r"boxes_world\[0, 6\] is inf"),
    (0, 1170.0, r"boxes_world x\[0\] = 1170\.000 m is 170\.000 m from the packet's reference point"),
    (1, -2164.0, r"boxes_world y\[0\] = -2164\.000 m is -164\.000 m from"),
    (2, 11.0, r"boxes_world z\[0\] = 11\.000 m \(world z\) is outside"),
    (3, 0.0, r"boxes_world l\[0\] = 0\.0 m: box sizes must be positive"),
])
def test_bad_boxes_are_refused_naming_the_field(col: int, value: float, match: str) -> None:
    b = np.array([BOX]) + [1000.0, -2000.0, 0, 0, 0, 0, 0]  # world frame, near the origin
    b[0, col] = value
    assert codec.codable_boxes(b, [0.5], (1000.0, -2000.0)).tolist() == [False]
    with pytest.raises(ValueError, match=match):
        codec.encode_boxes_3d(b, [0.5], (1000.0, -2000.0), 1, 1)
    with pytest.raises(ValueError, match=r"scores\[0\] is nan"):
        codec.encode_boxes_3d(np.array([BOX]), [math.nan], (0.0, 0.0), 1, 1)


def test_clamped_fields_are_clamped_not_wrapped() -> None:
    b = np.array([BOX, BOX])
    b[0, 3], b[1, 4] = 20.0, 0.01  # too long, too thin
    (part,) = over_the_wire(codec.encode_boxes_3d(b, [1.7, -0.3], (0.0, 0.0), 1, 1))
    assert part.boxes_world[0, 3] == pytest.approx(12.75) and part.boxes_world[1, 4] == pytest.approx(0.05)
    assert part.scores.tolist() == [1.0, 0.0]


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"frame_seq": 65536}, "frame_seq"),
    ({"frame_seq": -1}, "frame_seq"),
    ({"t_capture_us": -5}, "t_capture_us"),
    ({"origin_xy_world_m": (math.nan, 0.0)}, "origin_xy_world_m"),
    ({"origin_xy_world_m": (3e8, 0.0)}, "int32"),
    ({"scores": [0.5, 0.5]}, "scores must have shape"),
])
def test_bad_headers_are_refused(kwargs: dict, match: str) -> None:
    args = {"boxes_world": [BOX], "scores": [0.5], "origin_xy_world_m": (0.0, 0.0), "t_capture_us": 1, "frame_seq": 1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        codec.encode_boxes_3d(**args)


HALF_XY, HALF_Z = 1 << 13, 1 << 9  # 14-bit and 10-bit signed position codes (the module table)


def offsets_m(half: int) -> st.SearchStrategy[float]:
    """Offsets (m) anywhere past the codable range, and many within half a code of its ends (where rounding decides)."""
    edge = st.tuples(st.sampled_from([-half - 1, -half, -half + 1, half - 2, half - 1, half]),
                     st.floats(-0.5, 0.5)).map(lambda t: (t[0] + t[1]) * codec.POS_STEP_M)
    return st.one_of(st.floats(-1.1 * half * codec.POS_STEP_M, 1.1 * half * codec.POS_STEP_M), edge,
                     st.just(math.nan), st.just(math.inf))


@st.composite
def any_boxes(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """(boxes_world, scores, origin): codable or not, near the limits of every refused field."""
    origin = (draw(st.integers(-10**7, 10**7)) / 100 + draw(st.sampled_from([0.0, 0.004, -0.0049])),
              draw(st.integers(-10**7, 10**7)) / 100)
    ref = np.rint(np.asarray(origin) / codec.ORIGIN_STEP_M) * codec.ORIGIN_STEP_M  # what offsets are taken from
    rows = draw(st.lists(st.tuples(offsets_m(HALF_XY), offsets_m(HALF_XY), offsets_m(HALF_Z),
                                   st.sampled_from([0.01, 4.5, 20.0, 0.0, -1.0, math.nan]), st.just(1.9),
                                   st.just(1.5), st.floats(-10.0, 10.0), st.sampled_from([0.5, 1.5, math.nan])),
                         max_size=8))
    a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    a[:, :2] += ref
    return a[:, :7], a[:, 7], origin


@settings(max_examples=300, deadline=None)
@given(any_boxes())
def test_codable_boxes_is_exactly_what_the_encoder_accepts_and_those_round_trip(frame: tuple) -> None:
    boxes, scores, origin = frame
    ok = codec.codable_boxes(boxes, scores, origin)
    for i in range(len(boxes)):
        try:
            codec.encode_boxes(boxes[i:i + 1], scores[i:i + 1], origin, 1, 1)
            accepted = True
        except ValueError:
            accepted = False
        assert accepted == ok[i], (boxes[i], scores[i])
    (part,) = over_the_wire(codec.encode_boxes(boxes[ok], scores[ok], origin, 1, 1))
    assert np.all(np.abs(part.boxes_world[:, :3] - boxes[ok, :3]) <= 0.01 + 1e-6)  # world in, world out
    centres_ok = codec.codable_centers(boxes[:, :2], scores, origin)
    with np.errstate(invalid="ignore"):  # the module table, independently: 14-bit codes of 2 cm offsets
        q = np.rint((boxes[:, :2] - np.rint(np.asarray(origin) / 0.01) * 0.01) / 0.02)
        in_range = ((q >= -HALF_XY) & (q <= HALF_XY - 1)).all(axis=1)
    assert np.array_equal(centres_ok, in_range & np.isfinite(scores))
    (part,) = over_the_wire(codec.encode_centers_2d(boxes[centres_ok, :2], scores[centres_ok], origin, 1, 1))
    assert np.all(np.abs(part.centres_xy_world_m - boxes[centres_ok, :2]) <= 0.01 + 1e-6)


def test_codable_refuses_bad_shapes_and_origins_like_the_encoder() -> None:
    with pytest.raises(ValueError, match="boxes_world must have shape"):
        codec.codable_boxes(np.zeros((2, 6)), [0.5, 0.5], (0.0, 0.0))
    with pytest.raises(ValueError, match="scores must have shape"):
        codec.codable_boxes([BOX], [0.5, 0.5], (0.0, 0.0))
    with pytest.raises(ValueError, match="origin_xy_world_m"):
        codec.codable_centers([[0.0, 0.0]], [0.5], (math.nan, 0.0))
    assert codec.codable_boxes(np.zeros((0, 7)), [], (0.0, 0.0)).shape == (0,)


def test_too_many_boxes_for_one_frame_is_refused() -> None:
    n = codec.MAX_PARTS * codec.MAX_BOXES_PER_PACKET + 1
    with pytest.raises(ValueError, match="at most 5865"):
        codec.encode_boxes_3d(np.tile([BOX], (n, 1)), np.ones(n), (0.0, 0.0), 1, 1)


@settings(max_examples=300, deadline=None)
@given(st.floats(-163.84, 163.82), st.floats(-163.84, 163.82), st.floats(-10.24, 10.22), st.floats(0.001, 100.0),
       st.floats(0.001, 100.0), st.floats(0.001, 100.0), st.floats(-1e6, 1e6), st.floats(-1.0, 2.0))
def test_one_box_at_any_valid_value_round_trips(x: float, y: float, z: float, l_m: float, w_m: float, h_m: float,
                                                yaw: float, score: float) -> None:
    boxes = np.array([[x, y, z, l_m, w_m, h_m, yaw]])
    (part,) = over_the_wire(codec.encode_boxes_3d(boxes, [score], (0.0, 0.0), 0, 0))
    got = part.boxes_world[0]
    assert np.all(np.abs(got[:3] - boxes[0, :3]) <= 0.01 + 1e-9)
    assert np.all(np.abs(got[3:6] - np.clip(boxes[0, 3:6], 0.05, 12.75)) <= 0.025 + 1e-9)
    assert yaw_error(got[6], yaw) <= YAW_HALF_STEP + 1e-9
    assert abs(part.scores[0] - min(max(score, 0.0), 1.0)) <= 0.5 / 255 + 1e-12


YAW_HALF_STEP = math.pi / codec.YAW_STEPS


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 2**40), min_size=14, max_size=14), st.floats(0, 1000), st.integers(0, 300),
       st.integers(0, 300))
def test_node_status_round_trips_any_valid_status(counters: list[int], rate_hz: float, peers: int, cpu: int) -> None:
    names = [*codec._STATUS_COUNTERS, *codec._STATUS_REJECTS]
    status = codec.NodeStatus(**dict(zip(names, counters, strict=True)), frame_rate_hz=rate_hz, peers_heard=peers,
                              cpu_load_pct=cpu, latency_p50_ms=counters[0] % 70000)
    (got,) = over_the_wire([codec.encode_node_status(status)])
    for name, value in zip(names, counters, strict=True):
        assert getattr(got, name) == value % 2**32
    assert got.frame_rate_hz == pytest.approx(min(round(rate_hz * 100), 65535) / 100)
    assert (got.peers_heard, got.cpu_load_pct) == (min(peers, 255), min(cpu, 255))
    assert got.latency_p50_ms == min(status.latency_p50_ms, 65535)


# --- the record bit streams against the big-integer definition ----------------------------------------------------

def _ref_pack(codes, layout, field_b):
    acc, shift = 0, 0
    for row in codes.tolist():
        for value, (_, bits) in zip(row, layout.fields, strict=True):
            acc |= int(value) << shift
            shift += bits
    return acc.to_bytes(field_b, "little")


def _ref_unpack(data, n, layout):
    acc = int.from_bytes(data, "little")
    out = np.empty((n, len(layout.fields)), dtype=np.int64)
    for i in range(n):
        for j, (_, bits) in enumerate(layout.fields):
            out[i, j] = acc & ((1 << bits) - 1)
            acc >>= bits
    return out


@settings(max_examples=60, deadline=None)
@given(which=st.sampled_from(["box", "center"]), n=st.integers(0, 52), seed=st.integers(0, 2**31 - 1))
def test_records_pack_and_unpack_as_one_little_endian_bit_stream(which, n, seed):
    layout, field_b, most = ((codec.BOX_LAYOUT, codec.BOX_RECORDS_FIELD_B, codec.MAX_BOXES_PER_PACKET) if which == "box"
                             else (codec.CENTER_LAYOUT, codec.CENTER_RECORDS_FIELD_B, codec.MAX_CENTERS_PER_PACKET))
    n = min(n, most)
    rng = np.random.default_rng(seed)
    codes = np.stack([rng.integers(0, 1 << bits, n) for _, bits in layout.fields], axis=1)
    data = codec.pack_records(codes, layout, field_b)
    assert data == _ref_pack(codes, layout, field_b)
    np.testing.assert_array_equal(codec.unpack_records(data, n, layout), codes)
    noise = rng.integers(0, 256, field_b, dtype=np.uint8).tobytes()  # any bytes: what arrives on the wire
    np.testing.assert_array_equal(codec.unpack_records(noise, n, layout), _ref_unpack(noise, n, layout))
    np.testing.assert_array_equal(codec.unpack_records(noise[:5], n, layout), _ref_unpack(noise[:5], n, layout))


def test_a_record_code_too_wide_for_its_field_is_refused():
    codes = np.zeros((1, len(codec.CENTER_LAYOUT.fields)), dtype=np.int64)
    codes[0, 2] = 256  # conf is 8 bits
    with pytest.raises(ValueError, match="does not fit"):
        codec.pack_records(codes, codec.CENTER_LAYOUT, codec.CENTER_RECORDS_FIELD_B)
