"""edge.inbox.PeerInbox: what a node keeps of its peers' messages (decoded from real signed MAVLink frames)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.inbox import PeerData, PeerInbox
from lifcore.mavlink import codec
from lifcore.mavlink.bindings import new_mavlink

KEY = bytes(range(32))
OWN = 1
T0 = 50_000_000  # µs on the swarm clock


def wire(msgs: list, sysid: int) -> list:
    """Pack on a signed link of ``sysid`` and decode with a fresh receiver."""
    tx = new_mavlink(sysid, 191)
    tx.signing.secret_key, tx.signing.link_id, tx.signing.sign_outgoing = KEY, 0, True
    tx.signing.timestamp = 1
    rx = codec.LifPacketDecoder()
    out = []
    for m in msgs:
        out += rx.feed(m.pack(tx))
    assert rx.counters.total_rejects == 0
    return out


def frame_items(sysid: int, t_us: int, seq: int, n_boxes: int = 3, n_centres: int = 2, seed: int = 0,
                origin: tuple[float, float] = (100.0, 200.0), fused: bool = False) -> list:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(-90, 90, (n_boxes, 2)) + origin, np.full(n_boxes, 0.8), np.full(n_boxes, 4.5),
                             np.full(n_boxes, 1.9), np.full(n_boxes, 1.6), rng.uniform(-3, 3, n_boxes)])  # world
    scores = rng.uniform(0.3, 1.0, n_boxes)
    if fused:
        msgs = codec.encode_fused_boxes(boxes, scores, origin, t_us, seq)
    else:
        centres = rng.uniform(-90, 90, (n_centres, 2)) + origin
        msgs = codec.encode_frame(boxes, scores, centres, rng.uniform(0.3, 1, n_centres), origin, t_us, seq)
    return wire(msgs, sysid)


def request_item(sysid: int, t_us: int, seq: int, fill: bool = True) -> codec.UncertaintyRequest:
    msg = codec.encode_uncertainty_request(np.full((32, 32), fill), 6.4, (0.0, 0.0), t_us, seq)
    (item,) = wire([msg], sysid)
    return item


def status_item(sysid: int) -> codec.NodeStatus:
    (item,) = wire([codec.encode_node_status(codec.NodeStatus(frames_done=3))], sysid)
    return item


def add_all(inbox: PeerInbox, items: list, now: int) -> list[bool]:
    return [inbox.add(i, now) for i in items]


def test_frame_kept_and_collected() -> None:
    inbox = PeerInbox(OWN)
    items = frame_items(2, T0, 7, n_boxes=30, n_centres=60)
    assert all(add_all(inbox, items, T0 + 30_000))
    data = inbox.collect(T0 + 10_000, 50_000)
    assert isinstance(data, PeerData) and data.peers == (2,)
    assert data.boxes_world.shape == (30, 7) and data.box_scores.shape == (30,)
    assert data.centres_xy_world_m.shape == (60, 2) and data.centre_confidences.shape == (60,)
    assert data.counts == {2: (30, 60)} and data.t_capture_us == {2: T0} and data.arrival_us == {2: T0 + 30_000}
    assert data.missing_parts == {2: 0} and not data.empty
    assert inbox.accepted["boxes_3d"] == 2 and inbox.accepted["centers_2d"] == 2
    assert inbox.collect(T0 + 200_000, 50_000).empty  # nothing within tolerance


def test_duplicates_ignored() -> None:
    inbox = PeerInbox(OWN)
    items = frame_items(2, T0, 7)
    assert all(add_all(inbox, items, T0))
    again = frame_items(2, T0, 7)  # the radio repeats the same packets (new decoded objects)
    assert not any(add_all(inbox, again, T0 + 1000))
    assert inbox.counters["duplicate"] == len(items)
    req = request_item(3, T0, 1)
    assert inbox.add(req, T0) and not inbox.add(req, T0)
    assert inbox.counters["duplicate"] == len(items) + 1
    assert inbox.collect(T0, 1000).counts == {2: (3, 2)}


def test_stale_and_future_dropped_and_counted() -> None:
    inbox = PeerInbox(OWN, max_age_us=1_000_000, max_future_us=200_000)
    now = T0 + 2_000_000
    (stale,) = frame_items(2, now - 1_000_001, 1, n_centres=0)
    (future,) = frame_items(2, now + 200_001, 2, n_centres=0)
    (edge_old,) = frame_items(2, now - 1_000_000, 3, n_centres=0)
    (edge_new,) = frame_items(2, now + 200_000, 4, n_centres=0)
    assert not inbox.add(stale, now) and not inbox.add(future, now)
    assert not inbox.add(request_item(2, now - 5_000_000, 1), now)
    assert inbox.add(edge_old, now) and inbox.add(edge_new, now)
    assert inbox.counters["stale"] == 2 and inbox.counters["future"] == 1


def test_own_echo_ignored() -> None:
    inbox = PeerInbox(OWN)
    assert not any(add_all(inbox, frame_items(OWN, T0, 1) + [request_item(OWN, T0, 1), status_item(OWN)], T0))
    assert inbox.counters["own"] == 4 and len(inbox) == 0
    assert inbox.collect(T0, 10**6).empty and inbox.requests_for(T0, 10**6) == []
    assert inbox.peers_heard(T0) == 0


def test_one_frame_per_peer_closest_in_time() -> None:
    inbox = PeerInbox(OWN)
    for seq, t in enumerate((T0, T0 + 100_000, T0 + 300_000)):
        add_all(inbox, frame_items(2, t, seq, n_boxes=seq + 1, n_centres=0, seed=seq), T0 + 300_000)
    add_all(inbox, frame_items(4, T0 + 240_000, 0, n_boxes=5, n_centres=4, seed=9), T0 + 300_000)
    data = inbox.collect(T0 + 250_000, 100_000)
    assert data.peers == (2, 4)
    assert data.t_capture_us == {2: T0 + 300_000, 4: T0 + 240_000}
    assert data.counts == {2: (3, 0), 4: (5, 4)}
    (expected,) = frame_items(2, T0 + 300_000, 2, n_boxes=3, n_centres=0, seed=2)
    np.testing.assert_array_equal(data.boxes_world[:3], expected.boxes_world)
    data = inbox.collect(T0 + 60_000, 100_000)  # T0 + 100 000 is closer than T0
    assert data.peers == (2,) and data.t_capture_us == {2: T0 + 100_000}


def test_missing_part_still_yields_other_parts() -> None:
    inbox = PeerInbox(OWN)
    items = frame_items(2, T0, 5, n_boxes=30, n_centres=60)  # 2 box parts (23 + 7), 2 centre parts (52 + 8)
    boxes = [i for i in items if isinstance(i, codec.BoxesPart)]
    centres = [i for i in items if isinstance(i, codec.CentersPart)]
    assert [len(p.scores) for p in boxes] == [23, 7]
    inbox.add(boxes[1], T0)
    inbox.add(centres[0], T0)
    data = inbox.collect(T0, 0)
    assert data.counts == {2: (7, 52)} and data.missing_parts == {2: 2}
    np.testing.assert_array_equal(data.boxes_world, boxes[1].boxes_world)
    np.testing.assert_array_equal(data.centres_xy_world_m, centres[0].centres_xy_world_m)


def test_empty_frame_counts_as_heard_without_records() -> None:
    inbox = PeerInbox(OWN)
    (empty,) = frame_items(2, T0, 1, n_boxes=0, n_centres=0)
    assert inbox.add(empty, T0)
    data = inbox.collect(T0, 0)
    assert data.peers == (2,) and data.counts == {2: (0, 0)} and data.empty


def test_fused_boxes_ignored() -> None:
    inbox = PeerInbox(OWN)
    items = frame_items(2, T0, 1, n_boxes=30, fused=True)
    assert all(isinstance(i, codec.BoxesPart) and i.fused for i in items)
    assert not any(add_all(inbox, items, T0))
    assert inbox.counters["fused_for_gcs"] == 2 and inbox.collect(T0, 10**6).empty


def test_node_status_counts_for_peers_heard() -> None:
    inbox = PeerInbox(OWN)
    assert inbox.add(status_item(5), T0)
    assert inbox.status_of(5) is not None and inbox.status_of(5).frames_done == 3
    add_all(inbox, frame_items(2, T0, 1), T0 + 500_000)
    assert inbox.add(request_item(3, T0 + 1_500_000, 1), T0 + 1_500_000)
    assert inbox.peers_heard(T0 + 1_500_000) == 3
    assert inbox.peers_heard(T0 + 2_200_000) == 2  # peer 5's status is older than the 2 s window
    assert inbox.peers_heard(T0 + 2_200_000, window_us=1_000_000) == 1
    inbox.prune(T0 + 3_000_000)
    assert inbox.status_of(5) is None and len(inbox) == 0


def test_requests_for_latest_within_tolerance() -> None:
    inbox = PeerInbox(OWN)
    now = T0 + 100_000
    for seq, t in enumerate((T0 - 60_000, T0 - 10_000, T0 + 20_000, T0 + 90_000)):
        assert inbox.add(request_item(2, t, seq), now)
    assert inbox.add(request_item(4, T0 - 40_000, 0, fill=False), now)
    got = inbox.requests_for(T0, 50_000)
    assert [(r.sender_sysid, r.t_capture_us) for r in got] == [(2, T0 + 20_000), (4, T0 - 40_000)]
    assert not got[1].mask.any()
    assert inbox.requests_for(T0 + 500_000, 50_000) == []


def test_prune_forgets_old() -> None:
    inbox = PeerInbox(OWN, max_age_us=1_000_000)
    add_all(inbox, frame_items(2, T0, 1) + [request_item(2, T0, 1)], T0)
    add_all(inbox, frame_items(3, T0 + 800_000, 1), T0 + 800_000)
    inbox.prune(T0 + 1_500_000)
    assert len(inbox) == 1 and inbox.collect(T0 + 800_000, 10**7).peers == (3,)
    assert inbox.requests_for(T0, 10**7) == []


def test_garbage_never_raises() -> None:
    inbox = PeerInbox(OWN)
    bad_header = codec.PartHeader(2, -5, 1, 0, 1, (0.0, 0.0))
    for junk in (None, "LIF", 3, b"\xfd", object(), codec.BoxesPart(bad_header, np.zeros((1, 7)), np.zeros(1)),
                 codec.BoxesPart(codec.PartHeader(2, T0, 1, 0, 1, (0.0, 0.0)), np.zeros((2, 5)), np.zeros(2))):
        assert inbox.add(junk, T0) is False
    assert inbox.counters["invalid"] == 7
    (no_sender,) = frame_items(2, T0, 1, n_centres=0)
    orphan = codec.BoxesPart(codec.PartHeader(0, T0, 1, 0, 1, (0.0, 0.0)), no_sender.boxes_world, no_sender.scores)
    assert not inbox.add(orphan, T0) and inbox.counters["no_sender"] == 1


def test_parts_disagreeing_on_part_count_or_out_of_range_are_counted() -> None:
    inbox = PeerInbox(OWN)
    (template,) = frame_items(2, T0, 0, n_centres=0)

    def part(index: int, count: int) -> codec.BoxesPart:
        return codec.BoxesPart(codec.PartHeader(2, T0, 4, index, count, (0.0, 0.0)), template.boxes_world,
                               template.scores)

    assert inbox.add(part(0, 2), T0)
    assert not inbox.add(part(1, 3), T0)  # the frame's first box part said 2 parts
    assert not inbox.add(part(2, 2), T0) and not inbox.add(part(0, 0), T0)
    assert inbox.counters == {"inconsistent": 1, "invalid": 2}
    assert inbox.collect(T0, 0).missing_parts == {2: 1}


def test_memory_bound_under_a_flood() -> None:
    rng = np.random.default_rng(0)
    inbox = PeerInbox(OWN, max_frames=64)
    # a few real decoded templates, re-headed at random (decoding 10k frames would only test the codec)
    (boxes,) = frame_items(2, T0, 0, n_boxes=5, n_centres=0)
    (centres,) = frame_items(2, T0, 0, n_boxes=0, n_centres=5)[1:] or frame_items(2, T0, 0, 0, 5)
    req = request_item(2, T0, 0)
    now = T0
    item: object = None
    for _ in range(10_000):
        now += int(rng.integers(0, 2_000))
        if rng.random() < 0.1:  # the radio repeats the last packet
            inbox.add(item, now)
            continue
        sender = int(rng.integers(0, 12))
        t = now + int(rng.integers(-1_200_000, 300_000))
        seq = int(rng.integers(0, 50))
        part = int(rng.integers(0, 3))
        kind = int(rng.integers(0, 5))
        if kind == 0:
            item = codec.BoxesPart(codec.PartHeader(sender, t, seq, part, 3, (0.0, 0.0)), boxes.boxes_world,
                                   boxes.scores, fused=bool(rng.random() < 0.1))
        elif kind == 1:
            item = codec.CentersPart(codec.PartHeader(sender, t, seq, part, 3, (0.0, 0.0)),
                                     centres.centres_xy_world_m, centres.confidences)
        elif kind == 2:
            item = codec.UncertaintyRequest(sender, t, seq, (0.0, 0.0), 6.4, req.mask, 0.5)
        elif kind == 3:
            item = codec.NodeStatus(sender_sysid=sender)
        else:
            item = None
        inbox.add(item, now)
        assert len(inbox) <= 64
        assert inbox.n_items <= 64 * 510
    total = sum(inbox.accepted.values()) + sum(inbox.counters.values())
    assert total >= 10_000  # every item is either kept or counted (evictions count the parts they drop)
    assert inbox.counters["evicted"] > 0 and inbox.counters["stale"] > 0 and inbox.counters["future"] > 0
    assert inbox.counters["own"] > 0 and inbox.counters["invalid"] > 0 and inbox.counters["duplicate"] > 0
    data = inbox.collect(now, 100_000)
    assert len(data.boxes_world) == len(data.box_scores) and len(data.peers) <= 11


def test_flooding_peer_does_not_evict_the_others() -> None:
    inbox = PeerInbox(OWN, max_frames=16)
    add_all(inbox, frame_items(3, T0, 1), T0)
    assert inbox.add(request_item(4, T0, 1), T0)
    (template,) = frame_items(2, T0, 0, n_centres=0)
    for seq in range(1000):  # peer 2 floods distinct frames
        h = codec.PartHeader(2, T0 + seq, seq % 65536, 0, 1, (0.0, 0.0))
        inbox.add(codec.BoxesPart(h, template.boxes_world, template.scores), T0 + 1000)
    assert len(inbox) == 16 and inbox.counters["evicted"] > 900
    assert inbox.collect(T0, 0).peers == (3,)  # peer 3's frame survived; peer 2's oldest went first
    assert [r.sender_sysid for r in inbox.requests_for(T0, 0)] == [4]


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 6), st.integers(-1_500_000, 400_000), st.integers(0, 4),
                          st.integers(0, 2), st.booleans()), max_size=200),
       st.integers(1, 20))
def test_bound_and_accounting_hypothesis(events: list[tuple[int, int, int, int, bool]], max_frames: int) -> None:
    inbox = PeerInbox(OWN, max_frames=max_frames)
    (template,) = frame_items(2, T0, 0, n_boxes=2, n_centres=0)
    kept = 0
    for sender, dt, seq, part, is_box in events:
        h = codec.PartHeader(sender, T0 + dt, seq, part, 3, (0.0, 0.0))
        item = (codec.BoxesPart(h, template.boxes_world, template.scores) if is_box
                else codec.CentersPart(h, template.boxes_world[:, :2], template.scores))
        kept += inbox.add(item, T0)
        assert len(inbox) <= max_frames
    assert kept == sum(inbox.accepted.values())
    # every item given is held now, or was evicted later, or was dropped for its own reason (nothing is pruned here)
    assert inbox.n_items + sum(inbox.counters.values()) == len(events)
