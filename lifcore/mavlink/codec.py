"""LIF frame results <-> LIF MAVLink messages (the wire format of ``lif.xml``).

What travels, per sender frame (``t_capture_us``, ``frame_seq``):

* ``LIF_BOXES_3D`` -- the 3D boxes a UAV shares with its peers; ``LIF_FUSED_BOXES`` -- the
  fused boxes it sends to the ground station (same layout);
* ``LIF_CENTERS_2D`` -- its 2D detection centres projected onto the ground plane;
* ``LIF_UNCERTAINTY_REQUEST`` -- a coarse mask of the BEV cells it is uncertain about;
* ``LIF_NODE_STATUS`` -- rates, latency, bytes and reject counters (no frame).

Encoders take world-frame values and the sender's BEV origin (``boxes_world``,
``centres_xy_world_m``, ``origin_xy_world_m``: world ENU metres), and decoders give world-frame
values back. On the wire, positions travel as offsets from a reference point carried once per
packet (``origin_x_cm``, ``origin_y_cm``: the origin rounded to 1 cm). Offsets are computed from
the *rounded* point, so the rounding adds no error. z is the world z (the BEV origin has z = 0).
Which records a packet can carry is decided in one place, :func:`codable_boxes` and
:func:`codable_centers` (the encoders refuse exactly the records those reject); callers filter
with them instead of re-deriving the ranges below.

Box record, 80 bits = 10 bytes, bit-packed little-endian (field 0 in the lowest bits):

=======  ====  ======================  ====================  =======================  ======
field    bits  step                    range                 out of range             bits at
=======  ====  ======================  ====================  =======================  ======
x        14    2 cm                    [-163.84, 163.82] m   refused (ValueError)     0-13
y        14    2 cm                    [-163.84, 163.82] m   refused (ValueError)     14-27
z        10    2 cm                    [-10.24, 10.22] m     refused (ValueError)     28-37
l        8     5 cm                    [0.05, 12.75] m       clamped (<= 0 refused)   38-45
w        8     5 cm                    [0.05, 12.75] m       clamped (<= 0 refused)   46-53
h        8     5 cm                    [0.05, 12.75] m       clamped (<= 0 refused)   54-61
yaw      10    2 pi / 1024 (0.35 deg)  [-pi, pi)             reduced modulo 2 pi      62-71
score    8     1/255                   [0, 1]                clamped                  72-79
=======  ====  ======================  ====================  =======================  ======

x, y are offsets from the packet's reference point, z is world z ("refused": the encoders raise
ValueError, :func:`codable_boxes` says False); codes are
``round(value / step)`` (+ half the code range for the signed fields). Maximum errors
after decoding: 1 cm (positions), 2.5 cm (sizes), 0.18 deg (yaw), 1/510 (score).
Sizes are clamped rather than refused so that an oversized truck still arrives (as
12.75 m); positions are refused because a clamped position would be a wrong object.
Bit budget: 80 bits is the least that holds 2 cm over +-163.84 m (14 + 14), z over
+-10 m (10), three 5 cm sizes to 12.75 m (3 x 8), 0.5 deg yaw (10) and a 1/255 score (8).

Centre record, 36 bits (records run across byte boundaries): x 14, y 14 (as above),
confidence 8 (1/255, clamped to [0, 1]). NaN and infinite values are always refused.
Score (confidence) sits in the top bits, so a box packet's last byte is non-zero whenever
its last score code is (a centre packet's: when that confidence is >= 16/255), and its
length then follows the formula exactly (see :mod:`.sizes`).

Packet layout (wire order): header 21 bytes (t_capture_us u64, origin_x_cm i32,
origin_y_cm i32, frame_seq u16, n u8, part_index u8, part_count u8) then the records.
MAVLink 2 strips trailing zero bytes and the receiver pads them back; the explicit
record count ``n`` keeps a record ending in zero bytes decodable. A full box packet holds
23 boxes: 21 + 230 = 251 payload bytes + 12 framing + 13 signature = 276 B, 12.0 B/box.
A full centre packet holds 52 centres in 255 payload bytes (5.4 B/centre signed).

A frame that does not fit one packet is split into parts (in the caller's box order);
every part is self-contained, so a lost packet loses only its own records. Receivers group
the parts of a frame with :class:`lifcore.mavlink.collector.PartCollector`.

Decoding never raises: :func:`decode_message` and :class:`LifPacketDecoder` return None
for a bad message and count the reason in :class:`RejectCounters`.
"""

from __future__ import annotations

import functools
import math
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifcore.errors import LifError
from lifcore.mavlink.bindings import mavlink_module, new_mavlink

F64 = NDArray[np.float64]

POS_STEP_M = 0.02
SIZE_STEP_M = 0.05
YAW_STEPS = 1024
YAW_STEP_RAD = 2.0 * math.pi / YAW_STEPS
SCORE_STEPS = 255
ORIGIN_STEP_M = 0.01

HEADER_B = 21
BOX_RECORD_B = 10
BOX_RECORDS_FIELD_B = 230
MAX_BOXES_PER_PACKET = BOX_RECORDS_FIELD_B // BOX_RECORD_B  # 23
CENTER_RECORD_BITS = 36
CENTER_RECORDS_FIELD_B = 234
MAX_CENTERS_PER_PACKET = CENTER_RECORDS_FIELD_B * 8 // CENTER_RECORD_BITS  # 52
MASK_DATA_FIELD_B = 230
MAX_PARTS = 255
HEADER_LEN_V2 = 10  # MAVLink 2 frame header (magic .. msgid): where a frame's payload starts

INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
UINT16_MAX = 2**16 - 1
UINT32_MOD = 2**32
UINT64_MAX = 2**64 - 1

MASK_ENCODING_BITMAP = 0
MASK_ENCODING_RUNS = 1


@dataclass(frozen=True)
class RecordLayout:
    """Bit widths of one record's fields, lowest bits first."""

    fields: tuple[tuple[str, int], ...]

    @property
    def bits(self) -> int:
        return sum(b for _, b in self.fields)

    def nbytes(self, n_records: int) -> int:
        """Bytes that n records occupy (records run across byte boundaries)."""
        return (n_records * self.bits + 7) // 8


BOX_LAYOUT = RecordLayout((("x", 14), ("y", 14), ("z", 10), ("l", 8), ("w", 8), ("h", 8), ("yaw", 10),
                           ("score", 8)))
CENTER_LAYOUT = RecordLayout((("x", 14), ("y", 14), ("conf", 8)))
assert BOX_LAYOUT.bits == 8 * BOX_RECORD_B and CENTER_LAYOUT.bits == CENTER_RECORD_BITS


@functools.lru_cache(maxsize=8)
def _record_bits(layout: RecordLayout) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """For each bit of a record (lowest first): the field holding it, its place in that field, and its weight
    there, ``1 << place`` (read-only)."""
    field = np.repeat(np.arange(len(layout.fields)), [b for _, b in layout.fields])
    place = np.concatenate([np.arange(b) for _, b in layout.fields])
    weight = np.int64(1) << place
    for a in (field, place, weight):
        a.flags.writeable = False
    return field, place, weight


