"""Payload sizes of the LIF messages, computed from the XML itself, and wire-size tables.

mavgen does not check that a message fits MAVLink's 255-byte payload: a 256-byte
definition generates, and then fails at pack time once it is full.
:func:`check_payload_sizes` catches it first (``generate_bindings`` calls it).

Wire size of one MAVLink 2 frame = payload after trailing-zero truncation
+ 10 (header) + 2 (CRC) [+ 13 (signature)].
"""

from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from lifcore.errors import LifError

MAX_PAYLOAD_B = 255
HEADER_B = 10
CRC_B = 2
SIGNATURE_B = 13
FRAMING_B = HEADER_B + CRC_B

TYPE_SIZES_B = {
    "char": 1, "int8_t": 1, "uint8_t": 1, "uint8_t_mavlink_version": 1,
    "int16_t": 2, "uint16_t": 2,
    "int32_t": 4, "uint32_t": 4, "float": 4,
    "int64_t": 8, "uint64_t": 8, "double": 8,
}  # fmt: skip

_FIELD_TYPE_RE = re.compile(r"^([a-z0-9_]+)(?:\[(\d+)\])?$")

DEFAULT_XML = Path(__file__).with_name("lif.xml")


class PayloadTooLargeError(LifError, ValueError):
    """A message definition whose full payload exceeds 255 bytes."""


@dataclass(frozen=True)
class FieldSize:
    """One field of a message definition, as written in the XML."""

    name: str
    type: str  # element type, e.g. uint8_t
    count: int  # array length; 1 for a scalar
    extension: bool

    @property
    def size_b(self) -> int:
        return TYPE_SIZES_B[self.type] * self.count


@dataclass(frozen=True)
class MessageSize:
    """A message's fields and its maximum payload (extensions included)."""

    name: str
    msg_id: int
    fields: tuple[FieldSize, ...]

    @property
    def max_payload_b(self) -> int:
        return sum(f.size_b for f in self.fields)

    @property
    def base_payload_b(self) -> int:
        """Payload of the fields before ``<extensions/>``."""
        return sum(f.size_b for f in self.fields if not f.extension)


