"""The station's batched receive path: :func:`codec.decode_box_frames` (every record of a batch of box frames in
one numpy pass) gives what pymavlink's parse + :func:`codec.decode_message` gives, frame for frame and value for
value, valid or not; :meth:`SecureLink.accept_datagrams` counts and accepts what ``accept_datagram`` would."""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lifcore.mavlink import codec
from lifcore.mavlink.admission import SourceBudgets
from lifcore.mavlink.bindings import mavlink_module, new_mavlink
from lifcore.mavlink.fuzz import build_frame
from lifcore.mavlink.secure_link import SecureLink
from lifcore.mavlink.transport import CaptureTransport

MOD = mavlink_module()
BOX_IDS = (MOD.MAVLINK_MSG_ID_LIF_BOXES_3D, MOD.MAVLINK_MSG_ID_LIF_FUSED_BOXES)
KEY = bytes(range(32))


def _parsed(frame: bytes):
    (msg,) = new_mavlink(255, 190).parse_buffer(frame)
    return msg


def _same(batch: codec.BoxesPart | None, single: codec.BoxesPart | None) -> bool:
    if batch is None or single is None:
        return batch is None and single is None
    return (batch.header == single.header and batch.fused == single.fused
            and batch.boxes_world.dtype == single.boxes_world.dtype == np.float64
            and np.array_equal(batch.boxes_world, single.boxes_world)
            and batch.scores.dtype == single.scores.dtype and np.array_equal(batch.scores, single.scores))


# a box payload field by field: mostly plausible (counts near 23, parts near their count, records that decode),
# with the edges that must be refused (count 24+, part >= count, bytes after the last record, zero sizes)
payloads = st.builds(
    lambda t, ox, oy, seq, n, pi, pc, rec, cut: (struct.pack("<QiiHBBB", t, ox, oy, seq, n, pi, pc)
                                                 + rec)[:cut],
    st.integers(0, 2**64 - 1), st.integers(-2**31, 2**31 - 1), st.integers(-2**31, 2**31 - 1),
    st.integers(0, 2**16 - 1), st.one_of(st.integers(0, 24), st.integers(0, 255)),
    st.integers(0, 4), st.integers(0, 4),
    st.one_of(st.binary(min_size=230, max_size=230),
              st.integers(0, 23).flatmap(lambda k: st.binary(min_size=10 * k, max_size=10 * k)
                                         .map(lambda b: b.ljust(230, b"\0")))),
    st.integers(0, 251))


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(BOX_IDS), payloads, st.integers(0, 255)), min_size=1, max_size=12))
def test_batch_decode_equals_the_per_message_decode(items) -> None:
    frames = [build_frame(msg_id, payload, sysid=sysid) for msg_id, payload, sysid in items]
    batch_counters, single_counters = codec.RejectCounters(), codec.RejectCounters()
    batch = codec.decode_box_frames(frames, batch_counters)
    single = [codec.decode_message(_parsed(f), single_counters) for f in frames]
    assert all(_same(b, s) for b, s in zip(batch, single, strict=True))
    assert batch_counters.rejects == single_counters.rejects and batch_counters.accepted == single_counters.accepted
    alone = [codec.decode_box_frames([f])[0] for f in frames]  # a frame decodes the same in any batch
    assert all(_same(b, a) for b, a in zip(batch, alone, strict=True))


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 60), st.integers(0, 2**31), st.booleans())
def test_encoded_frames_decode_to_what_was_sent(n: int, seed: int, fused: bool) -> None:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(-150, 150, (n, 2)) + [1000.0, -500.0], rng.uniform(-5, 5, n),
                             rng.uniform(0.1, 12, (n, 3)), rng.uniform(-np.pi, np.pi, n)])
    scores = rng.uniform(0, 1, n)
    encode = codec.encode_fused_boxes if fused else codec.encode_boxes_3d
    msgs = encode(boxes, scores, (1000.0, -500.0), 1_800_000_000_000_000, 7)
    frames = [bytes(m.pack(new_mavlink(3, 191))) for m in msgs]
    parts = codec.decode_box_frames(frames)
    assert all(p is not None and p.fused == fused and p.header.sender_sysid == 3 for p in parts)
    got = np.concatenate([p.boxes_world for p in parts]) if parts else np.zeros((0, 7))
    assert got.shape == (n, 7) and np.allclose(got[:, :3], boxes[:, :3], atol=0.011)
    assert all(_same(p, codec.decode_message(_parsed(f))) for p, f in zip(parts, frames, strict=True))


def test_the_payload_layout_is_the_generated_message_s() -> None:
    for msg_id in BOX_IDS:
        cls = MOD.mavlink_map[msg_id]
        assert cls.unpacker.format == "<QiiHBBB230B" and cls.unpacker.size == codec.BOX_PAYLOAD.itemsize
        assert list(codec.BOX_PAYLOAD.names) == cls.ordered_fieldnames


