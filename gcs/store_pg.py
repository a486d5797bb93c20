"""The ground station's store on PostgreSQL: the tables and versions of :mod:`gcs.store`, one schema per station.

    lif gcs run --db 'postgresql://lif@db.ops/lif?schema=lif_shard_a' ...

The URL is libpq's (``postgresql://[user[:password]@][host][:port][/dbname][?param=value&...]``, every libpq
parameter and environment variable works, a unix socket is ``host=/run/postgresql``) plus one parameter of ours,
``schema``: the PostgreSQL schema (namespace) that holds this station's tables (default ``lif``; lower-case
letters, digits and ``_``). It is created on first use, as an SQLite file is. And ``global``: the schema of what
the whole swarm shares (default ``lif_global``): the sequence ``track_ids`` that
:meth:`PgStore.allocate_track_ids` draws the sharded stations' track ids from (:mod:`gcs.shards`), created on
first use.

Schema versions: ``gcs/postgres/00N_store_vN.sql`` is ``PG_MIGRATIONS[N-1]``, the counterpart of
``gcs.store.MIGRATIONS[N-1]`` (tests/test_scale_configs.py holds the two to the same tables, columns, keys, checks
and indices). Opening a store applies the missing ones in ONE transaction, under an advisory lock (two stations
or an exporter opening the same schema at once migrate it once), and refuses a schema newer than this code.

Objects: one ``object_blocks`` row per frame, its columns arrays (v6; :mod:`gcs.store`). Footprints: where the
server has PostGIS, an area query (:meth:`gcs.store.Store.objects_of` with ``bbox``, ``lif gcs export --bbox``)
is one SQL statement: the frame's block unnested, each object's footprint made from x, y, l, w, yaw (world ENU
metres, SRID 0 = the swarm's local frame) and tested with ``ST_Intersects``. Before v6 the store kept a STORED
footprint column with a GiST index per object row: the server computed and indexed ~4,000 polygons per instant
at 200 UAVs for queries that the frame id already narrows to one instant. A store without PostGIS answers the
same query with :func:`gcs.footprint.intersects_bbox`.

Durability: every frame is one transaction; COMMIT returns after the server has flushed its WAL (PostgreSQL's
default ``synchronous_commit = on``; do not turn it off for a station), so a committed frame survives a kill -9
of the station and a crash of the server. A killed station's open transaction is rolled back by the server.
Frame ids come from an identity sequence: they increase, and an aborted transaction leaves a gap.
"""

from __future__ import annotations

import functools
import json
import re
import struct
import threading
import urllib.parse
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gcs.footprint import BBox
from gcs.store import (
    BLOCK_COLUMNS,
    SCHEMA_VERSION,
    ObjectBlock,
    ObjectColumns,
    ObjectRow,
    PreparedFrame,
    SchemaVersionError,
    Store,
    StoreError,
    block_rows,
    object_block,
)

if TYPE_CHECKING:
    import psycopg

__all__ = ["DEFAULT_GLOBAL_SCHEMA", "DEFAULT_SCHEMA", "PG_MIGRATIONS", "PgStore", "parse_url"]

DEFAULT_SCHEMA = "lif"
DEFAULT_GLOBAL_SCHEMA = "lif_global"
CONNECT_TIMEOUT_S = 10
_SCHEMA_NAME = re.compile(r"[a-z_][a-z0-9_]{0,62}")
MIGRATION_DIR = Path(__file__).with_name("postgres")


def _migration_files() -> list[Path]:
    return sorted(MIGRATION_DIR.glob("[0-9][0-9][0-9]_store_v*.sql"))


# PG_MIGRATIONS[i] takes a schema from version i to i + 1 (each file checks the version it applies to, and ends by
# inserting its own into schema_version)
PG_MIGRATIONS: list[str] = [p.read_text(encoding="utf-8") for p in _migration_files()]

_BLOCK_COPY = "frame_id, n, max_track_id, track_id, x, y, z, l, w, h, yaw, score, seen_by, vx, vy"
_MESSAGE_COPY = ("frame_id, t_rx_us, sender_sysid, msg_type, t_capture_us, frame_seq, part_index, part_count, "
                 "n_records, wire_bytes, raw")
