"""The ground station's durable store, one transaction per aggregated frame: :class:`Store` is the interface,
:class:`GcsStore` the embedded SQLite file (WAL; the default), :class:`gcs.store_pg.PgStore` a PostgreSQL schema
(``postgresql://...`` URLs; PostGIS footprints where the server has it). :func:`gcs.stores.open_store` picks by the
name.

Tables (schema version :data:`SCHEMA_VERSION`; ``MIGRATIONS[i]`` takes a db from version ``i`` to ``i + 1``):

- ``messages``: every accepted LIF message, ``raw`` = the exact received frame bytes (MAVLink framing and
  signature included); ``frame_id`` = the aggregated frame it was committed with (v2; NULL for v1 rows).
  Times are Unix microseconds (``t_rx_us`` ground-station receive time, ``t_capture_us`` the UAV's capture time).
- ``frames``: one aggregated world picture: ``t_us`` (Unix µs), ``n_objects``, ``uavs`` (JSON list of the
  contributing sysids), ``tracker_state``: a snapshot of the tracker after this frame (JSON object), or JSON
  ``null`` (v5) for a frame between snapshots. A restart resumes from the newest snapshot and replays the frames
  after it from their stored messages (:meth:`Store.last_snapshot`; the ground station snapshots every few
  instants: the whole tracker is ~0.7 MB at 200 UAVs -- its columns as base64, tracker state version 2 --
  too much to write with every instant).
- ``object_blocks`` (v6; v1-v5 had ``objects``, one row per object, moved into blocks by v6): the frame's
  aggregated objects in ONE row, sorted by track id: ``n`` objects, ``max_track_id``, and one array per field --
  ``track_id`` (little-endian int64 BLOB), box centre ``x``, ``y``, ``z``, size ``l``, ``w``, ``h`` with l along
  the heading, ``yaw`` radians counter-clockwise from +x (east), ``score``, velocity ``vx``, ``vy`` m/s (each a
  little-endian float64 BLOB), in the world frame (local ENU metres around the geodetic origin); ``seen_by`` the
  JSON list of each object's list of sysids. PostgreSQL keeps the same columns as ``bigint[]`` /
  ``double precision[]`` / ``jsonb`` (``unnest`` gives the rows in SQL). Why: an instant of 200 UAVs holds ~4,000
  objects, whose rows were most of the station's store time; a frame without objects may have no block.
- ``uav_status``: LIF_NODE_STATUS reports, the NodeStatus fields as a JSON object (``frame_id`` from v2).
- ``handover`` (v4): a sharded station's tracks near a neighbour's core at each frame (``track_id`` the swarm-wide
  id, centre ``x``, ``y`` m and velocity ``vx``, ``vy`` m/s world ENU, ``owned`` 1 when the centre is in this
  shard's core), written with the frame; neighbouring shards read them to keep one identity per object across
  the border (:mod:`gcs.shards`). Empty for a station that is not a shard.
- ``signing_streams`` (v3): the receiver's MAVLink signing high-water mark per (``link_id``, ``sysid``, ``compid``)
  stream, ``timestamp_10us`` in 10 µs units since 2015-01-01 (the signing clock). Written in the same transaction
  as the frame those messages admitted, and on shutdown; a restarted station resumes them, so a frame at or
  before its stream's mark is rejected as a replay (and a known stream gets no 60 s new-stream window again).

Indices (v5): only on keys that grow with time (ids, ``t_us``, ``t_rx_us``, ``frame_id``), so that the rows of
one instant land on the last page of each index. v1's per-track and per-sender indices (``objects_track``,
``messages_sender``, ``uav_status_sysid``) took one scattered page per track / UAV per instant (~2000 pages of
WAL per commit at 100 UAVs, growing with the file) and no reader used them; a per-track or per-UAV query now
goes through ``frame_id`` or scans.

Durability: ``journal_mode=WAL`` + ``synchronous=FULL``: when :meth:`GcsStore.commit_frame` returns, the frame,
its objects, messages and statuses are on disk (the WAL is fsynced at every COMMIT) and survive a kill -9 or a
power cut; an interrupted transaction leaves nothing behind. Cost measured on the dev machine (ext4 on a virtual
disk), a frame of 20 objects + 5 messages: median 0.43 ms, p90 0.62 ms, p99 1.5 ms per commit with FULL, against
0.18 / 0.29 / 2.8 ms with NORMAL (which may lose the last commits on power loss) -- noise next to a 100 ms frame.
Checkpoints: SQLite moves the WAL into the database file inside whichever commit passes 1,000 WAL pages; the
ground station instead calls :meth:`Store.defer_checkpoints` and :meth:`Store.checkpoint` when no instant waits
(``GroundStation(idle_upkeep=True)``), so that no instant's commit pays for copying its predecessors' pages.

One :class:`GcsStore` is one connection guarded by a lock, so the aggregator thread and a web/export thread may
share it. Other processes may read (and export) concurrently: WAL readers never block the writer.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sqlite3
import threading
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from numbers import Integral, Real
from pathlib import Path
from typing import Any, Self

import numpy as np

from gcs.footprint import BBox, check_bbox, intersects_bbox
from lifcore.clock import now_us
from lifcore.errors import LifError

__all__ = [
    "MIGRATIONS",
    "OBJECT_FIELDS",
    "SCHEMA_VERSION",
    "FrameRecord",
    "GcsStore",
    "HandoverRow",
    "MessageRow",
    "ObjectBlock",
    "ObjectColumns",
    "ObjectRow",
    "SchemaVersionError",
    "StatusRow",
    "Store",
    "StoreError",
    "is_postgres_url",
]

_INT64_MAX = 2**63 - 1
PAGE_SIZE_BYTES = 16384  # of a new SQLite file (GcsStore)
BUSY_TIMEOUT_MS = 5000  # bounded wait for another process's write lock (e.g. an exporter migrating the file)

# --- schema ---------------------------------------------------------------------------------------------------------

_V1 = """
CREATE TABLE schema_version (
    version INTEGER PRIMARY KEY,
    applied_us INTEGER NOT NULL
);
CREATE TABLE frames (
    id INTEGER PRIMARY KEY,
    t_us INTEGER NOT NULL,
    n_objects INTEGER NOT NULL CHECK (n_objects >= 0),
    uavs TEXT NOT NULL,
    tracker_state TEXT NOT NULL
);
CREATE INDEX frames_t_us ON frames (t_us);
CREATE TABLE objects (
    frame_id INTEGER NOT NULL REFERENCES frames (id) ON DELETE CASCADE,
    track_id INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    l REAL NOT NULL, w REAL NOT NULL, h REAL NOT NULL,
    yaw REAL NOT NULL,
    score REAL NOT NULL,
    seen_by TEXT NOT NULL,
    PRIMARY KEY (frame_id, track_id)
);
CREATE INDEX objects_track ON objects (track_id, frame_id);
CREATE TABLE messages (
    id INTEGER PRIMARY KEY,
    t_rx_us INTEGER NOT NULL,
    sender_sysid INTEGER NOT NULL CHECK (sender_sysid BETWEEN 0 AND 255),
    msg_type TEXT NOT NULL,
    t_capture_us INTEGER,
    frame_seq INTEGER,
    part_index INTEGER,
    part_count INTEGER,
    n_records INTEGER NOT NULL DEFAULT 0,
    wire_bytes INTEGER NOT NULL,
    raw BLOB NOT NULL
);
CREATE INDEX messages_t_rx ON messages (t_rx_us);
CREATE INDEX messages_sender ON messages (sender_sysid, t_rx_us);
CREATE TABLE uav_status (
    id INTEGER PRIMARY KEY,
    t_rx_us INTEGER NOT NULL,
    sysid INTEGER NOT NULL CHECK (sysid BETWEEN 0 AND 255),
    status TEXT NOT NULL
);
CREATE INDEX uav_status_sysid ON uav_status (sysid, t_rx_us);
"""

# v2: object velocities (from the tracker's motion model) and the link from messages / statuses to their frame.
_V2 = """
ALTER TABLE objects ADD COLUMN vx REAL NOT NULL DEFAULT 0.0;
ALTER TABLE objects ADD COLUMN vy REAL NOT NULL DEFAULT 0.0;
ALTER TABLE messages ADD COLUMN frame_id INTEGER REFERENCES frames (id) ON DELETE SET NULL;
ALTER TABLE uav_status ADD COLUMN frame_id INTEGER REFERENCES frames (id) ON DELETE SET NULL;
CREATE INDEX messages_frame ON messages (frame_id);
CREATE INDEX uav_status_frame ON uav_status (frame_id);
"""

# v3: the signed link's per-stream timestamps, so that a restart does not accept replays of what it stored.
_V3 = """
CREATE TABLE signing_streams (
    link_id INTEGER NOT NULL CHECK (link_id BETWEEN 0 AND 255),
    sysid INTEGER NOT NULL CHECK (sysid BETWEEN 0 AND 255),
    compid INTEGER NOT NULL CHECK (compid BETWEEN 0 AND 255),
    timestamp_10us INTEGER NOT NULL CHECK (timestamp_10us >= 0),
    PRIMARY KEY (link_id, sysid, compid)
);
"""

# v4: the tracks a shard hands over to its neighbours (gcs.shards), one row per track near a border per frame.
_V4 = """
CREATE TABLE handover (
    frame_id INTEGER NOT NULL REFERENCES frames (id) ON DELETE CASCADE,
    track_id INTEGER NOT NULL,
    t_us INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL,
    vx REAL NOT NULL, vy REAL NOT NULL,
    owned INTEGER NOT NULL CHECK (owned IN (0, 1)),
    PRIMARY KEY (frame_id, track_id)
);
CREATE INDEX handover_t_us ON handover (t_us);
"""

# v5: the write path at swarm scale. The indices whose keys scatter one instant's rows over the file go (nothing
# read through them); frames.tracker_state may be JSON null (a frame between tracker snapshots).
_V5 = """
DROP INDEX objects_track;
DROP INDEX messages_sender;
DROP INDEX uav_status_sysid;
"""

# v6: one row per instant for its objects: the columns as arrays (little-endian int64 / float64 BLOBs; seen_by one
# JSON list of lists) instead of one row per object. At 200 UAVs an instant holds ~4,000 objects, and their rows
# (~2.7 us each in SQLite's insert path) were two thirds of the station's store time per instant; one row of
# 13 BLOBs costs a sixth of it. The rows of v1-v5 frames move into blocks (sorted by track id, as they were read)
# with the aggregates of :func:`register_migration_functions`.
_V6 = """
CREATE TABLE object_blocks (
    frame_id INTEGER PRIMARY KEY REFERENCES frames (id) ON DELETE CASCADE,
    n INTEGER NOT NULL CHECK (n >= 0),
    max_track_id INTEGER,
    track_id BLOB NOT NULL,
    x BLOB NOT NULL, y BLOB NOT NULL, z BLOB NOT NULL,
    l BLOB NOT NULL, w BLOB NOT NULL, h BLOB NOT NULL,
    yaw BLOB NOT NULL,
    score BLOB NOT NULL,
    seen_by TEXT NOT NULL,
    vx BLOB NOT NULL, vy BLOB NOT NULL
);
INSERT INTO object_blocks (frame_id, n, max_track_id, track_id, x, y, z, l, w, h, yaw, score, seen_by, vx, vy)
SELECT frame_id, count(*), max(track_id), lif_i64_block(track_id, track_id), lif_f64_block(track_id, x),
       lif_f64_block(track_id, y), lif_f64_block(track_id, z), lif_f64_block(track_id, l), lif_f64_block(track_id, w),
       lif_f64_block(track_id, h), lif_f64_block(track_id, yaw), lif_f64_block(track_id, score),
       lif_json_block(track_id, seen_by), lif_f64_block(track_id, vx), lif_f64_block(track_id, vy)