def test_frames_that_are_not_box_frames_are_refused_not_raised() -> None:
    status = bytes(codec.encode_node_status(codec.NodeStatus()).pack(new_mavlink(1, 191)))
    counters = codec.RejectCounters()
    assert codec.decode_box_frames([b"", b"\xfd\x01", status], counters) == [None, None, None]
    assert counters.rejects == {"not_a_message": 3}


# --- the signed link, a batch at a time ---------------------------------------------------------------------------

def _signed(sysid: int, k: int, key: bytes = KEY) -> list[bytes]:
    cap = CaptureTransport()
    link = SecureLink(cap, key, sysid, sysid, 191)
    boxes = np.tile([[1.0, 2.0, 0.8, 4.5, 1.8, 1.5, 0.1]], (30, 1))
    for m in codec.encode_fused_boxes(boxes, np.full(30, 0.5), (0.0, 0.0), 1_800_000_000_000_000 + k, k):
        link.send(m)
    link.send(codec.encode_node_status(codec.NodeStatus(frames_done=k)))
    return cap.sent


def test_a_batch_is_accepted_and_counted_as_one_datagram_at_a_time() -> None:
    good = [d for k in range(3) for s in (1, 2) for d in _signed(s, k)]
    forged = _signed(9, 0, key=bytes(32))
    unsigned = [bytes(codec.encode_node_status(codec.NodeStatus()).pack(new_mavlink(4, 191)))]
    batch = [(d, ("127.0.0.1", 5000 + i % 3)) for i, d in enumerate(good[:4] + forged + unsigned + good[4:]
                                                                      + good[:2] + [b"junk"])]
    one, one_budgets = SecureLink(CaptureTransport(), KEY, 250, 255, 190), SourceBudgets()
    expect = [m for d, src in batch for m in one.accept_datagram(d, src, one_budgets)]
    many = SecureLink(CaptureTransport(), KEY, 250, 255, 190)
    msgs, raw = many.accept_datagrams(batch, SourceBudgets(), frozenset(BOX_IDS))
    assert many.verifier.counters == one.verifier.counters
    assert many.verifier.counters["bad_signature"] == 3 and many.verifier.counters["replay"] == 2
    # the box frames come back as their bytes (for decode_box_frames), everything else parsed, in arrival order
    assert [f for f, _ in raw] == [bytes(m.get_msgbuf()) for m in expect if m.get_msgId() in BOX_IDS]
    assert [bytes(m.get_msgbuf()) for m, _ in msgs] == [bytes(m.get_msgbuf()) for m in expect
                                                         if m.get_msgId() not in BOX_IDS]


def _same_item(a, b) -> bool:
    if isinstance(a, codec.BoxesPart) or isinstance(b, codec.BoxesPart):
        return _same(a, b)
    return type(a) is type(b) and a.header == b.header and all(
        np.array_equal(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__ if f != "header")


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.tuples(st.sampled_from(BOX_IDS), payloads, st.integers(0, 255)),
                          st.tuples(st.just(MOD.MAVLINK_MSG_ID_LIF_CENTERS_2D),
                                    st.binary(min_size=0, max_size=200), st.integers(0, 255)),
                          st.tuples(st.just(MOD.MAVLINK_MSG_ID_HEARTBEAT), st.binary(min_size=9, max_size=9),
                                    st.integers(0, 255))),
                min_size=1, max_size=12))
def test_the_nodes_batched_receive_decodes_as_each_message_alone(items) -> None:
    """What a node's receive keeps of a batch of messages (:func:`codec.decode_accepted`, box records in one pass)
    is what :func:`codec.decode_message` keeps of each alone, in order, with the same reject and accept counts:
    refused boxes (bad counts, parts, trailing bytes, zero sizes) among centres and non-LIF messages."""
    msgs = [_parsed(build_frame(msg_id, payload, sysid=sysid)) for msg_id, payload, sysid in items]
    batch_rejects, single_rejects = codec.RejectCounters(), codec.RejectCounters()
    batch_other: dict[str, int] = {"non_lif": 0}
    got = codec.decode_accepted(msgs, batch_rejects, batch_other)
    want = [(m, d) for m in msgs if codec.is_lif_message(m) and (d := codec.decode_message(m, single_rejects))]
    assert [m for m, _ in got] == [m for m, _ in want]
    assert all(_same_item(a, b) for (_, a), (_, b) in zip(got, want, strict=True))
    assert batch_rejects.rejects == single_rejects.rejects and batch_rejects.accepted == single_rejects.accepted
    assert batch_other["non_lif"] == sum(not codec.is_lif_message(m) for m in msgs)
    if batch_rejects.total_rejects == 1:  # one refusal: worded as decode_message words it
        assert batch_rejects.last_detail == single_rejects.last_detail
