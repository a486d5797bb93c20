"""The station's batched receive (one verify pass, the box frames decoded together, a batch's parts placed in
slots with the slot of the last part tried first) does exactly what receiving the same datagrams one at a time
does: on random mixes of genuine, duplicated, inconsistent, late, corrupted, forged, replayed and junk datagrams
over instants whose capture times fall into overlapping slots, the counters, rejects, budgets, slots, their
message rows and the UAVs' link state are the same."""

from __future__ import annotations

import random

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.station import GroundStation
from lifcore.mavlink import codec
from lifcore.mavlink.admission import Budget, SourceBudgets
from lifcore.mavlink.secure_link import SecureLink
from lifcore.mavlink.transport import CaptureTransport

KEY = bytes(range(32))
T0 = 1_800_000_000_000_000


def _instants(seed: int) -> list[list[tuple[bytes, tuple[str, int] | None]]]:
    """Per instant the datagrams of 8 UAVs (one with a wrong key), shuffled, with the trouble the radio and an
    attacker bring."""
    rng = random.Random(seed)
    nrng = np.random.default_rng(seed)
    uavs = []
    for u in range(8):
        sink = CaptureTransport()
        uavs.append((sink, SecureLink(sink, KEY if u else bytes(32), u, 1 + u % 6, 191, clock=lambda: T0 / 1e6)))
    sent: list[bytes] = []
    out = []
    for k in range(6):
        batch: list[tuple[bytes, tuple[str, int] | None]] = []
        for u, (sink, link) in enumerate(uavs):
            sink.sent.clear()
            n = rng.choice([0, 5, 30])
            b = np.column_stack([nrng.uniform(-40, 40, (n, 2)), nrng.uniform(0, 3, n), nrng.uniform(0.5, 5, (n, 3)),
                                 nrng.uniform(-3, 3, n)])
            # capture times 0-40 ms apart around the instant, some a whole instant or three late
            t = T0 + (k - rng.choice([0, 0, 0, 1, 3])) * 100_000 + rng.choice([0, 0, 15_000, 40_000])
            for m in codec.encode_fused_boxes(b, nrng.uniform(0, 1, n), (3.0 * u, -1.0 * u), t, k % 4):
                if rng.random() < 0.15:
                    m.part_count = rng.choice([0, 1, 4])  # refused by the decoder, or inconsistent in the slot
                link.send(m)
                if rng.random() < 0.2:
                    link.send(m)  # a duplicate part, signed again
            if rng.random() < 0.3:
                link.send(codec.encode_node_status(codec.NodeStatus(frames_done=k)))
            for d in sink.sent:
                r = rng.random()
                if r < 0.05:
                    i = rng.randrange(len(d))
                    d = d[:i] + bytes([d[i] ^ 1 << rng.randrange(8)]) + d[i + 1:]  # CRC, signature, length...
                elif r < 0.08:
                    d = d[:rng.randrange(len(d))]
                batch.append((d, ("10.0.0.1", 5000 + u)))
            if len(sink.sent) > 1 and rng.random() < 0.3:
                batch.append((sink.sent[0] + sink.sent[-1], ("10.0.0.1", 5000 + u)))  # two frames, a replay first
            sent += sink.sent
        for _ in range(rng.randrange(3)):
            batch.append((rng.choice(sent), ("10.0.0.9", 6000)))
            batch.append((bytes(rng.randrange(256) for _ in range(rng.randrange(40))), None))
        rng.shuffle(batch)
        out.append(batch)
    return out


def _station() -> GroundStation:
    link = SecureLink(CaptureTransport(), KEY, 250, 255, 190, clock=lambda: T0 / 1e6)
    station = GroundStation(link, None, clock_us=lambda: T0 + 10**9, match_tolerance_ms=30)
    # no refill, small budgets: the sources that never verify run out
    station.budgets = SourceBudgets(unverified=Budget(1.0, 3.0), unverified_total=Budget(1.0, 12.0), clock=lambda: 0.0)
    return station


def _state(station: GroundStation) -> tuple:
    slots = [(s.t_us, s.n_rx, s.captured, [vars(r) for r in s.rows()],
              [(f.key, f.part_counts, [(n, p.header) for n, p, _ in f.parts.values()]) for f in s.frames],
              dict(s.frames.counters)) for s in station.slots]
    # a batch's parsed messages (statuses) are used before its box frames: the same receptions, in another order
    uavs = {k: (sorted(u.rx_times), u.seqs, u.xy, u.prev_xy, u.heading_rad, u.status) for k, u in station.uavs.items()}
    v = station.link.verifier
    return (dict(station.counters), station.decode_rejects.as_dict(), station.decode_rejects.last_detail,
            v.counters, v.stream_timestamps, station.budgets._verified, station.budgets._unverified,
            [vars(r) for r in station.statuses], slots, uavs)


def _receive_both_ways(seed: int) -> GroundStation:
    rng = random.Random(seed)
    batched, single = _station(), _station()
    for k, batch in enumerate(_instants(seed)):
        cut = rng.randrange(len(batch) + 1)  # what one wake-up read: any split
        batched.receive_batch(batch[:cut])
        batched.receive_batch(batch[cut:])
        for data, source in batch:
            single.receive(data, source)
        assert _state(batched) == _state(single)
        if k % 2:
            batched.close_due(force=True)
            single.close_due(force=True)
    return batched


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_a_batch_is_received_as_its_datagrams_one_at_a_time(seed: int) -> None:
    _receive_both_ways(seed)


def test_the_mixes_hold_every_kind_of_trouble() -> None:
    station = _receive_both_ways(1)
    c, link = station.counters, station.link.verifier.counters
    assert min(c["fused_parts"], c["late"], c["duplicate_parts"], c["inconsistent_parts"], c["status"]) > 0, c
    assert min(link[r] for r in ("bad_signature", "replay", "crc", "malformed", "over_budget")) > 0, link
    assert sum(station.decode_rejects.rejects.values()) > 0