def message_sizes(xml_path: str | os.PathLike[str] = DEFAULT_XML) -> list[MessageSize]:
    """Every message defined in ``xml_path`` itself (not its includes), with its field sizes.

    Raises ValueError naming the file, message and field for an unknown type or a bad definition.
    """
    xml_path = Path(xml_path)
    try:
        root = ET.parse(xml_path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ValueError(f"{xml_path}: cannot read the dialect XML: {exc}") from exc
    out = []
    for msg in root.iter("message"):
        name = msg.get("name", "?")
        try:
            msg_id = int(msg.get("id", ""))
        except ValueError:
            raise ValueError(f"{xml_path}: message {name}: id {msg.get('id')!r} is not an integer") from None
        fields = []
        extension = False
        for el in msg:
            if el.tag == "extensions":
                extension = True
            elif el.tag == "field":
                fname = el.get("name", "?")
                m = _FIELD_TYPE_RE.match(el.get("type", "").strip())
                if not m or m.group(1) not in TYPE_SIZES_B:
                    raise ValueError(f"{xml_path}: message {name} field {fname}: unknown type {el.get('type')!r}")
                count = int(m.group(2)) if m.group(2) else 1
                if count < 1:
                    raise ValueError(f"{xml_path}: message {name} field {fname}: array length must be >= 1")
                fields.append(FieldSize(fname, m.group(1), count, extension))
        out.append(MessageSize(name, msg_id, tuple(fields)))
    return out


def check_payload_sizes(xml_path: str | os.PathLike[str] = DEFAULT_XML) -> list[MessageSize]:
    """Raise PayloadTooLargeError if any message of ``xml_path`` can exceed 255 payload bytes; else return them."""
    sizes = message_sizes(xml_path)
    too_big = [m for m in sizes if m.max_payload_b > MAX_PAYLOAD_B]
    if too_big:
        detail = ", ".join(f"{m.name} (id {m.msg_id}): {m.max_payload_b} bytes" for m in too_big)
        raise PayloadTooLargeError(
            f"{xml_path}: payload over the MAVLink limit of {MAX_PAYLOAD_B} bytes: {detail}; "
            "shorten the arrays or split the message")
    return sizes


def frame_bytes(payload_b: int, signed: bool = True) -> int:
    """Bytes of one MAVLink 2 frame on the wire for a payload of ``payload_b`` bytes (after truncation)."""
    return max(payload_b, 1) + FRAMING_B + (SIGNATURE_B if signed else 0)


def paper_bytes(n_centers: int, n_boxes: int) -> int:
    """The LIF paper's communication volume: K 2D centres as 3 float32, K-hat 3D boxes as 8 float32."""
    return n_centers * 3 * 4 + n_boxes * 8 * 4


def paper_log2(n_centers: int, n_boxes: int) -> float:
    """log2 of :func:`paper_bytes` (what the paper reports); -inf for an empty frame."""
    b = paper_bytes(n_centers, n_boxes)
    return math.log2(b) if b > 0 else float("-inf")


# --- records and frames on the wire ---------------------------------------------------------------------------------

# bits per record of the messages whose last field is a packed record array (the layouts live in codec.py;
# a test pins that they agree)
RECORD_BITS = {"LIF_BOXES_3D": 80, "LIF_FUSED_BOXES": 80, "LIF_CENTERS_2D": 36}
FRAME_GRID_BOXES = (0, 1, 5, 10, 20, 50, 100)
FRAME_GRID_CENTERS = (0, 10, 50)


@dataclass(frozen=True)
class RecordMessage:
    """A message made of a fixed header and a trailing array of bit-packed records."""

    name: str
    header_b: int
    array_b: int
    record_bits: int

    @property
    def max_records(self) -> int:
        return self.array_b * 8 // self.record_bits

    def payload_b(self, k: int) -> int:
        """Payload bytes with k records, when the last record's top byte is non-zero (else fewer: truncation)."""
        if not 0 <= k <= self.max_records:
            raise ValueError(f"{self.name} holds 0..{self.max_records} records, got {k}")
        return self.header_b + (k * self.record_bits + 7) // 8

    def frame_b(self, k: int, signed: bool = True) -> int:
        return frame_bytes(self.payload_b(k), signed)


def record_messages(xml_path: str | os.PathLike[str] = DEFAULT_XML) -> dict[str, RecordMessage]:
    """The record-array messages of the dialect, with header and array sizes read from the XML."""
    out = {}
    for m in message_sizes(xml_path):
        if m.name in RECORD_BITS:
            last = m.fields[-1]
            if last.type != "uint8_t" or last.count == 1 or last.extension:
                raise ValueError(f"{xml_path}: {m.name} must end with a uint8_t array (got {last.name})")
            out[m.name] = RecordMessage(m.name, m.max_payload_b - last.size_b, last.size_b, RECORD_BITS[m.name])
    return out


def _parts(n: int, per_packet: int) -> list[int]:
    full, rest = divmod(n, per_packet)
    return [per_packet] * full + ([rest] if rest else [])


def frame_wire_bytes(n_centers: int, n_boxes: int, signed: bool = True,
                     xml_path: str | os.PathLike[str] = DEFAULT_XML) -> int:
    """Bytes on the wire for one agent-frame of K centres and K-hat boxes, as the codec splits them.

    What a node sends (``codec.encode_frame``): LIF_BOXES_3D packets if it has boxes, LIF_CENTERS_2D
    packets if it has centres, and one empty LIF_BOXES_3D packet when it has neither.
    """
    rec = record_messages(xml_path)
    boxes, centers = rec["LIF_BOXES_3D"], rec["LIF_CENTERS_2D"]
    if n_boxes == 0 and n_centers == 0:
        return boxes.frame_b(0, signed)
    total = sum(boxes.frame_b(k, signed) for k in _parts(n_boxes, boxes.max_records))
    return total + sum(centers.frame_b(k, signed) for k in _parts(n_centers, centers.max_records))


@dataclass(frozen=True)
class FrameRow:
    """One row of the bandwidth grid: our wire bytes next to the paper's float32 figure."""

    n_centers: int
    n_boxes: int
    wire_b: int  # signed MAVLink 2 frames, everything included
    wire_unsigned_b: int
    paper_b: int

    @property
    def wire_log2(self) -> float:
        return math.log2(self.wire_b)

    @property
    def paper_log2(self) -> float:
        return paper_log2(self.n_centers, self.n_boxes)

    @property
    def ratio(self) -> float:
        """Our bytes over the paper's (nan for an empty frame)."""
        return self.wire_b / self.paper_b if self.paper_b else float("nan")


def frame_grid(boxes: tuple[int, ...] = FRAME_GRID_BOXES, centers: tuple[int, ...] = FRAME_GRID_CENTERS,
               xml_path: str | os.PathLike[str] = DEFAULT_XML) -> list[FrameRow]:
    """The bandwidth grid over K-hat boxes x K centres."""
    return [FrameRow(k, kh, frame_wire_bytes(k, kh, True, xml_path), frame_wire_bytes(k, kh, False, xml_path),
                     paper_bytes(k, kh)) for k in centers for kh in boxes]


def markdown_frame_table(rows: list[FrameRow]) -> str:
    """The grid as a markdown table (for the README)."""
    lines = ["| 3D boxes K̂ | 2D centres K | ours: bytes on the wire (signed) | log2 | paper float32 bytes | log2 "
             "| ours / paper |", "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        paper_l = f"{r.paper_log2:.2f}" if r.paper_b else "–"
        ratio = f"{r.ratio:.2f}" if r.paper_b else "–"
        lines.append(f"| {r.n_boxes} | {r.n_centers} | {r.wire_b} | {r.wire_log2:.2f} | {r.paper_b} | {paper_l} "
                     f"| {ratio} |")
    return "\n".join(lines)


def sizes_report(xml_path: str | os.PathLike[str] = DEFAULT_XML) -> dict:
    """Everything ``lif mavlink sizes`` prints, as plain data (also its ``--json``)."""
    msgs = check_payload_sizes(xml_path)
    rec = record_messages(xml_path)
    return {
        "framing_b": {"header": HEADER_B, "crc": CRC_B, "signature": SIGNATURE_B},
        "messages": [{"name": m.name, "id": m.msg_id, "max_payload_b": m.max_payload_b,
                      "base_payload_b": m.base_payload_b, "max_frame_signed_b": frame_bytes(m.max_payload_b)}
                     for m in msgs],
        "records": {r.name: [{"k": k, "payload_b": r.payload_b(k), "frame_b": r.frame_b(k, False),
                              "frame_signed_b": r.frame_b(k, True),
                              "signed_b_per_record": round(r.frame_b(k, True) / k, 3) if k else None}
                             for k in range(r.max_records + 1)] for r in rec.values()},
        "uncertainty_request": _mask_sizes(msgs),
        "frames": [{"n_centers": r.n_centers, "n_boxes": r.n_boxes, "wire_b": r.wire_b,
                    "wire_unsigned_b": r.wire_unsigned_b, "wire_log2": round(r.wire_log2, 3),
                    "paper_b": r.paper_b, "paper_log2": round(r.paper_log2, 3) if r.paper_b else None}
                   for r in frame_grid(xml_path=xml_path)],
    }


MASK_GRIDS = ((16, 16), (32, 32), (42, 42))


def _mask_sizes(msgs: list[MessageSize]) -> dict:
    """Header bytes of LIF_UNCERTAINTY_REQUEST and its signed frame for full bitmaps of common grids."""
    req = next((m for m in msgs if m.name == "LIF_UNCERTAINTY_REQUEST"), None)
    if req is None:
        return {}
    header_b = req.max_payload_b - req.fields[-1].size_b
    return {"header_b": header_b, "data_max_b": req.fields[-1].size_b,
            "bitmap_frame_signed_b": {f"{r}x{c}": frame_bytes(header_b + (r * c + 7) // 8) for r, c in MASK_GRIDS}}


def format_sizes_report(report: dict) -> str:
    """Human-readable text of :func:`sizes_report`."""
    out = [f"MAVLink 2 frame = payload (trailing zeros stripped) + {HEADER_B} header + {CRC_B} CRC "
           f"(+ {SIGNATURE_B} signature)", "", "message                   id     max payload  base  max signed frame"]
    for m in report["messages"]:
        out.append(f"{m['name']:<24} {m['id']:>6} {m['max_payload_b']:>9} B {m['base_payload_b']:>5} "
                   f"{m['max_frame_signed_b']:>10} B")
    for name, rows in report["records"].items():
        out += ["", f"{name}: k records -> payload / frame / signed frame (bytes), signed bytes per record"]
        for r in rows:
            per = f"{r['signed_b_per_record']:.2f}" if r["signed_b_per_record"] else "-"
            out.append(f"  k={r['k']:>3}  {r['payload_b']:>4}  {r['frame_b']:>4}  {r['frame_signed_b']:>4}  {per:>6}")
    u = report.get("uncertainty_request")
    if u:
        grids = ", ".join(f"{g}: {b} B" for g, b in u["bitmap_frame_signed_b"].items())
        out += ["", f"LIF_UNCERTAINTY_REQUEST: payload = {u['header_b']} + n_bytes (n_bytes <= {u['data_max_b']}); "
                f"signed frame with a full bitmap: {grids}; run lengths are used when shorter"]
    rows = [FrameRow(f["n_centers"], f["n_boxes"], f["wire_b"], f["wire_unsigned_b"], f["paper_b"])
            for f in report["frames"]]
    out += ["", "Per agent-frame: our bytes on the wire vs the paper's K*3*4 + K̂*8*4 float32 bytes", "",
            markdown_frame_table(rows)]
    return "\n".join(out)