_STATUS_COPY = "frame_id, t_rx_us, sysid, status"
_HANDOVER_COPY = "frame_id, track_id, t_us, x, y, vx, vy, owned"
_COPY_SIGNATURE = b"PGCOPY\n\xff\r\n\x00" + bytes(8)  # binary COPY: signature, flags, header extension length
_COPY_TRAILER = b"\xff\xff"
_INT8_OID, _FLOAT8_OID = 20, 701


def _field(data: bytes) -> bytes:
    return struct.pack(">i", len(data)) + data


def _array_field(values: np.ndarray, oid: int, fmt: str) -> bytes:
    """One binary-COPY field holding a one-dimensional array without NULLs: dimensions, then per element its
    length and big-endian value, the elements made in numpy."""
    n = len(values)
    head = struct.pack(">iiiii", 1, 0, oid, n, 1) if n else struct.pack(">iii", 0, 0, oid)
    rec = np.empty(n, dtype=[("len", ">i4"), ("v", fmt)])
    rec["len"] = 8
    rec["v"] = values
    return _field(head + rec.tobytes())


def block_copy_binary(frame_id: int, block: ObjectBlock) -> bytes:
    """The ``object_blocks`` row of one frame as a PostgreSQL binary COPY stream for the columns ``_BLOCK_COPY``:
    exactly the values given (int8 / float8 arrays, seen_by as JSONB: version byte 1, then the text)."""
    top = block.max_track_id
    floats = [_array_field(c, _FLOAT8_OID, ">f8") for c in block.float_columns()]
    return b"".join((_COPY_SIGNATURE, struct.pack(">h", 15), _field(struct.pack(">q", frame_id)),
                     _field(struct.pack(">q", len(block))),
                     struct.pack(">i", -1) if top is None else _field(struct.pack(">q", top)),
                     _array_field(block.track_ids, _INT8_OID, ">i8"), *floats[:8],
                     _field(b"\x01" + block.seen_by_json.encode()), *floats[8:], _COPY_TRAILER))


# an area query in SQL: a frame's block unnested, each object's footprint (the box's l x w rectangle turned by yaw,
# CCW, about its centre, then moved there -- the corners of gcs.footprint.footprint_enu) tested by PostGIS
_OBJECTS_IN_SQL = """
SELECT o.track_id, o.x, o.y, o.z, o.l, o.w, o.h, o.yaw, o.score, (b.seen_by -> (o.k::int - 1))::text, o.vx, o.vy
FROM object_blocks b
CROSS JOIN LATERAL unnest(b.track_id, b.x, b.y, b.z, b.l, b.w, b.h, b.yaw, b.score, b.vx, b.vy)
    WITH ORDINALITY AS o (track_id, x, y, z, l, w, h, yaw, score, vx, vy, k)
WHERE b.frame_id = ? AND ST_Intersects(
    ST_Translate(ST_Rotate(ST_MakeEnvelope(-0.5 * o.l, -0.5 * o.w, 0.5 * o.l, 0.5 * o.w, 0), o.yaw), o.x, o.y),
    ST_MakeEnvelope(?, ?, ?, ?, 0))
ORDER BY o.k
"""

# a mark only grows (GREATEST: PostgreSQL's two-argument MAX of the SQLite store's upsert); every stream of a
# frame in ONE statement over arrays (200 UAVs: 200 marks per instant, which as many statements made the server's
# slowest part of the commit)
_UPSERT_STREAMS = ("INSERT INTO signing_streams (link_id, sysid, compid, timestamp_10us) "
                   "SELECT * FROM unnest(%s::bigint[], %s::bigint[], %s::bigint[], %s::bigint[]) "
                   "ON CONFLICT (link_id, sysid, compid) DO UPDATE SET "
                   "timestamp_10us = GREATEST(signing_streams.timestamp_10us, excluded.timestamp_10us)")