FROM objects GROUP BY frame_id;
DROP TABLE objects;
"""

# Ordered: MIGRATIONS[i] upgrades a db at version i to version i + 1 (version 0 = empty file). Append only.
MIGRATIONS: list[str] = [_V1, _V2, _V3, _V4, _V5, _V6]
SCHEMA_VERSION = len(MIGRATIONS)


class StoreError(LifError):
    """The store cannot do what was asked (bad input, unreadable or foreign file, disk error)."""


class SchemaVersionError(StoreError):
    """The db's schema is newer than this code (or the file is not a LIF ground-station db)."""


# --- rows -----------------------------------------------------------------------------------------------------------

def _plain_int(value: Any, lo: int = 0, hi: int = _INT64_MAX) -> bool:
    """A plain in-range int: what :func:`_int` would return unchanged (the fast path of the row checks)."""
    return type(value) is int and lo <= value <= hi


def _int(value: Any, name: str, lo: int = 0, hi: int = _INT64_MAX) -> int:
    if type(value) is int and lo <= value <= hi:  # fast path: the same value the checks below return
        return value
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise StoreError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    v = int(value)
    if not lo <= v <= hi:
        raise StoreError(f"{name} = {v} is outside [{lo}, {hi}]")
    return v


def _opt_int(value: Any, name: str) -> int | None:
    return None if value is None else _int(value, name)


def _float(value: Any, name: str, lo: float = -math.inf) -> float:
    if type(value) is float and math.isfinite(value) and value >= lo:  # fast path, same result
        return value
    if isinstance(value, bool) or not isinstance(value, Real):
        raise StoreError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < lo:
        raise StoreError(f"{name} = {v} must be finite" + (f" and >= {lo}" if lo > -math.inf else ""))
    return v


def _sysids(values: Any, name: str) -> tuple[int, ...]:
    if type(values) is tuple and all(type(v) is int and 0 <= v <= 255 for v in values):  # fast path
        return values
    if isinstance(values, str | bytes) or not hasattr(values, "__iter__"):
        raise StoreError(f"{name} must be a sequence of sysids, got {type(values).__name__}")
    return tuple(_int(v, f"{name} entry", 0, 255) for v in values)


