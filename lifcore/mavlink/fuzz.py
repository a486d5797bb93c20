"""Fuzz the LIF receive path (:class:`~lifcore.mavlink.codec.LifPacketDecoder`) with random and mutated frames.

    python -m lifcore.mavlink.fuzz --cases 100000 [--seed 0]
    lif mavlink fuzz --cases 100000

Every case is one datagram fed to one long-lived decoder (its state carries over, as on a
real link). A case is *accounted for* when it produced a LIF result, a counted reject with a
reason, or a non-LIF message of the dialect; a *crash* is an exception escaping ``feed``.
Both must be zero. Mutations of valid frames: bit flips, truncation, extension, wrong length
byte, and -- to get past the CRC into the LIF decoders -- payload edits, bad record counts,
bad part numbers, short/long payloads and swapped message ids with a recomputed CRC.
"""

from __future__ import annotations

import argparse
import random
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lifcore.mavlink import codec
from lifcore.mavlink.bindings import mavlink_module, new_mavlink

V2_MAGIC = 0xFD
V2_HEADER_B = 10


@dataclass
class FuzzReport:
    """Outcome of a fuzz run."""

    cases: int = 0
    accepted: int = 0  # cases that yielded at least one LIF result
    rejected: int = 0  # cases that counted at least one reject
    other: int = 0  # cases that yielded a non-LIF message of the dialect
    crashes: int = 0  # exceptions that escaped the decoder (must be 0)
    unaccounted: int = 0  # cases with no result, no reject and no message (must be 0)
    valid_rejected: int = 0  # unmodified valid frames that were not accepted (must be 0)
    seconds: float = 0.0
    mutations: Counter[str] = field(default_factory=Counter)
    reasons: Counter[str] = field(default_factory=Counter)
    first_crash: str = ""