def _upsert_streams(cur: Any, rows: list[tuple[int, int, int, int]]) -> None:
    """Every mark of ``rows`` (link_id, sysid, compid, timestamp_10us) in one statement; each key once (a key
    twice in one INSERT ... ON CONFLICT is an error: the larger of its marks goes)."""
    best: dict[tuple[int, int, int], int] = {}
    for link_id, sysid, compid, ts in rows:
        key = (link_id, sysid, compid)
        best[key] = max(ts, best.get(key, ts))
    cur.execute(_UPSERT_STREAMS, [list(c) for c in zip(*((*k, ts) for k, ts in best.items()), strict=True)])


def parse_url(url: str) -> tuple[str, str, str]:
    """``postgresql://...[?schema=NAME]`` -> (libpq URL without ``schema``, schema name, the URL to show: no password).

    ValueError for a malformed schema name (it becomes an SQL identifier)."""
    parts = urllib.parse.urlsplit(url)
    query = urllib.parse.parse_qsl(parts.query, keep_blank_values=True)
    schema = _schema_param(query, "schema", DEFAULT_SCHEMA)
    _schema_param(query, "global", DEFAULT_GLOBAL_SCHEMA)
    rest = urllib.parse.urlencode([(k, v) for k, v in query if k not in ("schema", "global")],
                                  quote_via=urllib.parse.quote)
    conninfo = urllib.parse.urlunsplit((parts.scheme, parts.netloc, parts.path, rest, parts.fragment))
    netloc = parts.netloc
    if "@" in netloc:
        user, _, host = netloc.rpartition("@")
        netloc = f"{user.split(':', 1)[0]}{':***' if ':' in user else ''}@{host}"
    shown = urllib.parse.urlunsplit((parts.scheme, netloc, parts.path, parts.query, ""))
    return conninfo, schema, shown


def _schema_param(query: list[tuple[str, str]], name: str, default: str) -> str:
    """The last ``name=`` of a URL's query, checked as a schema name (it becomes an SQL identifier)."""
    values = [v for k, v in query if k == name]
    schema = values[-1] if values else default
    if not _SCHEMA_NAME.fullmatch(schema):
        raise ValueError(f"{name}={schema!r} in the store URL: use lower-case letters, digits and _ (at most 63, "
                         "not starting with a digit)")
    return schema


def global_schema(url: str) -> str:
    """The ``global=`` schema of a store URL (default :data:`DEFAULT_GLOBAL_SCHEMA`); ValueError when malformed."""
    return _schema_param(urllib.parse.parse_qsl(urllib.parse.urlsplit(url).query, keep_blank_values=True),
                         "global", DEFAULT_GLOBAL_SCHEMA)


@functools.lru_cache(maxsize=64)
def _pg_sql(sql: str) -> str:
    """The shared ``?`` placeholders of :class:`gcs.store.Store`'s SQL as psycopg's ``%s``."""
    return sql.replace("%", "%%").replace("?", "%s")


def _lock_key(schema: str) -> int:
    """A stable 32-bit advisory-lock key per schema (the migrations of one schema run one at a time)."""
    return zlib.crc32(f"lif gcs store {schema}".encode())