def _json_default(obj: Any) -> Any:
    """numpy scalars and arrays (what a tracker state naturally holds) as plain JSON values."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _to_json(value: Any, name: str) -> str:
    try:
        return json.dumps(value, default=_json_default, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{name} is not storable as JSON ({exc}); use plain numbers, strings, lists and dicts "
                         "with finite floats") from exc


def _plain_message(t_rx_us: Any, sender_sysid: Any, msg_type: Any, raw: Any, n_records: Any,
                   optional: tuple[Any, ...]) -> bool:
    """Plain valid values of a :class:`MessageRow`, which its checks keep as they are (``optional``: the fields
    that may be None): the fast path of its constructor and of :meth:`MessageRow.of_part`."""
    return bool(type(raw) is bytes and raw and type(msg_type) is str and 0 < len(msg_type) <= 64
                and _plain_int(t_rx_us) and _plain_int(sender_sysid, 0, 255) and _plain_int(n_records)
                and all(v is None or _plain_int(v) for v in optional))


@dataclass(frozen=True)
class MessageRow:
    """One accepted LIF message as received: ``raw`` is the exact frame (framing and signature included).

    ``t_rx_us``: ground-station receive time, Unix µs; ``t_capture_us``: the UAV's capture time (Unix µs) for
    box/centre parts, None otherwise; ``n_records``: boxes / centres carried; ``wire_bytes`` defaults to len(raw).
    """

    t_rx_us: int
    sender_sysid: int
    msg_type: str
    raw: bytes
    t_capture_us: int | None = None
    frame_seq: int | None = None
    part_index: int | None = None
    part_count: int | None = None
    n_records: int = 0
    wire_bytes: int | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if _plain_message(self.t_rx_us, self.sender_sysid, self.msg_type, self.raw, self.n_records,
                          (self.t_capture_us, self.frame_seq, self.part_index, self.part_count, self.wire_bytes)):
            # fast path (every row the station makes): plain valid values, which the checks below keep as they are
            if self.wire_bytes is None:
                set_(self, "wire_bytes", len(self.raw))
            return
        set_(self, "t_rx_us", _int(self.t_rx_us, "message t_rx_us"))
        set_(self, "sender_sysid", _int(self.sender_sysid, "message sender_sysid", 0, 255))
        if not isinstance(self.msg_type, str) or not 0 < len(self.msg_type) <= 64:
            raise StoreError(f"message msg_type must be a non-empty string of <= 64 characters, got {self.msg_type!r}")
        if not isinstance(self.raw, bytes | bytearray | memoryview) or len(self.raw) == 0:
            raise StoreError(f"message raw must be the non-empty received bytes, got {type(self.raw).__name__}")
        set_(self, "raw", bytes(self.raw))
        for name in ("t_capture_us", "frame_seq", "part_index", "part_count"):
            set_(self, name, _opt_int(getattr(self, name), f"message {name}"))
        set_(self, "n_records", _int(self.n_records, "message n_records"))
        set_(self, "wire_bytes", len(self.raw) if self.wire_bytes is None else _int(self.wire_bytes, "wire_bytes"))

    @classmethod
    def of_part(cls, t_rx_us: int, sender_sysid: int, msg_type: str, raw: bytes, t_capture_us: int, frame_seq: int,
                part_index: int, part_count: int, n_records: int) -> MessageRow:
        """The row ``MessageRow(...)`` makes of a received box part's values, made without the frozen dataclass's
        per-field setattr where they are plain valid values (the station's ~400 parts per instant at 200 UAVs);
        anything else goes through the checking constructor."""
        if _plain_message(t_rx_us, sender_sysid, msg_type, raw, n_records,
                          (t_capture_us, frame_seq, part_index, part_count)):
            row = object.__new__(cls)
            row.__dict__.update(t_rx_us=t_rx_us, sender_sysid=sender_sysid, msg_type=msg_type, raw=raw,
                                t_capture_us=t_capture_us, frame_seq=frame_seq, part_index=part_index,
                                part_count=part_count, n_records=n_records, wire_bytes=len(raw))
            return row
        return cls(t_rx_us, sender_sysid, msg_type, raw, t_capture_us, frame_seq, part_index, part_count, n_records)

    @classmethod
    def from_decoded(cls, t_rx_us: int, raw: bytes, decoded: Any) -> MessageRow:
        """From the received bytes and what ``lifcore.mavlink.codec`` decoded of them (BoxesPart, CentersPart,
        UncertaintyRequest, NodeStatus: read by attribute, so this module imports no codec)."""
        header = getattr(decoded, "header", None)
        src = header if header is not None else decoded
        n = 0
        for name in ("boxes_world", "centres_xy_world_m"):
            arr = getattr(decoded, name, None)
            if arr is not None:
                n = len(arr)
        return cls(t_rx_us, getattr(src, "sender_sysid", 0), str(getattr(decoded, "kind", type(decoded).__name__)),
                   raw, getattr(src, "t_capture_us", None), getattr(src, "frame_seq", None),
                   getattr(src, "part_index", None), getattr(src, "part_count", None), n)


@dataclass(frozen=True)
class ObjectRow:
    """One aggregated object of a frame, world ENU metres / radians (yaw CCW from +x), velocity m/s."""

    track_id: int
    x: float
    y: float
    z: float
    l: float
    w: float
    h: float
    yaw: float
    score: float
    seen_by: tuple[int, ...]
    vx: float = 0.0
    vy: float = 0.0

    def __post_init__(self) -> None:
        x, y, z, l, w, h, yaw, score, vx, vy = (self.x, self.y, self.z, self.l, self.w, self.h, self.yaw,
                                                self.score, self.vx, self.vy)
        if (type(x) is float and type(y) is float and type(z) is float and type(l) is float and type(w) is float
                and type(h) is float and type(yaw) is float and type(score) is float and type(vx) is float
                and type(vy) is float and math.isfinite(x + y + z + l + w + h + yaw + score + vx + vy)
                and l >= 0.0 and w >= 0.0 and h >= 0.0 and _plain_int(self.track_id, -_INT64_MAX)
                and type(self.seen_by) is tuple and all(type(v) is int and 0 <= v <= 255 for v in self.seen_by)):
            # fast path (every row the station makes): plain valid values, which the checks below keep as they
            # are (a finite sum means every term is finite)
            return
        set_ = object.__setattr__
        set_(self, "track_id", _int(self.track_id, "object track_id", -_INT64_MAX, _INT64_MAX))
        for name in ("x", "y", "z", "yaw", "score", "vx", "vy"):
            set_(self, name, _float(getattr(self, name), f"object {name}"))
        for name in ("l", "w", "h"):
            set_(self, name, _float(getattr(self, name), f"object {name}", lo=0.0))
        set_(self, "seen_by", _sysids(self.seen_by, "object seen_by"))


OBJECT_FIELDS = ("track_id", "x", "y", "z", "l", "w", "h", "yaw", "score", "seen_by", "vx", "vy")


class ObjectColumns:
    """The aggregated objects of one frame as checked columns: ``track_ids`` (N,) int64, ``boxes_world`` (N, 7)
    float64 ``[x, y, z, l, w, h, yaw]``, ``scores`` (N,), ``seen_by`` (N tuples of sysids), ``velocities_xy_m_s``
    (N, 2) m/s -- row k of each is object k. What :meth:`Store.commit_frame` writes: ~4,000 objects per instant at
    200 UAVs go into one block row of arrays (:class:`ObjectBlock`) without an object per row."""

    __slots__ = ("boxes_world", "scores", "seen_by", "track_ids", "velocities_xy_m_s")

    def __init__(self, track_ids: np.ndarray, boxes_world: np.ndarray, scores: np.ndarray,
                 seen_by: list[tuple[int, ...]], velocities_xy_m_s: np.ndarray) -> None:
        # the checked arrays of :meth:`of_arrays` / :meth:`of_rows` (use those)
        self.track_ids, self.boxes_world, self.scores = track_ids, boxes_world, scores
        self.seen_by, self.velocities_xy_m_s = seen_by, velocities_xy_m_s

    @classmethod
    def of_arrays(cls, track_ids: Sequence[int], boxes_world: Any, scores: Any, seen_by: Sequence[tuple[int, ...]],
                  velocity_xy_m_s: Any) -> ObjectColumns:
        """N objects from track ids (N,), boxes (N, 7) ``[x, y, z, l, w, h, yaw]``, scores (N,), seen_by (N tuples
        of sysids), velocities (N, 2) m/s: the values the rows ``ObjectRow(...)`` makes one at a time would hold,
        checked once over the arrays. Values that fail a check go through the constructor row by row, which names
        the bad one (StoreError)."""
        b = np.asarray(boxes_world, dtype=np.float64).reshape(-1, 7)
        s = np.asarray(scores, dtype=np.float64).reshape(-1)
        v = np.asarray(velocity_xy_m_s, dtype=np.float64).reshape(-1, 2)
        seen = list(seen_by)
        int_array = isinstance(track_ids, np.ndarray) and track_ids.dtype.kind in "iu"
        ids_list = None if int_array else list(track_ids)
        n_ids = len(track_ids) if int_array else len(ids_list)  # type: ignore[arg-type]
        n = len(b)
        if not (n_ids == len(s) == len(v) == len(seen) == n):
            raise StoreError(f"object arrays of different lengths: {n_ids} ids, {n} boxes, {len(s)} scores, "
                             f"{len(seen)} seen_by, {len(v)} velocities")
        ids: np.ndarray | None = None
        if int_array:
            t = np.asarray(track_ids)
            if not n or (int(t.min()) >= -_INT64_MAX and int(t.max()) <= _INT64_MAX):
                ids = t.astype(np.int64, copy=False)
        elif all(type(i) is int for i in ids_list) and (  # type: ignore[union-attr]
                not ids_list or (-_INT64_MAX <= min(ids_list) and max(ids_list) <= _INT64_MAX)):
            ids = np.array(ids_list, dtype=np.int64).reshape(-1)
        ok = (ids is not None and bool(np.isfinite(b).all() and np.isfinite(s).all() and np.isfinite(v).all())
              and bool((b[:, 3:6] >= 0.0).all())
              and all(type(t) is tuple and all(type(i) is int and 0 <= i <= 255 for i in t) for t in set(seen)))
        if not ok:
            raw_ids = track_ids.tolist() if int_array else ids_list  # type: ignore[union-attr]
            return cls.of_rows([ObjectRow(i, *bx, sc, tuple(sb), *vel) for i, bx, sc, sb, vel in
                                zip(raw_ids, b.tolist(), s.tolist(), seen, v.tolist(), strict=True)])
        return cls(ids, b, s, seen, v)  # type: ignore[arg-type]

    @classmethod
    def of_rows(cls, rows: Sequence[ObjectRow]) -> ObjectColumns:
        """The columns of ``rows`` (each an :class:`ObjectRow`, else StoreError)."""
        for r in rows:
            if not isinstance(r, ObjectRow):
                raise StoreError(f"objects must hold ObjectRow, got {type(r).__name__}")
        return cls(np.array([r.track_id for r in rows], dtype=np.int64).reshape(-1),
                   np.array([(r.x, r.y, r.z, r.l, r.w, r.h, r.yaw) for r in rows], dtype=np.float64).reshape(-1, 7),
                   np.array([r.score for r in rows], dtype=np.float64).reshape(-1), [r.seen_by for r in rows],
                   np.array([(r.vx, r.vy) for r in rows], dtype=np.float64).reshape(-1, 2))

    def __len__(self) -> int:
        return len(self.track_ids)

    def rows(self) -> list[ObjectRow]:
        """One :class:`ObjectRow` per object (the values are checked: no check again)."""
        new = object.__new__
        out = []
        x, y, z, l, w, h, yaw = self.boxes_world.T.tolist()
        vx, vy = self.velocities_xy_m_s.T.tolist()
        for values in zip(self.track_ids.tolist(), x, y, z, l, w, h, yaw, self.scores.tolist(), self.seen_by, vx, vy,
                          strict=True):
            r = new(ObjectRow)
            # what the frozen dataclass's __init__ stores for these (checked, plain) values, in one step
            r.__dict__.update(zip(OBJECT_FIELDS, values, strict=True))
            out.append(r)
        return out


@dataclass(frozen=True)
class ObjectBlock:
    """One frame's objects as both stores keep them (the ``object_blocks`` row): sorted by track id, one array per
    field of :data:`OBJECT_FIELDS` (``boxes_world`` holds x .. yaw as its columns), ``seen_by_json`` the JSON list
    of every object's list of sysids."""

    track_ids: np.ndarray  # (N,) int64
    boxes_world: np.ndarray  # (N, 7) float64
    scores: np.ndarray  # (N,) float64
    seen_by_json: str
    velocities_xy_m_s: np.ndarray  # (N, 2) float64

    def __len__(self) -> int:
        return len(self.track_ids)

    @property
    def max_track_id(self) -> int | None:
        return int(self.track_ids[-1]) if len(self.track_ids) else None

    def float_columns(self) -> list[np.ndarray]:
        """x, y, z, l, w, h, yaw, score, vx, vy: the block's float arrays in the table's order (less seen_by)."""
        b, v = self.boxes_world, self.velocities_xy_m_s
        return [*(b[:, k] for k in range(7)), self.scores, v[:, 0], v[:, 1]]

    def sqlite_values(self) -> tuple[Any, ...]:
        """(n, max_track_id, track_id, x, y, z, l, w, h, yaw, score, seen_by, vx, vy) as SQLite stores them:
        little-endian int64 / float64 BLOBs (the bytes do not depend on the machine), seen_by as its JSON."""
        f = [np.ascontiguousarray(c, dtype="<f8").tobytes() for c in self.float_columns()]
        return (len(self), self.max_track_id, self.track_ids.astype("<i8").tobytes(), *f[:8], self.seen_by_json,
                f[8], f[9])


def object_block(cols: ObjectColumns, t_us: int) -> ObjectBlock:
    """The block of checked columns: sorted by track id (StoreError on a repeated id)."""
    ids, seen = cols.track_ids, cols.seen_by
    b, s, v = cols.boxes_world, cols.scores, cols.velocities_xy_m_s
    if len(ids) > 1 and not bool((ids[1:] > ids[:-1]).all()):  # the station's come sorted: no copy then
        order = np.argsort(ids, kind="stable")
        ids, b, s, v = ids[order], b[order], s[order], v[order]
        seen = [seen[k] for k in order.tolist()]
        dup = ids[1:][ids[1:] == ids[:-1]]
        if len(dup):
            raise StoreError(f"frame at t_us={t_us} has duplicate track ids {sorted(set(dup.tolist()))[:10]}")
    # each distinct seen_by once per frame, as json.dumps writes a list of ints
    text = {sb: "[" + ", ".join(map(str, sb)) + "]" for sb in set(seen)}
    return ObjectBlock(ids, b, s, "[" + ", ".join(map(text.__getitem__, seen)) + "]", v)


def block_rows(n: int, track_ids: Sequence[int], floats: Sequence[Sequence[float]],
               seen_by: Sequence[Sequence[int]]) -> list[ObjectRow]:
    """The :class:`ObjectRow` values of a stored block: its object count ``n``, track ids, the float columns in the
    order of :meth:`ObjectBlock.float_columns` (x .. yaw, score, vx, vy), seen_by lists (StoreError on a malformed
    block)."""
    if len(track_ids) != n:
        raise StoreError(f"a stored object block says {n} objects and holds {len(track_ids)} track ids")
    if len(floats) != 10 or any(len(c) != len(track_ids) for c in (*floats, seen_by)):
        raise StoreError(f"a stored object block's columns differ in length: {len(track_ids)} track ids, "
                         f"{[len(c) for c in floats]} floats, {len(seen_by)} seen_by")
    x, y, z, l, w, h, yaw, score, vx, vy = floats
    return [ObjectRow(*vals[:9], tuple(vals[9]), vals[10], vals[11]) for vals in
            zip(track_ids, x, y, z, l, w, h, yaw, score, seen_by, vx, vy, strict=True)]


def _sqlite_block_rows(row: tuple[Any, ...]) -> list[ObjectRow]:
    """Rows of an SQLite ``object_blocks`` row ``(n, track_id, x, y, z, l, w, h, yaw, score, seen_by, vx, vy)``."""
    n, ids_blob, *f8, seen, vx, vy = row
    try:
        ids = np.frombuffer(ids_blob, dtype="<i8").tolist()
        floats = [np.frombuffer(c, dtype="<f8").tolist() for c in (*f8, vx, vy)]
        seen_by = json.loads(seen)
    except (TypeError, ValueError) as exc:
        raise StoreError(f"a stored object block is unreadable: {exc}") from exc
    return block_rows(n, ids, floats, seen_by)


class _SortedBlock:
    """SQLite aggregate (the v6 migration): a frame's values of one object column, by track id, as the block's
    BLOB (``fmt`` a little-endian numpy type) or, for ``fmt`` None, the JSON list of the column's JSON values."""

    fmt: str | None = None

    def __init__(self) -> None:
        self.items: list[tuple[int, Any]] = []

    def step(self, key: int, value: Any) -> None:
        self.items.append((key, value))

    def finalize(self) -> Any:
        values = [v for _, v in sorted(self.items, key=lambda kv: kv[0])]
        if self.fmt is None:
            return "[" + ", ".join(values) + "]"
        return np.array(values, dtype=self.fmt).tobytes()


class _I64Block(_SortedBlock):
    fmt = "<i8"


class _F64Block(_SortedBlock):
    fmt = "<f8"


def register_migration_functions(conn: sqlite3.Connection) -> None:
    """The SQL functions :data:`MIGRATIONS` use (v6 moves object rows into blocks): ``lif_i64_block``,
    ``lif_f64_block``, ``lif_json_block`` (track_id, value) aggregates."""
    conn.create_aggregate("lif_i64_block", 2, _I64Block)
    conn.create_aggregate("lif_f64_block", 2, _F64Block)
    conn.create_aggregate("lif_json_block", 2, _SortedBlock)


@dataclass(frozen=True)
class StatusRow:
    """One LIF_NODE_STATUS report: receive time (Unix µs), the UAV's sysid, the NodeStatus fields."""

    t_rx_us: int
    sysid: int
    fields: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_rx_us", _int(self.t_rx_us, "status t_rx_us"))
        object.__setattr__(self, "sysid", _int(self.sysid, "status sysid", 0, 255))
        if not isinstance(self.fields, Mapping):
            raise StoreError(f"status fields must be a mapping, got {type(self.fields).__name__}")
        object.__setattr__(self, "fields", dict(self.fields))

    @classmethod
    def from_status(cls, t_rx_us: int, sysid: int, status: Any) -> StatusRow:
        """From a ``codec.NodeStatus`` (any dataclass instance) or a mapping of its fields."""
        if dataclasses.is_dataclass(status) and not isinstance(status, type):
            return cls(t_rx_us, sysid, dataclasses.asdict(status))
        return cls(t_rx_us, sysid, status)


@dataclass(frozen=True)
class FrameRecord:
    """A stored aggregated frame: id, time (Unix µs), object count, contributing UAVs, tracker state."""

    id: int
    t_us: int
    n_objects: int
    uavs: tuple[int, ...]
    tracker_state: dict[str, Any] | None  # None: a frame between tracker snapshots


@dataclass(frozen=True)
class HandoverRow:
    """One track a shard hands over (:mod:`gcs.shards`): swarm-wide ``track_id``, centre ``x``, ``y`` (m) and
    velocity ``vx``, ``vy`` (m/s) in the world frame, ``owned`` when the centre lies in this shard's core."""

    track_id: int
    x: float
    y: float
    vx: float
    vy: float
    owned: bool

    def row(self) -> tuple[int, float, float, float, float, int]:
        """Checked values, the ``owned`` flag as 0 / 1 (StoreError naming a bad one)."""
        return (_int(self.track_id, "handover track_id", 1), *(_float(getattr(self, n), f"handover {n}")
                                                                for n in ("x", "y", "vx", "vy")), int(bool(self.owned)))


# --- the store ------------------------------------------------------------------------------------------------------

# a stream's mark only grows: a late or repeated write of an older mark never lowers it
_UPSERT_STREAM = ("INSERT INTO signing_streams (link_id, sysid, compid, timestamp_10us) VALUES (?, ?, ?, ?) "
                  "ON CONFLICT (link_id, sysid, compid) DO UPDATE SET "
                  "timestamp_10us = MAX(timestamp_10us, excluded.timestamp_10us)")
_MAX_SIGNING_TIMESTAMP = (1 << 48) - 1  # 6 bytes in a MAVLink 2 signature block


@contextmanager
def _write_transaction(conn: sqlite3.Connection, failure: str) -> Iterator[None]:
    """BEGIN IMMEDIATE ... COMMIT; on any error a rollback (nothing half-written), and an SQLite error becomes
    StoreError("<failure>: <error>")."""
    try:
        conn.execute("BEGIN IMMEDIATE")
        yield
        conn.execute("COMMIT")
    except sqlite3.Error as exc:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise StoreError(f"{failure}: {exc}") from exc
    except BaseException:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise


def _stream_rows(streams: Mapping[tuple[int, int, int], int] | None) -> list[tuple[int, int, int, int]]:
    """Checked (link_id, sysid, compid, timestamp_10us) rows of a marks mapping (StoreError on a bad entry)."""
    if not streams:
        return []
    if not isinstance(streams, Mapping):
        raise StoreError(f"signing streams must be a mapping, got {type(streams).__name__}")
    rows = []
    for key, ts in streams.items():
        if (type(key) is tuple and len(key) == 3 and type(ts) is int and 0 <= ts <= _MAX_SIGNING_TIMESTAMP
                and all(type(v) is int and 0 <= v <= 255 for v in key)):
            rows.append((*key, ts))  # plain valid values (every mark the station has), which the checks keep
            continue
        if not (isinstance(key, tuple) and len(key) == 3):
            raise StoreError(f"signing stream key must be (link_id, sysid, compid), got {key!r}")
        link_id, sysid, compid = (_int(v, f"signing stream {name}", 0, 255)
                                  for v, name in zip(key, ("link_id", "sysid", "compid"), strict=True))
        rows.append((link_id, sysid, compid, _int(ts, "signing stream timestamp_10us", 0, _MAX_SIGNING_TIMESTAMP)))
    return rows


def _statements(script: str) -> Iterator[str]:
    """The complete SQL statements of a script, in order (``executescript`` would COMMIT our transaction)."""
    buf = ""
    for piece in script.split(";"):
        buf += piece + ";"
        if sqlite3.complete_statement(buf):
            if buf.strip(" \t\r\n;"):
                yield buf
            buf = ""
    if buf.strip(" \t\r\n;"):
        raise ValueError(f"incomplete SQL statement at the end of a migration: {buf.strip()!r}")


NO_SNAPSHOT = "null"  # frames.tracker_state of a frame between snapshots (JSON null, not SQL NULL: v1's NOT NULL)


def _state_json(tracker_state: Any) -> str:
    if not isinstance(tracker_state, Mapping):
        raise StoreError(f"tracker_state must be a dict (or None: no snapshot), got {type(tracker_state).__name__}")
    return _to_json(dict(tracker_state), "tracker_state")


@dataclass(frozen=True)
class PreparedFrame:
    """One frame's checked rows, ready for any backend's INSERTs (JSON as text; each row tuple lacks only the
    frame id, which comes first in every table's INSERT)."""

    t_us: int
    uavs_json: str
    state_json: str
    objects: ObjectBlock
    messages: list[tuple[Any, ...]]
    statuses: list[tuple[Any, ...]]
    streams: list[tuple[int, int, int, int]]
    handover: list[tuple[Any, ...]] = field(default_factory=list)  # (track_id, t_us, x, y, vx, vy, owned)


def prepare_frame(messages: Sequence[MessageRow], t_us: int, objects: Sequence[ObjectRow] | ObjectColumns,
                  uavs: Sequence[int],
                  tracker_state: Mapping[str, Any] | None, statuses: Sequence[StatusRow] = (),
                  streams: Mapping[tuple[int, int, int], int] | None = None,
                  handover: Sequence[HandoverRow] = ()) -> PreparedFrame:
    """The rows of :meth:`Store.commit_frame`, checked (StoreError naming the first bad value)."""
    stream_rows = _stream_rows(streams)
    t = _int(t_us, "frame t_us")
    uav_list = list(_sysids(uavs, "frame uavs"))
    state_json = NO_SNAPSHOT if tracker_state is None else _state_json(tracker_state)
    for kind, rows, cls in (("messages", messages, MessageRow), ("statuses", statuses, StatusRow)):
        for r in rows:
            if not isinstance(r, cls):
                raise StoreError(f"{kind} must hold {cls.__name__}, got {type(r).__name__}")
    block = object_block(objects if isinstance(objects, ObjectColumns) else ObjectColumns.of_rows(objects), t)
    status_rows = [(s.t_rx_us, s.sysid, _to_json(s.fields, f"status fields of sysid {s.sysid}")) for s in statuses]
    msg_rows = [(m.t_rx_us, m.sender_sysid, m.msg_type, m.t_capture_us, m.frame_seq, m.part_index, m.part_count,
                 m.n_records, m.wire_bytes, m.raw) for m in messages]
    hand_rows = []
    for h in handover:
        if not isinstance(h, HandoverRow):
            raise StoreError(f"handover must hold HandoverRow, got {type(h).__name__}")
        tid, *rest = h.row()
        hand_rows.append((tid, t, *rest))
    return PreparedFrame(t, json.dumps(uav_list), state_json, block, msg_rows, status_rows, stream_rows,
                         hand_rows)


BLOCK_COLUMNS = "n, track_id, x, y, z, l, w, h, yaw, score, seen_by, vx, vy"  # object_blocks, read back


class Store:
    """The one interface of the ground station's stores (SQLite :class:`GcsStore`, PostgreSQL
    :class:`gcs.store_pg.PgStore`): the same tables and schema versions, one transaction per frame, the same reads.

    A backend provides ``_write_frame`` / ``_write_streams`` (one transaction each, durable on return, StoreError
    and nothing written on failure), ``_query`` (SQL with ``?`` placeholders, JSON columns as text), and one
    connection ``_conn`` behind its ``_lock`` (:meth:`close` is shared).
    ``path`` names the store in messages (a file, or a URL without its password).
    """

    backend = ""
    path = ""
    schema_version = 0

    def close(self) -> None:
        """Close the connection (idempotent); committed data is already durable. Both backends keep one
        connection (``_conn``) behind one lock (``_lock``)."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def defer_checkpoints(self) -> None:
        """Leave moving the write-ahead log into the database to :meth:`checkpoint` (the station calls it when no
        instant waits) instead of doing it inside whichever commit crosses the log's size limit. PostgreSQL:
        nothing to do (its server checkpoints in processes of its own)."""

    def checkpoint(self) -> None:
        """Move what the write-ahead log holds into the database, as far as open readers allow (SQLite's passive
        checkpoint; PostgreSQL: nothing). StoreError on failure; committed frames stay durable either way."""

    def commit_frame(self, messages: Sequence[MessageRow], t_us: int, objects: Sequence[ObjectRow] | ObjectColumns,
                     uavs: Sequence[int], tracker_state: dict[str, Any] | None,
                     statuses: Sequence[StatusRow] = (),
                     streams: Mapping[tuple[int, int, int], int] | None = None,
                     handover: Sequence[HandoverRow] = ()) -> int:
        """Store one aggregated frame with its messages and statuses in ONE transaction; returns the frame id.

        ``objects``: :class:`ObjectRow` values, or the same as :class:`ObjectColumns` (the station's: no object per
        row). ``tracker_state``: the tracker after this frame (a snapshot), or None for a frame between snapshots (a
        resume replays it from its messages; :meth:`save_snapshot` may add its snapshot later).

        ``streams``: signing marks {(link_id, sysid, compid): timestamp_10us} written in the same transaction (each
        stream keeps the larger of the stored and the given mark). ``handover``: a shard's tracks near its
        neighbours (:mod:`gcs.shards`), in the same transaction. When this returns, everything is durable; on any
        error nothing of the frame is stored (StoreError).
        """
        return self._write_frame(prepare_frame(messages, t_us, objects, uavs, tracker_state, statuses, streams,
                                               handover))

    def allocate_track_ids(self, n: int) -> list[int]:
        """``n`` new track ids, never handed out before by this store (PostgreSQL: by any store of the database,
        from one sequence in its global schema: the swarm-wide ids of sharded stations)."""
        raise NotImplementedError

    def save_signing_streams(self, streams: Mapping[tuple[int, int, int], int]) -> None:
        """Store signing marks {(link_id, sysid, compid): timestamp_10us} on their own (at shutdown); per stream the
        larger of the stored and the given mark is kept. Durable when this returns."""
        rows = _stream_rows(streams)
        if rows:
            self._write_streams(rows)

    def save_snapshot(self, frame_id: int, tracker_state: Mapping[str, Any]) -> None:
        """Store the tracker state after frame ``frame_id`` (committed earlier without one) as its snapshot, in
        one transaction, durable on return; StoreError (nothing changed) for an unknown frame or a bad state."""
        self._write_snapshot(_int(frame_id, "frame_id"), _state_json(tracker_state))

    def _write_frame(self, f: PreparedFrame) -> int:
        raise NotImplementedError

    def _write_snapshot(self, frame_id: int, state_json: str) -> None:
        raise NotImplementedError

    def _write_streams(self, rows: list[tuple[int, int, int, int]]) -> None:
        raise NotImplementedError

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        raise NotImplementedError

    # -- reading --

    def signing_streams(self) -> dict[tuple[int, int, int], int]:
        """The stored signing marks: {(link_id, sysid, compid): timestamp_10us}."""
        rows = self._query("SELECT link_id, sysid, compid, timestamp_10us FROM signing_streams")
        return {(int(r[0]), int(r[1]), int(r[2])): int(r[3]) for r in rows}

    @staticmethod
    def _frame(row: tuple[Any, ...]) -> FrameRecord:
        return FrameRecord(int(row[0]), int(row[1]), int(row[2]), tuple(json.loads(row[3])), json.loads(row[4]))

    def last_frame(self) -> tuple[int, int, dict[str, Any] | None] | None:
        """(frame id, t_us, tracker_state or None) of the newest frame; None for an empty store."""
        rows = self._query("SELECT id, t_us, tracker_state FROM frames ORDER BY id DESC LIMIT 1")
        if not rows:
            return None
        return int(rows[0][0]), int(rows[0][1]), json.loads(rows[0][2])

    def last_snapshot(self) -> tuple[int, int, dict[str, Any]] | None:
        """(frame id, t_us, tracker_state) of the newest frame with a tracker snapshot, for resuming (then
        replay the frames after it); None when no frame has one. Reads back by id from the newest frame, so it
        touches the frames since the last snapshot only."""
        rows = self._query("SELECT id, t_us, tracker_state FROM frames WHERE tracker_state <> 'null' "
                           "ORDER BY id DESC LIMIT 1")
        if not rows:
            return None
        return int(rows[0][0]), int(rows[0][1]), json.loads(rows[0][2])

    def frame(self, frame_id: int) -> FrameRecord | None:
        """One frame by id, None when absent."""
        rows = self._query("SELECT id, t_us, n_objects, uavs, tracker_state FROM frames WHERE id = ?",
                           (_int(frame_id, "frame_id"),))
        return self._frame(rows[0]) if rows else None

    def iter_frames(self, since_t_us: int | None = None, *, after_id: int = 0, page: int = 500
                    ) -> Iterator[FrameRecord]:
        """Frames with ``t_us >= since_t_us`` (all when None) and ``id > after_id``, by id, read a page at a time
        (the lock is not held between pages, so a writer is never starved by a long export)."""
        last = _int(after_id, "after_id")
        since = None if since_t_us is None else _int(since_t_us, "since_t_us", -_INT64_MAX)
        while True:
            if since is None:
                rows = self._query("SELECT id, t_us, n_objects, uavs, tracker_state FROM frames WHERE id > ? "
                                   "ORDER BY id LIMIT ?", (last, page))
            else:
                rows = self._query("SELECT id, t_us, n_objects, uavs, tracker_state FROM frames WHERE id > ? "
                                   "AND t_us >= ? ORDER BY id LIMIT ?", (last, since, page))
            for row in rows:
                yield self._frame(row)
            if len(rows) < page:
                return
            last = int(rows[-1][0])

    def frames(self, since_t_us: int | None = None, *, after_id: int = 0,
               limit: int | None = None) -> list[FrameRecord]:
        """Frames with ``t_us >= since_t_us`` (all when None) and ``id > after_id``, oldest first, at most ``limit``."""
        out: list[FrameRecord] = []
        for f in self.iter_frames(since_t_us, after_id=after_id):
            if limit is not None and len(out) >= limit:
                break
            out.append(f)
        return out

    def objects_of(self, frame_id: int, bbox: BBox | None = None) -> list[ObjectRow]:
        """The aggregated objects of one frame, by track id (empty for an unknown frame); with ``bbox``
        (x_min, y_min, x_max, y_max, world ENU metres) only those whose footprint meets that rectangle
        (:mod:`gcs.footprint`; ValueError for a malformed one)."""
        fid = _int(frame_id, "frame_id")
        if bbox is None:
            return self._block_of(fid)
        return self._objects_in(fid, check_bbox(bbox))

    def _block_of(self, frame_id: int) -> list[ObjectRow]:
        """The objects of a frame's block (none for a frame without one), by track id."""
        raise NotImplementedError

    def _objects_in(self, frame_id: int, bbox: BBox) -> list[ObjectRow]:
        """Objects of a frame meeting ``bbox``: the block's objects through the exact footprint test (a store that
        can compute footprints in SQL answers in SQL instead)."""
        objs = self._block_of(frame_id)
        return [o for o, hit in zip(objs, intersects_bbox(objs, bbox).tolist(), strict=True) if hit]

    def messages_of(self, frame_id: int) -> list[MessageRow]:
        """The messages committed with one frame, in the order they were given."""
        rows = self._query("SELECT t_rx_us, sender_sysid, msg_type, raw, t_capture_us, frame_seq, part_index, "
                           "part_count, n_records, wire_bytes FROM messages WHERE frame_id = ? ORDER BY id",
                           (_int(frame_id, "frame_id"),))
        return [MessageRow(*r) for r in rows]

    def statuses_of(self, frame_id: int) -> list[StatusRow]:
        """The node statuses committed with one frame."""
        rows = self._query("SELECT t_rx_us, sysid, status FROM uav_status WHERE frame_id = ? ORDER BY id",
                           (_int(frame_id, "frame_id"),))
        return [StatusRow(r[0], r[1], json.loads(r[2])) for r in rows]

    def handover_rows(self, t0_us: int, t1_us: int, bbox: BBox | None = None) -> list[tuple[Any, ...]]:
        """Handover rows ``(t_us, track_id, x, y, vx, vy, owned)`` of frames with ``t0_us <= t_us <= t1_us``, centres
        in ``bbox`` (x_min, y_min, x_max, y_max, world metres) when given, by time then track id."""
        sql = ("SELECT t_us, track_id, x, y, vx, vy, owned FROM handover WHERE t_us >= ? AND t_us <= ?")
        params: list[Any] = [_int(t0_us, "t0_us", -_INT64_MAX), _int(t1_us, "t1_us", -_INT64_MAX)]
        if bbox is not None:
            x0, y0, x1, y1 = check_bbox(bbox)
            sql += " AND x >= ? AND x <= ? AND y >= ? AND y <= ?"
            params += [x0, x1, y0, y1]
        return [(int(r[0]), int(r[1]), float(r[2]), float(r[3]), float(r[4]), float(r[5]), bool(r[6]))
                for r in self._query(sql + " ORDER BY t_us, track_id", params)]

    def newest_frame(self) -> tuple[int, int] | None:
        """(id, t_us) of the newest frame; None for an empty store."""
        rows = self._query("SELECT id, t_us FROM frames ORDER BY id DESC LIMIT 1")
        return (int(rows[0][0]), int(rows[0][1])) if rows else None

    def counts(self) -> dict[str, int]:
        """Row counts: {"frames", "objects", "messages", "uav_status"}."""
        rows = self._query("SELECT (SELECT COUNT(*) FROM frames), (SELECT COALESCE(SUM(n), 0) FROM object_blocks), "
                           "(SELECT COUNT(*) FROM messages), (SELECT COUNT(*) FROM uav_status)")
        f, o, m, s = (int(v) for v in rows[0])
        return {"frames": f, "objects": o, "messages": m, "uav_status": s}

    def count_messages_from(self, sysid: int) -> int:
        """Stored messages sent by system ``sysid`` (an intruder's must be 0)."""
        return int(self._query("SELECT COUNT(*) FROM messages WHERE sender_sysid = ?", (int(sysid),))[0][0])


    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def is_postgres_url(db: str | Path) -> bool:
    """Whether ``db`` names a PostgreSQL store (``postgresql://`` or ``postgres://``) rather than an SQLite file."""
    return isinstance(db, str) and db.startswith(("postgresql://", "postgres://"))


class GcsStore(Store):
    """The ground station's SQLite store (see the module docstring for tables, units and durability).

    ``create=False`` refuses a path that does not exist (for readers such as the exporter).
    """

    backend = "sqlite"

    def __init__(self, path: str | Path, *, create: bool = True) -> None:
        self.path = str(path)
        self._lock = threading.RLock()
        self._conn: sqlite3.Connection | None = None
        self._next_track_id: int | None = None
        memory = self.path == ":memory:"
        if not memory and not create and not Path(self.path).is_file():
            raise StoreError(f"no ground-station database at {self.path}")
        try:
            conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False,
                                   timeout=BUSY_TIMEOUT_MS / 1000.0)
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open {self.path}: {exc}") from exc
        try:
            conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
            # a new file's pages: 16 KiB (a file made before keeps its own). Why: an instant at 200 UAVs writes
            # ~0.5 MB (its object block, ~400 messages); in 4 KiB pages that is ~130 WAL frames of overflow chains,
            # each its own write: 16 KiB took ~1-2 ms less CPU per commit on the dev machine
            conn.execute(f"PRAGMA page_size = {PAGE_SIZE_BYTES}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode.lower() != ("memory" if memory else "wal"):
                raise StoreError(f"{self.path}: SQLite refused WAL mode (got {mode!r}); use a local filesystem")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
            self.schema_version = self._migrate(conn)
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise StoreError(f"{self.path} is not a usable SQLite database: {exc}") from exc
        except BaseException:
            conn.close()
            raise
        self._conn = conn

    # -- schema --

    def _migrate(self, conn: sqlite3.Connection) -> int:
        """Bring the file to :data:`SCHEMA_VERSION` in one transaction; returns the version it is at now."""
        register_migration_functions(conn)
        conn.execute("BEGIN IMMEDIATE")
        try:
            names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if "schema_version" in names:
                row = conn.execute("SELECT MAX(version) FROM schema_version").fetchone()
                version = int(row[0] or 0)
            elif names:
                raise SchemaVersionError(f"{self.path} holds tables {sorted(names)} but no schema_version: "
                                         "not a LIF ground-station database")
            else:
                version = 0
            if version > SCHEMA_VERSION:
                raise SchemaVersionError(f"{self.path} has schema version {version}, newer than this code's "
                                         f"{SCHEMA_VERSION}: upgrade lif to read it (the file was not changed)")
            for target in range(version + 1, SCHEMA_VERSION + 1):
                for stmt in _statements(MIGRATIONS[target - 1]):
                    conn.execute(stmt)
                conn.execute("INSERT INTO schema_version (version, applied_us) VALUES (?, ?)",
                             (target, now_us()))
            if version < SCHEMA_VERSION:
                bad = conn.execute("PRAGMA foreign_key_check").fetchall()
                if bad:
                    raise SchemaVersionError(f"{self.path}: migration left broken references {bad[:5]}")
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        return SCHEMA_VERSION

    # -- writing --

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(f"store {self.path} is closed")
        return self._conn

    def _write_frame(self, f: PreparedFrame) -> int:
        with self._lock:
            conn = self._connection()
            with _write_transaction(conn, f"frame at t_us={f.t_us} not stored"):
                cur = conn.execute("INSERT INTO frames (t_us, n_objects, uavs, tracker_state) VALUES (?, ?, ?, ?)",
                                   (f.t_us, len(f.objects), f.uavs_json, f.state_json))
                frame_id = int(cur.lastrowid or 0)
                conn.execute("INSERT INTO object_blocks (frame_id, n, max_track_id, track_id, x, y, z, l, w, h, yaw, "
                             "score, seen_by, vx, vy) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                             (frame_id, *f.objects.sqlite_values()))
                conn.executemany(
                    "INSERT INTO messages (frame_id, t_rx_us, sender_sysid, msg_type, t_capture_us, frame_seq, "
                    "part_index, part_count, n_records, wire_bytes, raw) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    [(frame_id, *r) for r in f.messages])
                conn.executemany("INSERT INTO uav_status (frame_id, t_rx_us, sysid, status) VALUES (?, ?, ?, ?)",
                                 [(frame_id, *r) for r in f.statuses])
                if f.streams:
                    conn.executemany(_UPSERT_STREAM, f.streams)
                if f.handover:
                    conn.executemany("INSERT INTO handover (frame_id, track_id, t_us, x, y, vx, vy, owned) "
                                     "VALUES (?, ?, ?, ?, ?, ?, ?, ?)", [(frame_id, *r) for r in f.handover])
        return frame_id

    def allocate_track_ids(self, n: int) -> list[int]:
        """``n`` new ids from a counter in this process, started past every id the file holds (stored objects and
        handover rows, and the newest tracker snapshot): one SQLite file is one station, whose ids need only be
        unique in it. Ids handed out but never committed (a crash) are not reused by this process only."""
        n = _int(n, "n")
        with self._lock:
            if self._next_track_id is None:
                top = self._query("SELECT max(m) FROM (SELECT max(max_track_id) AS m FROM object_blocks UNION ALL "
                                  "SELECT max(track_id) FROM handover)")[0][0]
                snap = self.last_snapshot()
                state_next = int(snap[2].get("next_id", 1)) if snap and isinstance(snap[2], dict) else 1
                self._next_track_id = max(int(top or 0) + 1, state_next)
            first = self._next_track_id
            self._next_track_id += n
        return list(range(first, first + n))

    def defer_checkpoints(self) -> None:
        # why: SQLite's automatic checkpoint (every 1,000 WAL pages) runs inside the commit that crosses it: at 200
        # UAVs (~0.8 MB of WAL per instant) one commit in ~5 copied ~4 MB and was the p99 of the station's commits
        with self._lock:
            self._connection().execute("PRAGMA wal_autocheckpoint = 0")

    def checkpoint(self) -> None:
        with self._lock:
            try:
                self._connection().execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: checkpoint failed: {exc}") from exc

    def _block_of(self, frame_id: int) -> list[ObjectRow]:
        rows = self._query(f"SELECT {BLOCK_COLUMNS} FROM object_blocks WHERE frame_id = ?", (frame_id,))
        return _sqlite_block_rows(rows[0]) if rows else []

    def _write_snapshot(self, frame_id: int, state_json: str) -> None:
        with self._lock:
            conn = self._connection()
            with _write_transaction(conn, f"{self.path}: tracker snapshot of frame {frame_id} not stored"):
                if conn.execute("UPDATE frames SET tracker_state = ? WHERE id = ?", (state_json, frame_id)
                                ).rowcount != 1:
                    raise sqlite3.DatabaseError(f"no frame {frame_id}")

    def _write_streams(self, rows: list[tuple[int, int, int, int]]) -> None:
        with self._lock:
            conn = self._connection()
            with _write_transaction(conn, f"{self.path}: signing marks not stored"):
                conn.executemany(_UPSERT_STREAM, rows)

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            try:
                return self._connection().execute(sql, params).fetchall()
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: read failed: {exc}") from exc

    # -- lifetime --

    def __repr__(self) -> str:
        state = "closed" if self._conn is None else f"schema v{self.schema_version}"
        return f"GcsStore({self.path!r}, {state})"
