"""lifcore.mavlink.collector.PartCollector: parts of split frames in any order, duplicated, missing or garbage."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lifcore.mavlink.collector import ADDED, COMPLETED, DROP_REASONS, KEPT, FrameKey, PartCollector

T0 = 1_700_000_000_000_000


def key(sender: int = 2, dt_us: int = 0, seq: int = 0, channel: str = "") -> FrameKey:
    return FrameKey(sender, T0 + dt_us, seq, channel)


def test_a_frame_completes_on_its_last_part_whatever_the_order() -> None:
    c: PartCollector[str] = PartCollector()
    assert c.add(key(), "p2", 2, 3, T0) == ADDED
    assert c.add(key(), "p0", 0, 3, T0 + 5) == ADDED
    assert c.n_complete(2) == 0 and not c.get(key()).complete and c.get(key()).missing_parts == 1
    assert c.add(key(), "p1", 1, 3, T0 + 9) == COMPLETED
    f = c.get(key())
    assert f.complete and f.parts_of() == ["p0", "p1", "p2"] and c.n_complete(2) == 1
    assert (f.first_arrival_us, f.last_arrival_us) == (T0, T0 + 9)


def test_duplicates_disagreeing_counts_and_bad_indices_are_counted_not_kept() -> None:
    c: PartCollector[str] = PartCollector()
    assert c.add(key(), "a", 0, 2, T0) == ADDED
    assert c.add(key(), "a again", 0, 2, T0) == "duplicate"
    assert c.add(key(), "b", 1, 3, T0) == "inconsistent"  # part_count fixed by the first part
    for index, count in ((2, 2), (-1, 2), (0, 0), (0, 256), (1.0, 2), (True, 2)):
        assert c.add(key(), "x", index, count, T0) == "invalid"
    assert c.add(key(), "x", 1, 2, T0, stream="elsewhere") == "invalid"  # not a stream it was built for
    assert c.counters == Counter(duplicate=1, inconsistent=1, invalid=7)
    assert c.n_parts == 1 and c.get(key()).parts_of() == ["a"]


def test_streams_of_one_frame_complete_together() -> None:
    c: PartCollector[str] = PartCollector(streams=("boxes", "centres"))
    assert c.add(key(), "b0", 0, 1, T0, stream="boxes") == COMPLETED
    assert c.n_complete(2) == 1
    assert c.add(key(), "c0", 0, 2, T0, stream="centres") == ADDED  # a second kind: incomplete again
    assert c.n_complete(2) == 0 and c.get(key()).missing_parts == 1
    assert c.add(key(), "c1", 1, 2, T0, stream="centres") == COMPLETED
    f = c.get(key())
    assert f.parts_of("boxes") == ["b0"] and f.parts_of("centres") == ["c0", "c1"] and f.parts_of("") == []


def test_stale_parts_and_prune_follow_max_age() -> None:
    c: PartCollector[str] = PartCollector(max_age_us=1000)
    assert c.add(key(dt_us=-1001), "old", 0, 1, T0) == "stale"
    assert c.add(key(dt_us=-1000), "edge", 0, 1, T0) == COMPLETED
    assert c.add(key(seq=1), "new", 0, 1, T0) == COMPLETED
    assert c.prune(T0 + 1) == 1 and [f.key.frame_seq for f in c] == [1]
    assert c.n_complete(2) == 1 and len(c) == 1 and c.counters == Counter(stale=1)
    assert PartCollector().prune(T0 * 2) == 0  # no age limit: nothing is too old


def test_a_flooding_sender_evicts_only_its_own_oldest_frames() -> None:
    c: PartCollector[str] = PartCollector(max_frames=4)
    assert c.add(key(sender=3), "keep", 0, 2, T0) == ADDED
    assert c.add(key(sender=4, channel="request"), "keep too", 0, 1, T0) == COMPLETED
    outcomes = [c.add(key(sender=2, dt_us=k, seq=k), "flood", 0, 1, T0) for k in range(10)]
    assert len(c) == 4 and c.counters == Counter(evicted=8)
    assert [f.key.frame_seq for f in c.frames(2)] == [8, 9]  # the flooder's newest
    assert c.senders() == [2, 3, 4] and c.n_complete(2) == 2
    assert outcomes[:2] == [COMPLETED, COMPLETED] and set(outcomes[2:]) == {COMPLETED}
    # a new frame that is itself the oldest of the largest sender is the one dropped
    assert c.add(key(sender=2, dt_us=-5, seq=99), "older", 0, 1, T0) == "evicted"
    assert c.counters["evicted"] == 9 and len(c) == 4


def test_pop_hands_a_frame_back() -> None:
    c: PartCollector[str] = PartCollector()
    c.add(key(), "a", 0, 1, T0)
    f = c.pop(key())
    assert f is not None and f.parts_of() == ["a"] and len(c) == 0 and c.n_complete(2) == 0 and c.n_parts == 0
    assert c.pop(key()) is None and c.counters == Counter()


def test_bad_parameters_are_refused() -> None:
    for kwargs in ({"max_frames": 0}, {"max_age_us": -1}, {"streams": ()}):
        with pytest.raises(ValueError):
            PartCollector(**kwargs)


# --- properties ------------------------------------------------------------------------------------------------------

GARBAGE = st.one_of(st.none(), st.text(max_size=3), st.floats(), st.tuples(st.integers(), st.integers()),
                    st.builds(FrameKey, st.integers(-2, 300), st.integers(-5, 2**64 + 5), st.integers(-1, 70_000),
                          st.sampled_from(["", "request"])),
                    st.builds(FrameKey, st.floats(), st.just(T0), st.just(0), st.none()))

EVENTS = st.lists(st.one_of(
    # (sender, capture offset, seq, channel, part_index, part_count, stream, arrival offset): mostly sane, some not
    st.tuples(st.integers(1, 5), st.integers(-3, 3), st.integers(0, 3), st.sampled_from(["", "request"]),
              st.integers(0, 3), st.integers(1, 3), st.sampled_from(["a", "b"]), st.integers(0, 10)),
    st.tuples(GARBAGE, st.just(0), st.just(0), st.just(""), st.one_of(st.integers(-300, 300), st.floats(), st.none()),
              st.one_of(st.integers(-300, 300), st.text(max_size=2)), st.sampled_from(["a", "c", 7]),
              st.one_of(st.integers(0, 10), st.just("now")))), max_size=120)


def _add(c: PartCollector, ev: tuple) -> str:
    sender, dt, seq, channel, index, count, stream, arrival = ev
    k = FrameKey(sender, T0 + dt * 1000, seq, channel) if isinstance(sender, int) else sender
    now = T0 + arrival * 1000 if isinstance(arrival, int) else arrival
    return c.add(k, (dt, seq, index), index, count, now, stream=stream)


@settings(max_examples=200, deadline=None)
@given(EVENTS, st.integers(1, 12))
def test_any_order_duplicates_missing_and_garbage_never_raise_and_account_for_every_part(events, max_frames) -> None:
    c: PartCollector = PartCollector(max_frames=max_frames, streams=("a", "b"))
    kept = 0
    completed = Counter()
    for ev in events:
        out = _add(c, ev)
        assert out in (*KEPT, *DROP_REASONS)
        kept += out in KEPT
        if out == COMPLETED:
            completed[ev[0]] += 1
        assert len(c) <= max_frames and c.n_parts <= max_frames * 2 * 255
        for s in c.senders():  # the O(1) count agrees with the frames held
            assert c.n_complete(s) == sum(f.complete for f in c.frames(s))
    # every part handed in is held, or was counted exactly once (at once, or later when evicted)
    assert c.n_parts + sum(c.counters.values()) == len(events)
    assert kept - c.counters["evicted"] <= c.n_parts
    for f in c:
        assert f.n_parts == sum(len(f.parts_of(s)) for s in ("a", "b"))
        assert f.missing_parts == sum(f.part_counts.values()) - f.n_parts >= 0
        assert all(p[2] == i for s in ("a", "b") for i, p in
                   zip(sorted(k for st_, k in f.parts if st_ == s), f.parts_of(s), strict=True))  # part order


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 3), st.integers(0, 2), st.integers(1, 4)), min_size=1, max_size=8),
       st.randoms(use_true_random=False), st.floats(0.0, 1.0), st.floats(0.0, 0.5))
def test_what_arrives_is_what_was_sent_whatever_the_order(frames, rnd, loss, dup) -> None:
    """Frames (sender, seq, part_count) sent as parts, shuffled, some lost, some repeated: each frame held has
    exactly the parts that arrived, in part order; it completed once iff none was lost."""
    sent = {FrameKey(s, T0, q): n for s, q, n in frames}  # the same (sender, seq) twice: one frame
    parts = [(k, i, n) for k, n in sent.items() for i in range(n)]
    arrived = [p for p in parts if rnd.random() >= loss]
    stream = arrived + [p for p in arrived if rnd.random() < dup]
    rnd.shuffle(stream)
    c: PartCollector = PartCollector()
    outcomes = Counter(c.add(k, (k, i), i, n, T0) for k, i, n in stream)
    assert outcomes["duplicate"] == len(stream) - len(arrived) and outcomes[ADDED] + outcomes[COMPLETED] == len(arrived)
    got = {k: [i for i in range(sent[k]) if (k, i, sent[k]) in arrived] for k in sent}
    for k, idx in got.items():
        f = c.get(k)
        if not idx:
            assert f is None
            continue
        assert f.parts_of() == [(k, i) for i in idx] and f.missing_parts == sent[k] - len(idx)
        assert f.complete == (len(idx) == sent[k])
    assert outcomes[COMPLETED] == sum(len(idx) == sent[k] for k, idx in got.items())
    assert np.all([c.n_complete(s) == sum(f.complete for f in c.frames(s)) for s in c.senders()])