class PgStore(Store):
    """A ground-station store in one PostgreSQL schema (module docstring: URL, versions, footprints, durability).

    ``create=False`` refuses a schema that holds no store yet (readers such as the exporter) and creates no
    extension. ``postgis``: None = use PostGIS where the server has it (creating the extension if this role may),
    True = require it, False = do not use it (area queries filter in Python).
    Like :class:`gcs.store.GcsStore`, one connection guarded by a lock, shared by the station's threads.
    """

    backend = "postgresql"

    def __init__(self, url: str, *, create: bool = True, postgis: bool | None = None) -> None:
        try:
            import psycopg
            from psycopg.types.string import TextLoader
        except ImportError as exc:
            raise StoreError("the PostgreSQL store needs psycopg: pip install 'lif-edge[postgres]'") from exc
        try:
            conninfo, self.schema, self.path = parse_url(url)
            self.global_schema = global_schema(url)
        except ValueError as exc:
            raise StoreError(str(exc)) from exc
        self._lock = threading.RLock()
        self._conn: psycopg.Connection[Any] | None = None
        self._error = psycopg.Error
        self.postgis = False
        self._id_sequence = False  # the global schema's track_ids sequence is known to exist
        if len(PG_MIGRATIONS) != SCHEMA_VERSION:
            raise StoreError(f"{MIGRATION_DIR} holds {len(PG_MIGRATIONS)} schema versions, the store has "
                             f"{SCHEMA_VERSION}: a broken install (every gcs.store migration needs its .sql file)")
        try:
            conn = psycopg.connect(conninfo, autocommit=True, connect_timeout=CONNECT_TIMEOUT_S,
                                   application_name=f"lif gcs {self.schema}")
        except psycopg.Error as exc:
            raise StoreError(f"cannot connect to {self.path}: {str(exc).strip()}") from exc
        try:
            # JSON columns come back as their text, as SQLite's do: Store's readers json.loads them
            conn.adapters.register_loader("jsonb", TextLoader)
            conn.adapters.register_loader("json", TextLoader)
            self.schema_version = self._migrate(conn, create)
            self.postgis = self._find_postgis(conn, postgis, create)
        except psycopg.Error as exc:
            conn.close()
            raise StoreError(f"{self.path} (schema {self.schema}): {str(exc).strip()}") from exc
        except BaseException:
            conn.close()
            raise
        self._conn = conn

    # -- schema --

    def _set_search_path(self, conn: psycopg.Connection[Any], extra: Sequence[str] = ()) -> None:
        from psycopg import sql

        names = sql.SQL(", ").join(sql.Identifier(n) for n in (self.schema, *extra))
        conn.execute(sql.SQL("SET search_path TO {}").format(names))

    def _tables(self, conn: psycopg.Connection[Any]) -> set[str]:
        return {r[0] for r in conn.execute("SELECT tablename FROM pg_tables WHERE schemaname = %s", (self.schema,))}

    def _migrate(self, conn: psycopg.Connection[Any], create: bool) -> int:
        """Bring the schema to SCHEMA_VERSION in one transaction; returns the version it is at now."""
        from psycopg import sql

        where = f"{self.path} schema {self.schema}"
        with conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (_lock_key(self.schema),))
            known = conn.execute("SELECT 1 FROM pg_namespace WHERE nspname = %s", (self.schema,)).fetchone()
            if known is None:
                if not create:
                    raise StoreError(f"no ground-station store at {where} (no such schema)")
                conn.execute(sql.SQL("CREATE SCHEMA {}").format(sql.Identifier(self.schema)))
            self._set_search_path(conn)
            tables = self._tables(conn)
            if "schema_version" in tables:
                row = conn.execute(sql.SQL("SELECT coalesce(max(version), 0) FROM {}.schema_version")
                                   .format(sql.Identifier(self.schema))).fetchone()
                version = int(row[0]) if row else 0
            elif tables:
                raise SchemaVersionError(f"{where} holds tables {sorted(tables)} but no schema_version: "
                                         "not a LIF ground-station store")
            elif not create:
                raise StoreError(f"no ground-station store at {where} (the schema is empty)")
            else:
                version = 0
            if version > SCHEMA_VERSION:
                raise SchemaVersionError(f"{where} has schema version {version}, newer than this code's "
                                         f"{SCHEMA_VERSION}: upgrade lif to read it (the schema was not changed)")
            for target in range(version + 1, SCHEMA_VERSION + 1):
                conn.execute(PG_MIGRATIONS[target - 1])  # no parameters: the file's statements run as a script
            if create:
                self._identities_past_copied_ids(conn)
        return SCHEMA_VERSION

    def _identities_past_copied_ids(self, conn: psycopg.Connection[Any]) -> None:
        """Rows copied in with their ids (an SQLite store moved here: deploy/scale/SCALE.md) leave the identity
        behind; move it past them, forward only (the writer opens this, and only it draws ids)."""
        from psycopg import sql

        for table in ("frames", "messages", "uav_status"):
            seq = conn.execute("SELECT pg_get_serial_sequence(%s, 'id')",
                               (f"{self.schema}.{table}",)).fetchone()
            if seq is None or seq[0] is None:
                continue
            conn.execute(sql.SQL("SELECT setval(%s, m) FROM (SELECT max(id) AS m FROM {}) q WHERE m >= "
                                 "coalesce(pg_sequence_last_value(%s::regclass), 0) + 1")
                         .format(sql.Identifier(self.schema, table)), (seq[0], seq[0]))

    def _find_postgis(self, conn: psycopg.Connection[Any], want: bool | None, create: bool) -> bool:
        """Whether area queries can ask PostGIS (creating the extension, if allowed and missing)."""
        if want is False:
            return False
        with conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (_lock_key(self.schema),))
            where_sql = "SELECT extnamespace::regnamespace::text FROM pg_extension WHERE extname = 'postgis'"
            ext = conn.execute(where_sql).fetchone()
            if ext is None and create and conn.execute(
                    "SELECT 1 FROM pg_available_extensions WHERE name = 'postgis'").fetchone():
                try:
                    with conn.transaction():  # a savepoint: a role that may not create it carries on without
                        conn.execute("CREATE EXTENSION IF NOT EXISTS postgis SCHEMA public")
                except self._error:
                    pass
                ext = conn.execute(where_sql).fetchone()
            if ext is None:
                if want:
                    raise StoreError(f"{self.path}: PostGIS was asked for and the server has no postgis extension "
                                     "this role may use (Debian: apt-get install postgresql-15-postgis-3)")
                return False
            self._set_search_path(conn, [ext[0].strip('"')])
        return True

    # -- writing --

    def _connection(self) -> psycopg.Connection[Any]:
        if self._conn is None:
            raise StoreError(f"store {self.path} is closed")
        return self._conn

    def _write_frame(self, f: PreparedFrame) -> int:
        with self._lock:
            conn = self._connection()
            try:
                with conn.transaction(), conn.cursor() as cur:
                    cur.execute("INSERT INTO frames (t_us, n_objects, uavs, tracker_state) VALUES (%s, %s, %s, %s) "
                                "RETURNING id", (f.t_us, len(f.objects), f.uavs_json, f.state_json))
                    row = cur.fetchone()
                    frame_id = int(row[0]) if row else 0
                    # COPY: one message per table for all of its rows (an INSERT per row costs the server a
                    # statement each, ~5x the time of the whole COPY on the dev machine); the objects' block (arrays
                    # of thousands of values) as one binary COPY row made in numpy
                    with cur.copy(f"COPY object_blocks ({_BLOCK_COPY}) FROM STDIN (FORMAT BINARY)") as copy:
                        copy.write(block_copy_binary(frame_id, f.objects))
                    for table, columns, rows in (("messages", _MESSAGE_COPY, f.messages),
                                                 ("uav_status", _STATUS_COPY, f.statuses),
                                                 ("handover", _HANDOVER_COPY, f.handover)):
                        if rows:
                            with cur.copy(f"COPY {table} ({columns}) FROM STDIN") as copy:
                                for r in rows:
                                    copy.write_row((frame_id, *r))
                    if f.streams:
                        _upsert_streams(cur, f.streams)
            except self._error as exc:
                raise StoreError(f"frame at t_us={f.t_us} not stored: {str(exc).strip()}") from exc
        return frame_id

    def allocate_track_ids(self, n: int) -> list[int]:
        """``n`` ids from the sequence ``<global>.track_ids``, which every store of the database shares (created on
        first use, under an advisory lock). A sequence never hands an id out twice and never takes one back, not
        even when a transaction rolls back: drawing the ids before the frame's transaction (the tracker needs them
        to make the frame) is as safe as drawing them in it, and a crash between the two only leaves a gap."""
        from psycopg import sql

        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise StoreError(f"allocate_track_ids needs a count >= 0, got {n!r}")
        if n == 0:
            return []
        seq = sql.Identifier(self.global_schema, "track_ids")
        with self._lock:
            conn = self._connection()
            try:
                if not self._id_sequence:
                    with conn.transaction():
                        conn.execute("SELECT pg_advisory_xact_lock(%s)", (_lock_key(self.global_schema),))
                        conn.execute(sql.SQL("CREATE SCHEMA IF NOT EXISTS {}").format(
                            sql.Identifier(self.global_schema)))
                        conn.execute(sql.SQL("CREATE SEQUENCE IF NOT EXISTS {}").format(seq))
                    self._id_sequence = True
                rows = conn.execute(sql.SQL("SELECT nextval({}) FROM generate_series(1, %s)").format(
                    sql.Literal(f"{self.global_schema}.track_ids")), (n,)).fetchall()
            except self._error as exc:
                raise StoreError(f"{self.path}: no track ids from {self.global_schema}.track_ids: "
                                 f"{str(exc).strip()}") from exc
        return sorted(int(r[0]) for r in rows)

    def _write_snapshot(self, frame_id: int, state_json: str) -> None:
        with self._lock:
            conn = self._connection()
            try:
                with conn.transaction(), conn.cursor() as cur:
                    cur.execute("UPDATE frames SET tracker_state = %s WHERE id = %s", (state_json, frame_id))
                    if cur.rowcount != 1:
                        raise StoreError(f"{self.path}: tracker snapshot of frame {frame_id} not stored: no such "
                                         "frame")
            except self._error as exc:
                raise StoreError(f"{self.path}: tracker snapshot of frame {frame_id} not stored: "
                                 f"{str(exc).strip()}") from exc

    def _write_streams(self, rows: list[tuple[int, int, int, int]]) -> None:
        with self._lock:
            conn = self._connection()
            try:
                with conn.transaction(), conn.cursor() as cur:
                    _upsert_streams(cur, rows)
            except self._error as exc:
                raise StoreError(f"{self.path}: signing marks not stored: {str(exc).strip()}") from exc

    # -- reading --

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            try:
                return self._connection().execute(_pg_sql(sql), tuple(params)).fetchall()
            except self._error as exc:
                raise StoreError(f"{self.path}: read failed: {str(exc).strip()}") from exc

    def _block_of(self, frame_id: int) -> list[ObjectRow]:
        rows = self._query(f"SELECT {BLOCK_COLUMNS} FROM object_blocks WHERE frame_id = ?", (frame_id,))
        if not rows:
            return []
        n, ids, *floats, seen, vx, vy = rows[0]
        return block_rows(n, ids, [*floats, vx, vy], json.loads(seen))

    def _objects_in(self, frame_id: int, bbox: BBox) -> list[ObjectRow]:
        if not self.postgis:
            return super()._objects_in(frame_id, bbox)
        return [ObjectRow(*r[:9], tuple(json.loads(r[9])), r[10], r[11])
                for r in self._query(_OBJECTS_IN_SQL, (frame_id, *bbox))]

    def copy_object_blocks(self, source: Store) -> int:
        """Copy every object block of ``source`` (an SQLite store moved here: deploy/scale/SCALE.md, after its
        frames were copied with their ids) into this schema, one transaction; returns the objects copied.
        StoreError, nothing copied, where a block's frame is missing here or already has a block."""
        with self._lock:
            conn = self._connection()
            n = 0
            try:
                with conn.transaction(), conn.cursor() as cur:
                    for frame in source.iter_frames():
                        objs = source.objects_of(frame.id)
                        if not objs:
                            continue
                        block = object_block(ObjectColumns.of_rows(objs), frame.t_us)
                        with cur.copy(f"COPY object_blocks ({_BLOCK_COPY}) FROM STDIN (FORMAT BINARY)") as copy:
                            copy.write(block_copy_binary(frame.id, block))
                        n += len(block)
            except self._error as exc:
                raise StoreError(f"{self.path}: object blocks of {source.path} not copied: {str(exc).strip()}"
                                 ) from exc
        return n

    # -- lifetime --

    def __repr__(self) -> str:
        state = "closed" if self._conn is None else f"schema v{self.schema_version}"
        return f"PgStore({self.path!r}, {self.schema!r}, {state}{', PostGIS' if self.postgis else ''})"