def pack_records(codes: NDArray[np.int64], layout: RecordLayout, field_b: int) -> bytes:
    """(N, F) non-negative integer codes -> the records byte array, zero-padded to ``field_b`` bytes: record i's
    fields from bit i·bits on, each lowest bit first (a little-endian bit stream, all records at once).
    ValueError for a code that does not fit its field or records that do not fit ``field_b`` bytes."""
    c = np.asarray(codes, dtype=np.int64).reshape(-1, len(layout.fields))
    widths = np.array([b for _, b in layout.fields], dtype=np.int64)
    if np.any((c < 0) | (c >> widths != 0)):
        raise ValueError(f"a record code does not fit its field ({dict(layout.fields)} bits)")
    if layout.nbytes(len(c)) > field_b:
        raise ValueError(f"{len(c)} records of {layout.bits} bits do not fit {field_b} bytes")
    field, place, _ = _record_bits(layout)
    packed = np.packbits(((c[:, field] >> place) & 1).astype(np.uint8).ravel(), bitorder="little")
    out = np.zeros(field_b, dtype=np.uint8)
    out[:len(packed)] = packed
    return out.tobytes()


def unpack_records(data: bytes, n_records: int, layout: RecordLayout) -> NDArray[np.int64]:
    """The records byte array -> (n_records, F) integer codes (bits past the end of ``data`` read as 0)."""
    n = max(0, int(n_records))
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8), bitorder="little")[:n * layout.bits]
    stream = np.zeros(n * layout.bits, dtype=np.int64)
    stream[:len(bits)] = bits
    _, place, weight = _record_bits(layout)
    # each field the sum of its bits times their weights: one sum per run of a field's bits
    return np.add.reduceat(stream.reshape(n, layout.bits) * weight, np.flatnonzero(place == 0), axis=1)


# --- quantisation -------------------------------------------------------------------------------------------------

def _require_finite(values: F64, what: str) -> None:
    bad = ~np.isfinite(values)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        where = "[" + ", ".join(map(str, idx)) + "]" if idx else ""
        raise ValueError(f"{what}{where} is {values[idx]}: NaN and infinite values cannot be sent")


_BITS = dict(BOX_LAYOUT.fields)  # x, y: 14; z: 10 (the centre layout's x, y are the same 14 bits)


def _signed_range_m(bits: int) -> tuple[float, float]:
    """The values (metres) a signed position field of ``bits`` holds: [-half, half - 1] codes of POS_STEP_M."""
    half = 1 << (bits - 1)
    return -half * POS_STEP_M, (half - 1) * POS_STEP_M


def _signed_codes(values_m: F64, bits: int) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Offsets in metres -> (codes at POS_STEP_M, whether each value fits the field). Never raises: a code
    whose value does not fit (or is not finite) is 0 and marked False."""
    half = 1 << (bits - 1)
    with np.errstate(invalid="ignore", over="ignore"):
        q = np.rint(values_m / POS_STEP_M)
        ok = np.isfinite(q) & (q >= -half) & (q <= half - 1)
    return np.where(ok, q + half, 0).astype(np.int64), ok


def _signed_values(codes: NDArray[np.int64], bits: int) -> F64:
    return (codes.astype(np.float64) - (1 << (bits - 1))) * POS_STEP_M


def _size_codes(values_m: F64) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Sizes in metres -> (codes at SIZE_STEP_M, whether each is a finite positive size)."""
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(values_m) & (values_m > 0)
    # documented clamp: a 14 m truck is sent as 12.75 m rather than refused
    return np.clip(np.rint(np.where(ok, values_m, SIZE_STEP_M) / SIZE_STEP_M), 1, 255).astype(np.int64), ok


def _yaw_codes(yaw_rad: F64) -> NDArray[np.int64]:
    with np.errstate(invalid="ignore", over="ignore"):
        return np.mod(np.rint(np.where(np.isfinite(yaw_rad), yaw_rad, 0.0) / YAW_STEP_RAD), YAW_STEPS).astype(np.int64)


def _yaw_values(codes: NDArray[np.int64]) -> F64:
    yaw = codes.astype(np.float64) * YAW_STEP_RAD
    return np.where(yaw >= math.pi, yaw - 2.0 * math.pi, yaw)


def _score_codes(scores: F64) -> NDArray[np.int64]:
    return np.rint(np.clip(np.where(np.isfinite(scores), scores, 0.0), 0.0, 1.0) * SCORE_STEPS).astype(np.int64)


def _origin_cm(origin_xy_world_m: ArrayLike) -> tuple[int, int]:
    o = np.asarray(origin_xy_world_m, dtype=np.float64).reshape(-1)
    if o.shape != (2,):
        raise ValueError(f"origin_xy_world_m must be (x, y) metres, got shape {np.shape(origin_xy_world_m)}")
    _require_finite(o, "origin_xy_world_m")
    cm = np.rint(o / ORIGIN_STEP_M)
    if np.any(cm < INT32_MIN) or np.any(cm > INT32_MAX):
        raise ValueError(f"origin_xy_world_m = {o.tolist()} m is outside the int32 centimetre range (+-21474 km)")
    return int(cm[0]), int(cm[1])


def _reference(origin_xy_world_m: ArrayLike) -> tuple[int, int, F64]:
    """(origin_x_cm, origin_y_cm, the reference point in world metres): the origin rounded to 1 cm. Offsets are
    taken from this rounded point, so rounding the origin adds no error."""
    ox_cm, oy_cm = _origin_cm(origin_xy_world_m)
    return ox_cm, oy_cm, np.array([ox_cm, oy_cm], dtype=np.float64) * ORIGIN_STEP_M


def _records(values: ArrayLike, cols: int, what: str, layout: str) -> F64:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        a = a.reshape(0, cols)
    if a.ndim != 2 or a.shape[1] != cols:
        raise ValueError(f"{what} must have shape (N, {cols}) {layout}, got {a.shape}")
    return a


def _per_record(values: ArrayLike, n: int, what: str) -> F64:
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got {a.shape}")
    return a


def _check_header(t_capture_us: int, frame_seq: int) -> None:
    if not isinstance(t_capture_us, int | np.integer) or not 0 <= int(t_capture_us) <= UINT64_MAX:
        raise ValueError(f"t_capture_us must be an integer in [0, 2^64), got {t_capture_us!r}")
    if not isinstance(frame_seq, int | np.integer) or not 0 <= int(frame_seq) <= UINT16_MAX:
        raise ValueError(f"frame_seq must be an integer in [0, 65535] (wrap it yourself), got {frame_seq!r}")