def build_frame(msg_id: int, payload: bytes, sysid: int = 1, compid: int = 191, seq: int = 0,
                crc_extra: int | None = None) -> bytes:
    """An unsigned MAVLink 2 frame with a correct CRC around any payload (up to 255 bytes)."""
    mod = mavlink_module()
    if crc_extra is None:
        cls = mod.mavlink_map.get(msg_id)
        crc_extra = cls.crc_extra if cls is not None else 0
    header = struct.pack("<BBBBBBB", V2_MAGIC, len(payload), 0, 0, seq & 0xFF, sysid, compid)
    header += struct.pack("<I", msg_id)[:3]
    crc = mod.x25crc(header[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


def _payload(frame: bytes) -> tuple[int, bytes]:
    msg_id = int.from_bytes(frame[7:10], "little")
    return msg_id, frame[V2_HEADER_B:V2_HEADER_B + frame[1]]


def valid_frames(rng: np.random.Generator, n: int = 64) -> list[bytes]:
    """A pool of valid LIF frames of every kind, signed and unsigned, from random content."""
    key = bytes(range(32))
    frames = []
    for i in range(n):
        mav = new_mavlink(int(rng.integers(1, 255)), 191)
        if i % 2:
            mav.signing.secret_key = key
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = 1 + i
        kind = i % 5
        k = int(rng.integers(0, 60))
        origin = tuple(rng.uniform(-1e4, 1e4, 2))
        t_us = int(rng.integers(0, 2**63))
        seq = int(rng.integers(0, 65536))
        if kind in (0, 1):
            boxes = np.column_stack([rng.uniform(-150, 150, (k, 2)) + origin, rng.uniform(-5, 5, k),
                                     rng.uniform(0.5, 12, (k, 3)), rng.uniform(-4, 4, k)])  # world frame
            msgs = codec.encode_boxes(boxes, rng.uniform(0, 1, k), origin, t_us, seq, fused=kind == 1)
        elif kind == 2:
            centers = rng.uniform(-150, 150, (k, 2)) + origin
            msgs = codec.encode_centers_2d(centers, rng.uniform(0, 1, k), origin, t_us, seq)
        elif kind == 3:
            shape = (int(rng.integers(1, 40)), int(rng.integers(1, 40)))
            msgs = [codec.encode_uncertainty_request(rng.random(shape) < rng.random(), 6.4, origin, t_us, seq)]
        else:
            msgs = [codec.encode_node_status(codec.NodeStatus(
                uptime_ms=int(rng.integers(0, 2**40)), bytes_in=int(rng.integers(0, 2**32)),
                frame_rate_hz=float(rng.uniform(0, 30)), rejects_bad_crc=int(rng.integers(0, 1000))))]
        frames.extend(m.pack(mav) for m in msgs)
    return frames


# --- mutations: (rng, frame, pool) -> datagram --------------------------------------------------------------------

def _bitflip(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    b = bytearray(f)
    for _i in range(r.randint(1, 8)):
        b[r.randrange(len(b))] ^= 1 << r.randrange(8)
    return bytes(b)


def _truncate(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    return f[:r.randrange(len(f))]


def _extend(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    return f + r.randbytes(r.randint(1, 64))


def _wrong_length(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    b = bytearray(f)
    b[1] = r.randrange(256)
    return bytes(b)


def _random_bytes(r: random.Random, _f: bytes, _: list[bytes]) -> bytes:
    return r.randbytes(r.randint(0, 300))


def _random_after_magic(r: random.Random, _f: bytes, _: list[bytes]) -> bytes:
    return bytes([V2_MAGIC]) + r.randbytes(r.randint(0, 300))


def _recrc_payload_edit(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    msg_id, p = _payload(f)
    b = bytearray(p)
    for _i in range(r.randint(1, 6)):
        if b:
            b[r.randrange(len(b))] = r.randrange(256)
    return build_frame(msg_id, bytes(b), sysid=f[5])


def _recrc_bad_count(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    # header offsets (wire order): boxes/centres count at 18, part_index 19, part_count 20
    msg_id, p = _payload(f)
    b = bytearray(p.ljust(21, b"\0"))
    b[18] = r.choice([r.randrange(256), 24, 53, 255, max(0, b[18] + 1)])
    return build_frame(msg_id, bytes(b), sysid=f[5])


def _recrc_bad_part(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    msg_id, p = _payload(f)
    b = bytearray(p.ljust(21, b"\0"))
    b[19], b[20] = r.randrange(256), r.choice([0, r.randrange(256)])
    return build_frame(msg_id, bytes(b), sysid=f[5])


def _recrc_short_payload(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    msg_id, p = _payload(f)
    return build_frame(msg_id, p[:r.randrange(max(1, len(p)))], sysid=f[5])


def _recrc_long_payload(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    msg_id, p = _payload(f)
    padded = p + r.randbytes(r.randint(1, 255))
    return build_frame(msg_id, padded[:255], sysid=f[5])


def _recrc_swap_id(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    _, p = _payload(f)
    return build_frame(r.randint(60100, 60104), p, sysid=f[5])


def _recrc_unknown_id(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    _, p = _payload(f)
    return build_frame(r.choice([60105, 60200, 2**24 - 1, r.randrange(2**24)]), p, sysid=f[5], crc_extra=0)


def _recrc_common_id(r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    _, p = _payload(f)  # a LIF payload under a common.xml id: must come back as a non-LIF message or a reject
    return build_frame(r.choice([0, 1, 30, 33, 111]), p[:r.randint(1, len(p))], sysid=f[5])


def _concat(r: random.Random, f: bytes, pool: list[bytes]) -> bytes:
    return f + _bitflip(r, r.choice(pool), pool)


def _valid(_r: random.Random, f: bytes, _: list[bytes]) -> bytes:
    return f


MUTATIONS: dict[str, Callable[[random.Random, bytes, list[bytes]], bytes]] = {
    "valid": _valid, "bitflip": _bitflip, "truncate": _truncate, "extend": _extend, "wrong_length": _wrong_length,
    "random_bytes": _random_bytes, "random_after_magic": _random_after_magic,
    "recrc_payload_edit": _recrc_payload_edit, "recrc_bad_count": _recrc_bad_count,
    "recrc_bad_part": _recrc_bad_part, "recrc_short_payload": _recrc_short_payload,
    "recrc_long_payload": _recrc_long_payload, "recrc_swap_id": _recrc_swap_id,
    "recrc_unknown_id": _recrc_unknown_id, "recrc_common_id": _recrc_common_id, "concat": _concat,
}


def feed_case(decoder: codec.LifPacketDecoder, datagram: bytes, report: FuzzReport, mutation: str) -> None:
    """Feed one datagram and account for it in ``report``."""
    before_acc = sum(decoder.counters.accepted.values())
    before_rej = decoder.counters.total_rejects
    before_other = decoder.n_other
    report.cases += 1
    report.mutations[mutation] += 1
    try:
        decoder.feed(datagram)
    except Exception as exc:  # the thing this fuzzer looks for
        report.crashes += 1
        if not report.first_crash:
            report.first_crash = f"{mutation}: {type(exc).__name__}: {exc} on {datagram.hex()}"
        return
    acc = sum(decoder.counters.accepted.values()) > before_acc
    rej = decoder.counters.total_rejects > before_rej
    other = decoder.n_other > before_other
    report.accepted += acc
    report.rejected += rej
    report.other += other
    if not (acc or rej or other):
        report.unaccounted += 1
    if mutation == "valid" and (not acc or rej):
        report.valid_rejected += 1


def run_fuzz(cases: int, seed: int = 0, progress: bool = False) -> FuzzReport:
    """Run ``cases`` fuzz cases; returns the report (reject reasons included)."""
    rng = np.random.default_rng(seed)
    r = random.Random(seed)
    pool = valid_frames(rng)
    names = list(MUTATIONS)
    decoder = codec.LifPacketDecoder()
    report = FuzzReport()
    t0 = time.perf_counter()
    iterator = range(cases)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="fuzz", unit="case", mininterval=0.5, file=sys.stderr)
    for _ in iterator:
        name = r.choice(names)
        feed_case(decoder, MUTATIONS[name](r, r.choice(pool), pool), report, name)
    report.seconds = time.perf_counter() - t0
    report.reasons = Counter(decoder.counters.rejects)
    return report


def format_report(report: FuzzReport) -> str:
    """Text summary: cases, rejects, crashes and the reject reasons."""
    lines = [f"cases {report.cases}  accepted {report.accepted}  rejected {report.rejected}  "
             f"non-LIF {report.other}  crashes {report.crashes}  unaccounted {report.unaccounted}  "
             f"valid rejected {report.valid_rejected}  ({report.cases / max(report.seconds, 1e-9):.0f} cases/s)",
             "reject reasons: " + ", ".join(f"{k} {v}" for k, v in report.reasons.most_common())]
    if report.first_crash:
        lines.append(f"first crash: {report.first_crash}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m lifcore.mavlink.fuzz``; exit status 1 on any crash or unaccounted case."""
    parser = argparse.ArgumentParser(prog="python -m lifcore.mavlink.fuzz", description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.cases < 1:
        parser.error(f"--cases must be >= 1, got {args.cases}")
    report = run_fuzz(args.cases, args.seed, progress=True)
    print(format_report(report))
    return 0 if report.crashes == 0 and report.unaccounted == 0 and report.valid_rejected == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