def _split(n: int, per_packet: int, what: str) -> list[tuple[int, int]]:
    """[start, stop) index ranges of the parts; one empty part for n = 0."""
    parts = max(1, -(-n // per_packet))
    if parts > MAX_PARTS:
        raise ValueError(f"{n} {what} need {parts} packets; at most {MAX_PARTS * per_packet} fit one frame")
    return [(k * per_packet, min(n, (k + 1) * per_packet)) for k in range(parts)]


# --- decoded results ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PartHeader:
    """What every box/centre packet says about the frame it belongs to."""

    sender_sysid: int  # from the MAVLink frame header
    t_capture_us: int
    frame_seq: int
    part_index: int
    part_count: int
    origin_xy_world_m: tuple[float, float]  # the packet's reference point (sender's BEV origin within 5 mm)


@dataclass(frozen=True)
class BoxesPart:
    """One decoded LIF_BOXES_3D (``fused`` False) or LIF_FUSED_BOXES (``fused`` True) packet."""

    header: PartHeader
    boxes_world: F64  # (N, 7) [x, y, z, l, w, h, yaw] world ENU, geometric centre
    scores: F64  # (N,)
    fused: bool = False

    @property
    def kind(self) -> str:
        return "fused_boxes" if self.fused else "boxes_3d"


@dataclass(frozen=True)
class CentersPart:
    """One decoded LIF_CENTERS_2D packet."""

    header: PartHeader
    centres_xy_world_m: F64  # (N, 2) world ENU ground points (on the object-height plane)
    confidences: F64  # (N,)

    @property
    def kind(self) -> str:
        return "centers_2d"


@dataclass(frozen=True)
class UncertaintyRequest:
    """A UAV's coarse uncertain-cell mask: ``mask[row, col]``, rows along +y, grid centred on the origin."""

    sender_sysid: int
    t_capture_us: int
    frame_seq: int
    origin_xy_world_m: tuple[float, float]
    cell_m: float
    mask: NDArray[np.bool_]  # (rows, cols)
    threshold: float  # the uncertainty above which cells were marked (informative)

    @property
    def kind(self) -> str:
        return "uncertainty_request"


@dataclass(frozen=True)
class NodeStatus:
    """LIF_NODE_STATUS as plain numbers; counters are cumulative and sent modulo 2^32."""

    uptime_ms: int = 0
    frames_done: int = 0
    frames_dropped: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    msgs_in: int = 0
    msgs_out: int = 0
    frame_rate_hz: float = 0.0
    latency_p50_ms: int = 0
    latency_max_ms: int = 0
    peers_heard: int = 0
    state: int = 0  # LIF_NODE_STATE_*
    rejects_bad_signature: int = 0
    rejects_old_timestamp: int = 0
    rejects_unsigned: int = 0
    rejects_unknown_id: int = 0
    rejects_bad_crc: int = 0
    rejects_malformed: int = 0
    msgs_late: int = 0
    cpu_load_pct: int = 0
    sender_sysid: int = 0

    @property
    def kind(self) -> str:
        return "node_status"


Decoded = BoxesPart | CentersPart | UncertaintyRequest | NodeStatus


# --- what a packet can carry --------------------------------------------------------------------------------------

Checks = list[tuple[str, NDArray[np.bool_]]]  # (field, which records pass), in the order encoders report them


def _box_codes(boxes_world: F64, scores: F64, ref_xy_m: F64) -> tuple[NDArray[np.int64], Checks]:
    """(N, 8) BOX_LAYOUT codes of world boxes and the checks that decide whether each can be sent.

    The codes of a box that fails a check are meaningless (never packed). Never raises.
    """
    x, ok_x = _signed_codes(boxes_world[:, 0] - ref_xy_m[0], _BITS["x"])
    y, ok_y = _signed_codes(boxes_world[:, 1] - ref_xy_m[1], _BITS["y"])
    z, ok_z = _signed_codes(boxes_world[:, 2], _BITS["z"])  # world z: the BEV origin has z = 0
    sizes = [_size_codes(boxes_world[:, k]) for k in (3, 4, 5)]
    codes = np.stack([x, y, z, *(c for c, _ in sizes), _yaw_codes(boxes_world[:, 6]), _score_codes(scores)], axis=1)
    checks = [("finite", np.all(np.isfinite(boxes_world), axis=1)), ("score", np.isfinite(scores)), ("x", ok_x),
              ("y", ok_y), ("z", ok_z), *((name, ok) for name, (_, ok) in zip("lwh", sizes, strict=True))]
    return codes, checks


def _center_codes(centres_xy_world_m: F64, confidences: F64, ref_xy_m: F64) -> tuple[NDArray[np.int64], Checks]:
    """(N, 3) CENTER_LAYOUT codes of world ground points and the checks that decide whether each can be sent."""
    x, ok_x = _signed_codes(centres_xy_world_m[:, 0] - ref_xy_m[0], _BITS["x"])
    y, ok_y = _signed_codes(centres_xy_world_m[:, 1] - ref_xy_m[1], _BITS["y"])
    codes = np.stack([x, y, _score_codes(confidences)], axis=1)
    checks = [("finite", np.all(np.isfinite(centres_xy_world_m), axis=1)), ("confidence", np.isfinite(confidences)),
              ("x", ok_x), ("y", ok_y)]
    return codes, checks


def _all(checks: Checks, n: int) -> NDArray[np.bool_]:
    ok = np.ones(n, dtype=bool)
    for _, passed in checks:
        ok &= passed
    return ok


def _refusal(checks: Checks, values: F64, extra: F64, ref_xy_m: F64, what: str, extra_name: str) -> str | None:
    """The encoder's error for the first record failing the first failing check (None if all pass)."""
    for name, passed in checks:
        if passed.all():
            continue
        i = int(np.argmin(passed))
        if name == "finite":
            j = int(np.argmin(np.isfinite(values[i])))
            return f"{what}[{i}, {j}] is {values[i, j]}: NaN and infinite values cannot be sent"
        if name in ("score", "confidence"):
            return f"{extra_name}[{i}] is {extra[i]}: NaN and infinite values cannot be sent"
        if name in ("x", "y"):
            j = "xy".index(name)
            lo, hi = _signed_range_m(_BITS[name])
            offset = values[i, j] - ref_xy_m[j]
            return (f"{what} {name}[{i}] = {values[i, j]:.3f} m is {offset:.3f} m from the packet's reference point "
                    f"(the origin rounded to 1 cm), outside the codable [{lo:.2f}, {hi:.2f}] m; leave it out "
                    "(codable_boxes / codable_centers say which) or send it with a nearer origin")
        if name == "z":
            lo, hi = _signed_range_m(_BITS["z"])
            return f"{what} z[{i}] = {values[i, 2]:.3f} m (world z) is outside the codable [{lo:.2f}, {hi:.2f}] m"
        j = 3 + "lwh".index(name)
        return f"{what} {name}[{i}] = {values[i, j]} m: box sizes must be positive"
    return None


def codable_boxes(boxes_world: ArrayLike, scores: ArrayLike, origin_xy_world_m: ArrayLike) -> NDArray[np.bool_]:
    """Which boxes (N,) :func:`encode_boxes` can send with this origin: exactly those it does not refuse.

    A box is codable when its values and score are finite, its sizes positive, its x, y within
    [-163.84, 163.82] m of the origin rounded to 1 cm and its world z within [-10.24, 10.22] m (the
    module table; sizes, yaw and score outside their range are clamped or wrapped, not refused).
    ``boxes_world`` (N, 7) [x, y, z, l, w, h, yaw] world frame, ``scores`` (N,), ``origin_xy_world_m``
    the sender's BEV origin (world metres). Raises ValueError for bad shapes or an origin no packet can carry.
    """
    b = _records(boxes_world, 7, "boxes_world", "[x, y, z, l, w, h, yaw]")
    s = _per_record(scores, len(b), "scores")
    _, _, ref = _reference(origin_xy_world_m)
    return _all(_box_codes(b, s, ref)[1], len(b))


def codable_centers(centres_xy_world_m: ArrayLike, confidences: ArrayLike,
                    origin_xy_world_m: ArrayLike) -> NDArray[np.bool_]:
    """Which ground points (N,) :func:`encode_centers_2d` can send with this origin: finite, with their
    confidence, and within [-163.84, 163.82] m of the origin rounded to 1 cm. Raises ValueError as
    :func:`codable_boxes` does."""
    c = _records(centres_xy_world_m, 2, "centres_xy_world_m", "[x, y]")
    conf = _per_record(confidences, len(c), "confidences")
    _, _, ref = _reference(origin_xy_world_m)
    return _all(_center_codes(c, conf, ref)[1], len(c))


# --- encoders -----------------------------------------------------------------------------------------------------

def encode_boxes(boxes_world: ArrayLike, scores: ArrayLike, origin_xy_world_m: ArrayLike, t_capture_us: int,
                 frame_seq: int, fused: bool = False) -> list[Any]:
    """One frame's boxes -> LIF_BOXES_3D (or LIF_FUSED_BOXES if ``fused``) messages, 23 boxes per packet.

    ``boxes_world``: (N, 7) [x, y, z, l, w, h, yaw] in the world frame (what the decoder gives back);
    ``scores``: (N,); ``origin_xy_world_m``: the packet's reference point, the sender's BEV origin (world
    metres). Parts keep the given order, so sort by priority first. Raises ValueError naming the field
    for every box :func:`codable_boxes` rejects (NaN/inf, non-positive sizes, positions too far from the
    origin), for bad shapes and for bad header values.
    """
    b = _records(boxes_world, 7, "boxes_world", "[x, y, z, l, w, h, yaw]")
    s = _per_record(scores, len(b), "scores")
    _check_header(t_capture_us, frame_seq)
    ox_cm, oy_cm, ref = _reference(origin_xy_world_m)
    codes, checks = _box_codes(b, s, ref)
    refused = _refusal(checks, b, s, ref, "boxes_world", "scores")
    if refused:
        raise ValueError(refused)
    mod = mavlink_module()
    cls = mod.MAVLink_lif_fused_boxes_message if fused else mod.MAVLink_lif_boxes_3d_message
    ranges = _split(len(b), MAX_BOXES_PER_PACKET, "boxes")
    return [cls(int(t_capture_us), ox_cm, oy_cm, int(frame_seq), stop - start, k, len(ranges),
                pack_records(codes[start:stop], BOX_LAYOUT, BOX_RECORDS_FIELD_B))
            for k, (start, stop) in enumerate(ranges)]


def encode_boxes_3d(boxes_world: ArrayLike, scores: ArrayLike, origin_xy_world_m: ArrayLike, t_capture_us: int,
                    frame_seq: int) -> list[Any]:
    """Boxes shared with peers: :func:`encode_boxes` with ``fused=False``."""
    return encode_boxes(boxes_world, scores, origin_xy_world_m, t_capture_us, frame_seq, fused=False)


def encode_fused_boxes(boxes_world: ArrayLike, scores: ArrayLike, origin_xy_world_m: ArrayLike, t_capture_us: int,
                       frame_seq: int) -> list[Any]:
    """Fused boxes for the ground station: :func:`encode_boxes` with ``fused=True``."""
    return encode_boxes(boxes_world, scores, origin_xy_world_m, t_capture_us, frame_seq, fused=True)


def encode_centers_2d(centres_xy_world_m: ArrayLike, confidences: ArrayLike, origin_xy_world_m: ArrayLike,
                      t_capture_us: int, frame_seq: int) -> list[Any]:
    """Projected 2D centres (N, 2) in the world frame + confidences (N,) -> LIF_CENTERS_2D messages.

    52 centres per packet, positions relative to ``origin_xy_world_m`` on the wire. Raises ValueError for
    every centre :func:`codable_centers` rejects (confidences are clamped, not refused).
    """
    c = _records(centres_xy_world_m, 2, "centres_xy_world_m", "[x, y]")
    conf = _per_record(confidences, len(c), "confidences")
    _check_header(t_capture_us, frame_seq)
    ox_cm, oy_cm, ref = _reference(origin_xy_world_m)
    codes, checks = _center_codes(c, conf, ref)
    refused = _refusal(checks, c, conf, ref, "centres_xy_world_m", "confidences")
    if refused:
        raise ValueError(refused)
    cls = mavlink_module().MAVLink_lif_centers_2d_message
    ranges = _split(len(c), MAX_CENTERS_PER_PACKET, "centres")
    return [cls(int(t_capture_us), ox_cm, oy_cm, int(frame_seq), stop - start, k, len(ranges),
                pack_records(codes[start:stop], CENTER_LAYOUT, CENTER_RECORDS_FIELD_B))
            for k, (start, stop) in enumerate(ranges)]


def encode_frame(boxes_world: ArrayLike, scores: ArrayLike, centres_xy_world_m: ArrayLike, confidences: ArrayLike,
                 origin_xy_world_m: ArrayLike, t_capture_us: int, frame_seq: int) -> list[Any]:
    """Everything a UAV shares with its peers for one frame (world frame), by the rule
    :func:`.sizes.frame_wire_bytes` counts.

    LIF_BOXES_3D packets if there are boxes, LIF_CENTERS_2D packets if there are centres, and one
    empty LIF_BOXES_3D packet when there are neither (so peers know the frame ran and saw nothing).
    """
    n_boxes = int(np.asarray(scores).size)
    n_centers = int(np.asarray(confidences).size)
    msgs = []
    if n_boxes or not n_centers:
        msgs += encode_boxes_3d(boxes_world, scores, origin_xy_world_m, t_capture_us, frame_seq)
    if n_centers:
        msgs += encode_centers_2d(centres_xy_world_m, confidences, origin_xy_world_m, t_capture_us, frame_seq)
    return msgs


# --- uncertainty masks --------------------------------------------------------------------------------------------

def coarse_mask(uncertainty: ArrayLike, factor: int, threshold: float) -> NDArray[np.bool_]:
    """(H, W) uncertainty map -> (H/factor, W/factor) mask: a coarse cell is set if any of its cells exceeds threshold.

    Raises ValueError if H or W is not a multiple of ``factor``.
    """
    u = np.asarray(uncertainty, dtype=np.float64)
    if u.ndim != 2 or factor < 1 or u.shape[0] % factor or u.shape[1] % factor:
        raise ValueError(f"uncertainty of shape {u.shape} cannot be coarsened by factor {factor}")
    h, w = u.shape[0] // factor, u.shape[1] // factor
    return (u.reshape(h, factor, w, factor) > threshold).any(axis=(1, 3))


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte = n & 0x7F
        n >>= 7
        if n:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def mask_to_runs(mask: NDArray[np.bool_]) -> bytes:
    """Row-major run lengths (clear, set, clear, ...) as LEB128 varints; a trailing clear run is left out."""
    flat = np.asarray(mask, dtype=bool).ravel()
    if flat.size == 0:
        return b""
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat[0]:
        runs.insert(0, 0)  # runs start with a (here empty) clear run
    if not flat[-1]:
        runs.pop()  # the receiver fills the rest with clear cells
    return b"".join(_varint(r) for r in runs)


def runs_to_mask(data: bytes, rows: int, cols: int) -> NDArray[np.bool_]:
    """Inverse of :func:`mask_to_runs`; ValueError if the runs overrun the grid or a varint is cut."""
    n = rows * cols
    flat = np.zeros(n, dtype=bool)
    pos = 0
    value = False
    i = 0
    while i < len(data):
        run = 0
        shift = 0
        while True:
            if i >= len(data):
                raise ValueError("run-length data ends inside a varint")
            byte = data[i]
            i += 1
            run |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                break
            if shift > 21:
                raise ValueError("run-length varint longer than 3 bytes")
        if pos + run > n:
            raise ValueError(f"runs cover {pos + run} cells, the grid has {n}")
        flat[pos:pos + run] = value
        pos += run
        value = not value
    return flat.reshape(rows, cols)


def encode_uncertainty_request(mask: ArrayLike, cell_m: float, origin_xy_world_m: ArrayLike, t_capture_us: int,
                               frame_seq: int, threshold: float = 0.5) -> Any:
    """A coarse (rows, cols) bool mask -> one LIF_UNCERTAINTY_REQUEST (the shorter of bitmap and run lengths).

    The grid is centred on the sender's origin, rows along +y. Raises ValueError for a grid over 255
    cells a side, a cell size outside (0, 655.35] m, or a mask that fits neither encoding.
    """
    m = np.asarray(mask)
    if m.ndim != 2 or not (1 <= m.shape[0] <= 255 and 1 <= m.shape[1] <= 255):
        raise ValueError(f"mask must be (rows, cols) with 1..255 cells a side, got shape {m.shape}")
    m = m.astype(bool)
    if not math.isfinite(cell_m) or not 0 < round(cell_m * 100) <= UINT16_MAX:
        raise ValueError(f"cell_m must be in (0, 655.35] m, got {cell_m}")
    if not math.isfinite(threshold):
        raise ValueError(f"threshold must be finite, got {threshold}")
    _check_header(t_capture_us, frame_seq)
    ox_cm, oy_cm = _origin_cm(origin_xy_world_m)
    bitmap = np.packbits(m.ravel(), bitorder="little").tobytes()
    runs = mask_to_runs(m)
    encoding, data = (MASK_ENCODING_RUNS, runs) if len(runs) < len(bitmap) else (MASK_ENCODING_BITMAP, bitmap)
    if len(data) > MASK_DATA_FIELD_B:
        raise ValueError(f"a {m.shape} mask needs {len(data)} bytes, at most {MASK_DATA_FIELD_B} fit; "
                         "use a coarser grid")
    thr_code = int(np.rint(np.clip(threshold, 0.0, 1.0) * SCORE_STEPS))
    return mavlink_module().MAVLink_lif_uncertainty_request_message(
        int(t_capture_us), ox_cm, oy_cm, round(cell_m * 100), int(frame_seq), m.shape[0], m.shape[1], thr_code,
        encoding, len(data), data.ljust(MASK_DATA_FIELD_B, b"\0"))


def request_cells_at(request: UncertaintyRequest, xy_world_m: ArrayLike) -> NDArray[np.bool_]:
    """Whether each world point (..., 2) lies in a cell the requester marked uncertain (False outside its grid)."""
    p = np.asarray(xy_world_m, dtype=np.float64)
    rows, cols = request.mask.shape
    col = np.floor((p[..., 0] - request.origin_xy_world_m[0]) / request.cell_m + cols / 2)
    row = np.floor((p[..., 1] - request.origin_xy_world_m[1]) / request.cell_m + rows / 2)
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows) & np.isfinite(col) & np.isfinite(row)
    out = np.zeros(p.shape[:-1], dtype=bool)
    out[inside] = request.mask[row[inside].astype(np.int64), col[inside].astype(np.int64)]
    return out


# --- node status --------------------------------------------------------------------------------------------------

_STATUS_COUNTERS = ("uptime_ms", "frames_done", "frames_dropped", "bytes_in", "bytes_out", "msgs_in", "msgs_out")
_STATUS_REJECTS = ("rejects_bad_signature", "rejects_old_timestamp", "rejects_unsigned", "rejects_unknown_id",
                   "rejects_bad_crc", "rejects_malformed", "msgs_late")


def encode_node_status(status: NodeStatus) -> Any:
    """NodeStatus -> LIF_NODE_STATUS. Counters are sent modulo 2^32 (documented in the XML: they wrap);
    rates and latencies saturate at their field's maximum; negative values are refused (ValueError)."""
    for name in (*_STATUS_COUNTERS, *_STATUS_REJECTS, "latency_p50_ms", "latency_max_ms", "peers_heard", "state",
                 "cpu_load_pct"):
        v = getattr(status, name)
        if not isinstance(v, int | np.integer) or v < 0:
            raise ValueError(f"NodeStatus.{name} must be a non-negative integer, got {v!r}")
    if not math.isfinite(status.frame_rate_hz) or status.frame_rate_hz < 0:
        raise ValueError(f"NodeStatus.frame_rate_hz must be finite and >= 0, got {status.frame_rate_hz}")
    c = {n: int(getattr(status, n)) % UINT32_MOD for n in (*_STATUS_COUNTERS, *_STATUS_REJECTS)}
    return mavlink_module().MAVLink_lif_node_status_message(
        c["uptime_ms"], c["frames_done"], c["frames_dropped"], c["bytes_in"], c["bytes_out"], c["msgs_in"],
        c["msgs_out"], min(round(status.frame_rate_hz * 100), UINT16_MAX),
        min(int(status.latency_p50_ms), UINT16_MAX), min(int(status.latency_max_ms), UINT16_MAX),
        min(int(status.peers_heard), 255), min(int(status.state), 255),
        c["rejects_bad_signature"], c["rejects_old_timestamp"], c["rejects_unsigned"], c["rejects_unknown_id"],
        c["rejects_bad_crc"], c["rejects_malformed"], c["msgs_late"], min(int(status.cpu_load_pct), 255))


# --- decoders -----------------------------------------------------------------------------------------------------

class DecodeError(LifError, ValueError):
    """A LIF message that passed the CRC but cannot be decoded; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


# reasons that LIF_NODE_STATUS.rejects_malformed sums (the parser's own: bad_frame -> rejects_bad_crc,
# unknown_id -> rejects_unknown_id)
MALFORMED_REASONS = ("bad_count", "bad_part", "bad_value", "bad_runs", "bad_length", "decoder_error", "truncated",
                     "no_frame", "parse_error", "not_bytes", "not_a_message")


class RejectCounters:
    """Counts of rejected packets by reason, and of accepted ones by kind (a node's receive statistics)."""

    def __init__(self) -> None:
        self.rejects: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.last_detail = ""

    def reject(self, reason: str, detail: str = "") -> None:
        self.rejects[reason] += 1
        self.last_detail = detail or reason

    def accept(self, kind: str, n: int = 1) -> None:
        self.accepted[kind] += n

    @property
    def total_rejects(self) -> int:
        return sum(self.rejects.values())

    @property
    def malformed(self) -> int:
        """What LIF_NODE_STATUS.rejects_malformed reports."""
        return sum(self.rejects[r] for r in MALFORMED_REASONS)

    def as_dict(self) -> dict[str, dict[str, int]]:
        return {"rejects": dict(self.rejects), "accepted": dict(self.accepted)}


def _bytes_field(value: Any, length: int, what: str) -> bytes:
    try:
        data = bytes(value)
    except (TypeError, ValueError):
        raise DecodeError("bad_value", f"{what}: byte array field is not bytes") from None
    if len(data) > length:
        raise DecodeError("bad_length", f"{what}: byte array of {len(data)} bytes, the field holds {length}")
    # the parser re-pads MAVLink 2 truncation; a message built in memory may be short
    return data.ljust(length, b"\0")


def _part_header(msg: Any, n: int, n_max: int) -> PartHeader:
    if not 0 <= n <= n_max:
        raise DecodeError("bad_count", f"{msg.msgname}: record count {n} > {n_max}")
    if msg.part_count < 1 or msg.part_index >= msg.part_count:
        raise DecodeError("bad_part", f"{msg.msgname}: part {msg.part_index} of {msg.part_count}")
    return PartHeader(sender_sysid=_sysid(msg), t_capture_us=int(msg.t_capture_us), frame_seq=int(msg.frame_seq),
                      part_index=int(msg.part_index), part_count=int(msg.part_count),
                      origin_xy_world_m=(msg.origin_x_cm * ORIGIN_STEP_M, msg.origin_y_cm * ORIGIN_STEP_M))


def _sysid(msg: Any) -> int:
    try:
        return int(msg.get_srcSystem() or 0)
    except (AttributeError, TypeError):
        return 0


def _check_unused_zero(data: bytes, used_b: int, what: str) -> None:
    # bytes past the records must be zero: non-zero ones mean a wrong count or a corrupt sender
    if any(data[used_b:]):
        raise DecodeError("bad_count", f"{what}: non-zero bytes after the last record")


# A box packet's payload as numpy sees it: the wire order of the generated message's struct ("<QiiHBBB230B";
# tests/test_mavlink_batch.py holds the two equal). Unaligned fields: numpy reads them wherever they lie.
BOX_PAYLOAD = np.dtype([("t_capture_us", "<u8"), ("origin_x_cm", "<i4"), ("origin_y_cm", "<i4"),
                        ("frame_seq", "<u2"), ("n_boxes", "u1"), ("part_index", "u1"), ("part_count", "u1"),
                        ("records", "u1", (BOX_RECORDS_FIELD_B,))])
assert BOX_PAYLOAD.itemsize == HEADER_B + BOX_RECORDS_FIELD_B
_BOX_FIELDS = [(sum(b for _, b in BOX_LAYOUT.fields[:j]), b) for j, (_, b) in enumerate(BOX_LAYOUT.fields)]
# why a box packet is refused, by the code _box_refusals gives (0: decodable); checked in this order
_BOX_REFUSALS = ("", "bad_count", "bad_part", "bad_count", "bad_value")


def _unpack_box_records(records: NDArray[np.uint8]) -> NDArray[np.int64]:
    """(M, 230) record bytes of M packets -> (M, 23, 8) codes. A record is 10 whole bytes: its low 64 bits and
    its high 16 are read as two integers per record, and each field is shifted out of them, for all at once."""
    m = len(records)
    r = records.reshape(m, MAX_BOXES_PER_PACKET, BOX_RECORD_B)
    lo = np.ascontiguousarray(r[:, :, :8]).view("<u8")[..., 0]
    hi = np.ascontiguousarray(r[:, :, 8:]).view("<u2")[..., 0].astype(np.uint64)
    out = np.empty((m, MAX_BOXES_PER_PACKET, len(_BOX_FIELDS)), dtype=np.int64)
    for j, (at, bits) in enumerate(_BOX_FIELDS):
        mask = np.uint64((1 << bits) - 1)
        if at + bits <= 64:
            v = lo >> np.uint64(at)
        elif at >= 64:
            v = hi >> np.uint64(at - 64)
        else:  # the field straddles the two
            v = (lo >> np.uint64(at)) | (hi << np.uint64(64 - at))
        out[:, :, j] = v & mask
    return out


def _box_refusals(n: NDArray[np.integer], part_index: NDArray[np.integer], part_count: NDArray[np.integer],
                  records: NDArray[np.uint8], codes: NDArray[np.int64]) -> NDArray[np.int64]:
    """Per packet, the index in _BOX_REFUSALS of why it is refused (0: decodable), the first that applies: a
    count over 23, a part index outside the part count, non-zero bytes after the last record, a zero size."""
    n = n.astype(np.int64)
    used = np.arange(BOX_RECORDS_FIELD_B) < (n * BOX_RECORD_B)[:, None]
    held = np.arange(MAX_BOXES_PER_PACKET) < n[:, None]
    out = np.zeros(len(n), dtype=np.int64)
    for code, bad in ((4, ((codes[:, :, 3:6] == 0).any(axis=2) & held).any(axis=1)),
                      (3, ((records != 0) & ~used).any(axis=1)),
                      (2, (part_count < 1) | (part_index >= part_count)),
                      (1, n > MAX_BOXES_PER_PACKET)):  # last written wins: the first check in the order above
        out[bad] = code
    return out


def _box_refusal_detail(code: int, name: str, n: int, part_index: int, part_count: int) -> str:
    return {1: f"{name}: record count {n} > {MAX_BOXES_PER_PACKET}", 2: f"{name}: part {part_index} of {part_count}",
            3: f"{name}: non-zero bytes after the last record", 4: f"{name}: a box has a zero size code"}[code]


def _box_values(codes: NDArray[np.int64], origin_x_m: F64, origin_y_m: F64) -> tuple[F64, F64]:
    """(K, 8) codes and each record's packet reference point -> boxes (K, 7) world, scores (K,)."""
    boxes = np.empty((len(codes), 7), dtype=np.float64)
    boxes[:, 0] = _signed_values(codes[:, 0], 14) + origin_x_m
    boxes[:, 1] = _signed_values(codes[:, 1], 14) + origin_y_m
    boxes[:, 2] = _signed_values(codes[:, 2], 10)
    boxes[:, 3:6] = codes[:, 3:6] * SIZE_STEP_M
    boxes[:, 6] = _yaw_values(codes[:, 6])
    return boxes, codes[:, 7] / SCORE_STEPS


def _box_parts(sysids: list[int], fused: list[bool], p: NDArray[Any],
               counters: RejectCounters | _AsDecodeErrors | None) -> list[BoxesPart | None]:
    """The packets of payloads ``p`` (BOX_PAYLOAD records) decoded at once; None where refused (counted)."""
    codes = _unpack_box_records(p["records"])
    n = p["n_boxes"]
    refused = _box_refusals(n, p["part_index"], p["part_count"], p["records"], codes)
    ok = refused == 0
    n_ok = np.where(ok, n, 0).astype(np.int64)
    held = np.arange(MAX_BOXES_PER_PACKET) < n_ok[:, None]
    ox_m = p["origin_x_cm"] * ORIGIN_STEP_M
    oy_m = p["origin_y_cm"] * ORIGIN_STEP_M
    boxes, scores = _box_values(codes[held], np.repeat(ox_m, n_ok), np.repeat(oy_m, n_ok))
    ends = np.cumsum(n_ok).tolist()
    out: list[BoxesPart | None] = []
    rows = zip(refused.tolist(), p["t_capture_us"].tolist(), p["frame_seq"].tolist(), p["part_index"].tolist(),
               p["part_count"].tolist(), n.tolist(), ox_m.tolist(), oy_m.tolist(), ends, sysids, fused, strict=True)
    start = n_fused = n_plain = 0
    for why, t, seq, pi, pc, k, ox, oy, end, sysid, is_fused in rows:
        if why:
            if counters is not None:
                name = "LIF_FUSED_BOXES" if is_fused else "LIF_BOXES_3D"
                counters.reject(_BOX_REFUSALS[why], _box_refusal_detail(why, name, k, pi, pc))
            out.append(None)
            continue
        header = PartHeader(sysid, t, seq, pi, pc, (ox, oy))
        out.append(BoxesPart(header, boxes[start:end], scores[start:end], fused=is_fused))
        if is_fused:
            n_fused += 1
        else:
            n_plain += 1
        start = end
    if counters is not None:  # counted once per kind (a kind none was accepted of stays out of the counter)
        for kind, count in (("fused_boxes", n_fused), ("boxes_3d", n_plain)):
            if count:
                counters.accept(kind, count)
    return out


def decode_boxes(msg: Any) -> BoxesPart:
    """LIF_BOXES_3D / LIF_FUSED_BOXES message -> BoxesPart; raises DecodeError (use :func:`decode_message`).
    The decoder of :func:`decode_box_frames`, for one parsed message."""
    p = np.zeros(1, dtype=BOX_PAYLOAD)
    _box_payload(msg, p[0])
    counters = RejectCounters()
    (part,) = _box_parts([_sysid(msg)], [_is_fused(msg)], p, counters)
    if part is None:
        raise DecodeError(next(iter(counters.rejects)), counters.last_detail)
    return part


def _is_fused(msg: Any) -> bool:
    return msg.get_msgId() == mavlink_module().MAVLINK_MSG_ID_LIF_FUSED_BOXES


def _box_payload(msg: Any, row: Any) -> None:
    """A box message's fields into ``row`` (one BOX_PAYLOAD record); raises DecodeError for a bad count, part or
    records field, checked first on the message's own ints (as :func:`decode_boxes` reports them)."""
    _part_header(msg, int(msg.n_boxes), MAX_BOXES_PER_PACKET)
    data = _bytes_field(msg.records, BOX_RECORDS_FIELD_B, msg.msgname)
    for name in ("t_capture_us", "origin_x_cm", "origin_y_cm", "frame_seq", "n_boxes", "part_index", "part_count"):
        row[name] = getattr(msg, name)
    row["records"] = np.frombuffer(data, dtype=np.uint8)


def box_message_ids() -> frozenset[int]:
    """The MAVLink ids :func:`decode_box_frames` decodes: LIF_BOXES_3D and LIF_FUSED_BOXES."""
    mod = mavlink_module()
    return frozenset((mod.MAVLINK_MSG_ID_LIF_BOXES_3D, mod.MAVLINK_MSG_ID_LIF_FUSED_BOXES))


def decode_box_frames(frames: list[bytes], counters: RejectCounters | None = None) -> list[BoxesPart | None]:
    """Whole MAVLink 2 frames of LIF_BOXES_3D / LIF_FUSED_BOXES, already verified (a signed link's
    :meth:`~lifcore.mavlink.secure_link.SecureLink.accept_datagrams`, or the raw bytes a store kept) -> per frame
    its :class:`BoxesPart`, or None with the reason counted in ``counters``; never raises.

    What :func:`decode_message` gives for the same frame parsed by pymavlink, value for value, without a parse
    per frame: the payloads (zero-padded as MAVLink 2 truncates them) are read as one array of
    :data:`BOX_PAYLOAD` and every record of every frame is decoded in one numpy pass. The parts' boxes and scores
    are views of one array per call.
    """
    box_ids = box_message_ids()
    fused_id = mavlink_module().MAVLINK_MSG_ID_LIF_FUSED_BOXES
    size = BOX_PAYLOAD.itemsize
    payloads, sysids, fused, at = [], [], [], []
    out: list[BoxesPart | None] = [None] * len(frames)
    for i, f in enumerate(frames):
        msg_id = (f[7] | f[8] << 8 | f[9] << 16) if len(f) >= HEADER_LEN_V2 + 2 and f[0] == 0xFD else -1
        if msg_id not in box_ids:
            if counters is not None:
                counters.reject("not_a_message", "not a MAVLink 2 box frame")
            continue
        end = min(HEADER_LEN_V2 + f[1], len(f))
        payloads.append(f[HEADER_LEN_V2:end].ljust(size, b"\0")[:size])
        sysids.append(f[5])
        fused.append(msg_id == fused_id)
        at.append(i)
    if payloads:
        p = np.frombuffer(b"".join(payloads), dtype=BOX_PAYLOAD)
        for i, part in zip(at, _box_parts(sysids, fused, p, counters), strict=True):
            out[i] = part
    return out


def decode_centers_2d(msg: Any) -> CentersPart:
    """LIF_CENTERS_2D message -> CentersPart; raises DecodeError."""
    n = int(msg.n_centers)
    header = _part_header(msg, n, MAX_CENTERS_PER_PACKET)
    data = _bytes_field(msg.records, CENTER_RECORDS_FIELD_B, msg.msgname)
    used_bits = n * CENTER_RECORD_BITS
    _check_unused_zero(data, (used_bits + 7) // 8, msg.msgname)
    if used_bits % 8 and data[used_bits // 8] >> (used_bits % 8):
        raise DecodeError("bad_count", f"{msg.msgname}: non-zero bits after the last record")
    codes = unpack_records(data, n, CENTER_LAYOUT)
    xy = np.stack([_signed_values(codes[:, 0], 14) + header.origin_xy_world_m[0],
                   _signed_values(codes[:, 1], 14) + header.origin_xy_world_m[1]], axis=1)
    return CentersPart(header, xy.reshape(n, 2), codes[:, 2] / SCORE_STEPS)


def decode_uncertainty_request(msg: Any) -> UncertaintyRequest:
    """LIF_UNCERTAINTY_REQUEST message -> UncertaintyRequest; raises DecodeError."""
    rows, cols, n_bytes = int(msg.rows), int(msg.cols), int(msg.n_bytes)
    if rows < 1 or cols < 1:
        raise DecodeError("bad_value", f"{msg.msgname}: grid {rows} x {cols}")
    if msg.cell_cm < 1:
        raise DecodeError("bad_value", f"{msg.msgname}: cell size 0")
    if n_bytes > MASK_DATA_FIELD_B:
        raise DecodeError("bad_count", f"{msg.msgname}: n_bytes {n_bytes} > {MASK_DATA_FIELD_B}")
    data = _bytes_field(msg.data, MASK_DATA_FIELD_B, msg.msgname)
    _check_unused_zero(data, n_bytes, msg.msgname)
    if msg.encoding == MASK_ENCODING_BITMAP:
        need = (rows * cols + 7) // 8
        if n_bytes != need:
            raise DecodeError("bad_count", f"{msg.msgname}: a {rows} x {cols} bitmap needs {need} bytes, got {n_bytes}")
        bits = np.unpackbits(np.frombuffer(data[:n_bytes], dtype=np.uint8), bitorder="little")
        if bits[rows * cols:].any():
            raise DecodeError("bad_count", f"{msg.msgname}: bits set after the last cell")
        mask = bits[:rows * cols].astype(bool).reshape(rows, cols)
    elif msg.encoding == MASK_ENCODING_RUNS:
        try:
            mask = runs_to_mask(data[:n_bytes], rows, cols)
        except ValueError as exc:
            raise DecodeError("bad_runs", f"{msg.msgname}: {exc}") from None
    else:
        raise DecodeError("bad_value", f"{msg.msgname}: unknown encoding {msg.encoding}")
    return UncertaintyRequest(sender_sysid=_sysid(msg), t_capture_us=int(msg.t_capture_us),
                              frame_seq=int(msg.frame_seq),
                              origin_xy_world_m=(msg.origin_x_cm * ORIGIN_STEP_M, msg.origin_y_cm * ORIGIN_STEP_M),
                              cell_m=msg.cell_cm / 100.0, mask=mask, threshold=msg.uncertainty_threshold / SCORE_STEPS)


def decode_node_status(msg: Any) -> NodeStatus:
    """LIF_NODE_STATUS message -> NodeStatus (extension fields absent on the wire read as 0)."""
    values = {n: int(getattr(msg, n)) for n in (*_STATUS_COUNTERS, *_STATUS_REJECTS, "latency_p50_ms",
                                                  "latency_max_ms", "peers_heard", "state", "cpu_load_pct")}
    return NodeStatus(frame_rate_hz=msg.frame_rate_chz / 100.0, sender_sysid=_sysid(msg), **values)


@functools.cache
def _decoders() -> dict[int, Any]:
    mod = mavlink_module()
    return {mod.MAVLINK_MSG_ID_LIF_BOXES_3D: decode_boxes, mod.MAVLINK_MSG_ID_LIF_FUSED_BOXES: decode_boxes,
            mod.MAVLINK_MSG_ID_LIF_CENTERS_2D: decode_centers_2d,
            mod.MAVLINK_MSG_ID_LIF_UNCERTAINTY_REQUEST: decode_uncertainty_request,
            mod.MAVLINK_MSG_ID_LIF_NODE_STATUS: decode_node_status}


def is_lif_message(msg: Any) -> bool:
    """True for one of our LIF_* message objects."""
    try:
        return msg.get_msgId() in _decoders()
    except (AttributeError, TypeError):
        return False


def decode_message(msg: Any, counters: RejectCounters | None = None) -> Decoded | None:
    """A parsed LIF message -> its decoded form, or None (reason counted) if it is malformed. Never raises."""
    counters = counters if counters is not None else RejectCounters()
    try:
        decoder = _decoders().get(msg.get_msgId())
    except Exception:  # the receive path must not raise on anything it is handed
        counters.reject("not_a_message", type(msg).__name__)
        return None
    if decoder is None:
        counters.reject("not_lif", str(getattr(msg, "msgname", "?")))
        return None
    try:
        out = decoder(msg)
    except DecodeError as exc:
        counters.reject(exc.reason, str(exc))
        return None
    except Exception as exc:  # a decoder bug must cost one packet, not the node
        counters.reject("decoder_error", f"{type(exc).__name__}: {exc}")
        return None
    counters.accept(out.kind)
    return out


def decode_accepted(msgs: Any, rejects: RejectCounters, counters: Any) -> list[tuple[Any, Decoded]]:
    """The LIF items of messages a signed link accepted, as (message, decoded) pairs, in the messages' order.

    Non-LIF messages count as ``counters["non_lif"]``; malformed LIF ones are counted in ``rejects``. Never
    raises. The same items, reasons and details as :func:`decode_message` message by message, with the box
    messages' records decoded in one numpy pass (:func:`_box_parts`: their records' refusals and acceptances
    are counted after the other messages').
    """
    msgs = list(msgs)
    out: list[tuple[Any, Decoded] | None] = []
    box_ids = box_message_ids()
    p = np.zeros(len(msgs), dtype=BOX_PAYLOAD)  # the box messages' payloads, in order
    boxes: list[tuple[int, Any]] = []  # (place in out, message) of each row of p
    for msg in msgs:
        if not is_lif_message(msg):
            counters["non_lif"] += 1
            continue
        if msg.get_msgId() in box_ids:
            try:
                _box_payload(msg, p[len(boxes)])
            except DecodeError as exc:  # a bad count, part or records field: as decode_message counts it
                rejects.reject(exc.reason, str(exc))
                continue
            except Exception:  # anything else: left to decode_message, which counts it as one packet
                pass
            else:
                boxes.append((len(out), msg))
                out.append(None)
                continue
        item = decode_message(msg, rejects)
        if item is not None:
            out.append((msg, item))
    if boxes:
        box_msgs = [m for _, m in boxes]
        try:
            parts = _box_parts([_sysid(m) for m in box_msgs], [_is_fused(m) for m in box_msgs], p[:len(boxes)],
                               _AsDecodeErrors(rejects))
        except Exception:  # a decoder bug must cost each packet what decode_message says, not the batch
            parts = [d if isinstance(d := decode_message(m, rejects), BoxesPart) else None for m in box_msgs]
        for (at, msg), part in zip(boxes, parts, strict=True):
            out[at] = (msg, part) if part is not None else None
    return [item for item in out if item is not None]


class _AsDecodeErrors:
    """``rejects`` as :func:`_box_parts` reports to it, each detail as :func:`decode_message` words it."""

    def __init__(self, rejects: RejectCounters) -> None:
        self.rejects = rejects

    def reject(self, reason: str, detail: str = "") -> None:
        self.rejects.reject(reason, str(DecodeError(reason, detail)))

    def accept(self, kind: str, n: int = 1) -> None:
        self.rejects.accept(kind, n)


class LifPacketDecoder:
    """Raw datagrams -> decoded LIF results, with its own MAVLink parser and reject counters.

    Each datagram is parsed on its own (bytes left over from a truncated frame are dropped and
    counted), so one bad datagram cannot corrupt the next. Non-LIF messages of the dialect are
    handed back in ``other``; frames that fail the parser (CRC, framing, unknown id) are rejects.
    Signature checks are not done here (see :mod:`lifcore.mavlink.secure_link`).
    """

    def __init__(self, srcsystem: int = 255, srccomponent: int = 190) -> None:
        new_mavlink(srcsystem, srccomponent)  # validates the ids now rather than on the first datagram
        self._ids = (srcsystem, srccomponent)
        self.counters = RejectCounters()
        self.other: deque[Any] = deque(maxlen=256)  # the latest non-LIF messages, for the caller to drain
        self.n_other = 0

    def _parser(self) -> Any:
        # a fresh parser per datagram (about 5 us): nothing of a bad datagram survives into the next
        mav = new_mavlink(*self._ids)
        mav.robust_parsing = True  # bad bytes come back as BAD_DATA instead of exceptions
        return mav

    def feed(self, datagram: bytes) -> list[Decoded]:
        """Parse one datagram; returns the LIF results it held (possibly none). Never raises."""
        out: list[Decoded] = []
        rejects_before = self.counters.total_rejects
        n_other = self.n_other
        try:
            data = bytes(datagram)
        except (TypeError, ValueError):
            self.counters.reject("not_bytes", type(datagram).__name__)
            return out
        mav = self._parser()
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on several malformed inputs
            self.counters.reject("parse_error", f"{type(exc).__name__}: {exc}")
            msgs = []
        if mav.buf_len() > 0:
            self.counters.reject("truncated", f"{mav.buf_len()} bytes of an incomplete frame")
        for msg in msgs:
            try:
                name = str(msg.get_type())
            except Exception:  # a parser object without a type: count it, keep going
                name = "?"
            if name == "BAD_DATA":
                self.counters.reject("bad_frame", str(getattr(msg, "reason", "")))
            elif name.startswith("UNKNOWN_"):
                self.counters.reject("unknown_id", name)
            elif is_lif_message(msg):
                decoded = decode_message(msg, self.counters)
                if decoded is not None:
                    out.append(decoded)
            else:
                self.other.append(msg)
                self.n_other += 1
        if not out and self.counters.total_rejects == rejects_before and self.n_other == n_other:
            self.counters.reject("no_frame", f"{len(data)} bytes without a MAVLink frame")
        return out


def packets_for(n_boxes: int = 0, n_centers: int = 0) -> tuple[int, int]:
    """(box packets, centre packets) a frame with that many boxes and centres needs."""
    return (len(_split(n_boxes, MAX_BOXES_PER_PACKET, "boxes")),
            len(_split(n_centers, MAX_CENTERS_PER_PACKET, "centres")))
