"""The ground station's SQLite store (gcs/store.py) and its exports (gcs/export.py).

Round trips, clear errors on bad input, all-or-nothing frames, schema migration from a v1 file made by an
old-schema script, a newer-schema refusal, the kill -9 durability test (a child writing frames is SIGKILLed
mid-run, repeatedly; every frame it reported committed is intact, nothing is half written, the next run resumes
from last_frame(); on SQLite and on a throw-away PostgreSQL server), and the jsonl / csv / GeoJSON exports with
their CLI. The PostgreSQL store's own tests: tests/test_gcs_store_pg.py.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import queue
import random
import re
import runpy
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import store as gstore
from gcs.export import COLUMNS, export, footprint_enu
from gcs.store import (
    SCHEMA_VERSION,
    GcsStore,
    MessageRow,
    ObjectColumns,
    ObjectRow,
    SchemaVersionError,
    StatusRow,
    StoreError,
)
from gcs.stores import open_store
from lif.gcs_cli import parse_origin, register_export
from lifcore.geodesy import DEFAULT_ORIGIN, GeoOrigin, enu_from_geodetic, geodetic_from_enu
from lifcore.mavlink import codec

REPO = Path(__file__).resolve().parents[1]
T0_US = 1_700_000_000_000_000


def _msg(i: int = 0, sysid: int = 1) -> MessageRow:
    return MessageRow(T0_US + i, sysid, "fused_boxes", bytes([0xFD, i % 256]) + bytes(range(40)), T0_US - 5000,
                      frame_seq=i, part_index=0, part_count=1, n_records=3)


def _obj(track: int, x: float = 1.0, y: float = 2.0, yaw: float = 0.3, seen=(1, 2)) -> ObjectRow:
    return ObjectRow(track, x, y, 0.8, 4.5, 1.9, 1.6, yaw, 0.9, seen, 0.5, -0.25)


def test_frame_round_trip_and_pragmas(tmp_path):
    with GcsStore(tmp_path / "g.db") as s:
        assert s.schema_version == SCHEMA_VERSION
        conn = s._conn
        assert conn is not None
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
        assert conn.execute("PRAGMA page_size").fetchone()[0] == gstore.PAGE_SIZE_BYTES == 16384  # a new file's
        assert s.last_frame() is None and s.counts() == {"frames": 0, "objects": 0, "messages": 0, "uav_status": 0}
        status = codec.NodeStatus(uptime_ms=1234, frames_done=7, frame_rate_hz=9.5, sender_sysid=3)
        status_row = StatusRow.from_status(T0_US + 9, 3, status)
        msgs = [_msg(0, 1), _msg(1, 3)]
        objs = [_obj(4), _obj(2, x=-3.0, seen=[3])]
        state = {"next_track": 5, "tracks": np.array([[1.0, 2.0]]), "n": np.int64(2)}  # numpy is stored as JSON
        fid = s.commit_frame(msgs, T0_US + 10, objs, [1, 3], state, [status_row])
        fid2 = s.commit_frame([], T0_US + 20, [], [], {"next_track": 5})
        assert fid2 == fid + 1
        assert s.last_frame() == (fid2, T0_US + 20, {"next_track": 5})
        assert s.objects_of(fid) == sorted(objs, key=lambda o: o.track_id)
        assert s.objects_of(fid)[0].seen_by == (3,) and s.objects_of(fid)[1].vy == -0.25
        back = s.messages_of(fid)
        assert back == msgs and back[0].raw == msgs[0].raw and back[0].wire_bytes == len(msgs[0].raw)
        (st_back,) = s.statuses_of(fid)
        assert st_back.fields["uptime_ms"] == 1234 and st_back.fields["frame_rate_hz"] == 9.5 and st_back.sysid == 3
        frames = s.frames()
        assert [f.id for f in frames] == [fid, fid2]
        assert frames[0].uavs == (1, 3) and frames[0].n_objects == 2
        assert frames[0].tracker_state == {"next_track": 5, "tracks": [[1.0, 2.0]], "n": 2}
        assert [f.id for f in s.frames(since_t_us=T0_US + 15)] == [fid2]
        assert [f.id for f in s.frames(after_id=fid)] == [fid2] and len(s.frames(limit=1)) == 1
        assert s.frame(fid2) is not None and s.frame(999) is None and s.objects_of(999) == []
        assert s.counts() == {"frames": 2, "objects": 2, "messages": 2, "uav_status": 1}
    with pytest.raises(StoreError, match="closed"):
        s.counts()


def test_snapshots_between_frames_without_one(store_db):
    """Frames committed without a tracker state; a snapshot added to one later; the newest snapshot found."""
    with open_store(store_db) as s:
        assert s.last_snapshot() is None
        f1 = s.commit_frame([_msg(0)], T0_US, [_obj(1)], [1], {"k": 1})
        f2 = s.commit_frame([_msg(1)], T0_US + 10, [_obj(1)], [1], None)
        f3 = s.commit_frame([], T0_US + 20, [], [1], None)
        assert s.last_snapshot() == (f1, T0_US, {"k": 1}) and s.last_frame() == (f3, T0_US + 20, None)
        assert [f.tracker_state for f in s.frames()] == [{"k": 1}, None, None]
        s.save_snapshot(f2, {"k": 2, "tracks": np.array([1.5])})
        assert s.last_snapshot() == (f2, T0_US + 10, {"k": 2, "tracks": [1.5]})
        with pytest.raises(StoreError, match=r"no such frame|no frame"):
            s.save_snapshot(f3 + 100, {"k": 9})
        with pytest.raises(StoreError, match="tracker_state"):
            s.save_snapshot(f3, {"x": float("nan")})
        assert s.last_snapshot()[0] == f2 and s.frame(f3).tracker_state is None  # nothing changed by either
        assert s.messages_of(f2) == [_msg(1)] and s.objects_of(f2) == [_obj(1)]


def test_paged_iteration_covers_every_frame(tmp_path):
    with GcsStore(tmp_path / "g.db") as s:
        ids = [s.commit_frame([], T0_US + k, [], [], {"k": k}) for k in range(23)]
        assert [f.id for f in s.iter_frames(page=5)] == ids
        assert [f.tracker_state["k"] for f in s.iter_frames(T0_US + 20, page=2)] == [20, 21, 22]


@pytest.mark.parametrize("bad, match", [
    (lambda: ObjectRow(1, float("nan"), 0, 0, 4, 2, 1.5, 0, 0.9, ()), "object x"),
    (lambda: ObjectRow(1, 0, 0, 0, -4, 2, 1.5, 0, 0.9, ()), "object l"),
    (lambda: ObjectRow(1, 0, 0, 0, 4, 2, 1.5, 0, 0.9, (300,)), "seen_by"),
    (lambda: ObjectRow(1.5, 0, 0, 0, 4, 2, 1.5, 0, 0.9, ()), "track_id"),
    (lambda: MessageRow(T0_US, 256, "fused_boxes", b"x"), "sender_sysid"),
    (lambda: MessageRow(T0_US, 1, "fused_boxes", b""), "raw"),
    (lambda: MessageRow(-1, 1, "fused_boxes", b"x"), "t_rx_us"),
    (lambda: MessageRow(T0_US, 1, "", b"x"), "msg_type"),
    (lambda: StatusRow(T0_US, 1, [1, 2]), "mapping"),  # type: ignore[arg-type]
])
def test_bad_rows_raise_clear_errors(bad, match):
    with pytest.raises(StoreError, match=match):
        bad()


def test_bad_frames_store_nothing_and_the_store_goes_on(tmp_path):
    with GcsStore(tmp_path / "g.db") as s:
        s.commit_frame([_msg()], T0_US, [_obj(1)], [1], {})
        before = s.counts()
        for kwargs, match in [
            ({"objects": [_obj(1), _obj(1)]}, "duplicate track ids"),
            ({"tracker_state": {"x": float("nan")}}, "tracker_state"),
            ({"tracker_state": {"x": object()}}, "tracker_state"),
            ({"tracker_state": [1]}, "dict"),
            ({"uavs": [1, 999]}, "uavs"),
            ({"messages": [{"raw": b"x"}]}, "MessageRow"),
            ({"statuses": [StatusRow(T0_US, 2, {"x": float("inf")})]}, "status"),
            ({"t_us": -5}, "t_us"),
        ]:
            args = {"messages": [_msg()], "t_us": T0_US + 1, "objects": [_obj(2)], "uavs": [1], "tracker_state": {}}
            args.update(kwargs)
            with pytest.raises(StoreError, match=match):
                s.commit_frame(**args)
            assert s.counts() == before
        # a failure inside the transaction (after the frame and objects rows went in) rolls all of it back
        assert s._conn is not None
        s._conn.execute("CREATE TEMP TRIGGER poison BEFORE INSERT ON messages WHEN NEW.msg_type = 'poison' "
                        "BEGIN SELECT RAISE(ABORT, 'poisoned message'); END")
        poison = MessageRow(T0_US, 1, "poison", b"\x01")
        with pytest.raises(StoreError, match="poisoned message"):
            s.commit_frame([_msg(), poison], T0_US + 2, [_obj(1), _obj(2)], [1], {"k": 1})
        assert s.counts() == before and s.last_frame() is not None and s.last_frame()[2] == {}
        assert s.commit_frame([_msg()], T0_US + 3, [_obj(3)], [1], {"k": 2}) > 0


def test_concurrent_reader_sees_only_whole_frames(tmp_path):
    db = tmp_path / "g.db"
    with GcsStore(db) as w, GcsStore(db, create=False) as r:
        for k in range(30):
            w.commit_frame([_msg(k)], T0_US + k, [_obj(t) for t in range(k % 4)], [1], {"k": k})
            for f in r.frames():
                assert len(r.objects_of(f.id)) == f.n_objects
        assert r.counts() == w.counts()


def test_missing_foreign_and_newer_files(tmp_path):
    with pytest.raises(StoreError, match="no ground-station database"):
        GcsStore(tmp_path / "none.db", create=False)
    assert not (tmp_path / "none.db").exists()
    (tmp_path / "text.db").write_text("this is not sqlite at all, really not" * 50)
    with pytest.raises(StoreError, match="not a usable SQLite database"):
        GcsStore(tmp_path / "text.db")
    other = sqlite3.connect(tmp_path / "other.db")
    other.execute("CREATE TABLE people (name TEXT)")
    other.commit()
    other.close()
    with pytest.raises(SchemaVersionError, match="not a LIF ground-station database"):
        GcsStore(tmp_path / "other.db")
    with GcsStore(tmp_path / "new.db") as s:
        s.commit_frame([], T0_US, [], [], {})
    c = sqlite3.connect(tmp_path / "new.db")
    c.execute("INSERT INTO schema_version VALUES (?, 0)", (SCHEMA_VERSION + 1,))
    c.commit()
    c.close()
    with pytest.raises(SchemaVersionError, match=f"schema version {SCHEMA_VERSION + 1}, newer"):
        GcsStore(tmp_path / "new.db")


# The schema as the first release wrote it (kept here verbatim, independent of gcs.store.MIGRATIONS).
OLD_V1_SCRIPT = """
CREATE TABLE schema_version (version INTEGER PRIMARY KEY, applied_us INTEGER NOT NULL);
CREATE TABLE frames (id INTEGER PRIMARY KEY, t_us INTEGER NOT NULL, n_objects INTEGER NOT NULL CHECK (n_objects >= 0),
    uavs TEXT NOT NULL, tracker_state TEXT NOT NULL);
CREATE INDEX frames_t_us ON frames (t_us);
CREATE TABLE objects (frame_id INTEGER NOT NULL REFERENCES frames (id) ON DELETE CASCADE, track_id INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL, l REAL NOT NULL, w REAL NOT NULL, h REAL NOT NULL,
    yaw REAL NOT NULL, score REAL NOT NULL, seen_by TEXT NOT NULL, PRIMARY KEY (frame_id, track_id));
CREATE INDEX objects_track ON objects (track_id, frame_id);
CREATE TABLE messages (id INTEGER PRIMARY KEY, t_rx_us INTEGER NOT NULL,
    sender_sysid INTEGER NOT NULL CHECK (sender_sysid BETWEEN 0 AND 255), msg_type TEXT NOT NULL,
    t_capture_us INTEGER, frame_seq INTEGER, part_index INTEGER, part_count INTEGER,
    n_records INTEGER NOT NULL DEFAULT 0, wire_bytes INTEGER NOT NULL, raw BLOB NOT NULL);
CREATE INDEX messages_t_rx ON messages (t_rx_us);
CREATE INDEX messages_sender ON messages (sender_sysid, t_rx_us);
CREATE TABLE uav_status (id INTEGER PRIMARY KEY, t_rx_us INTEGER NOT NULL,
    sysid INTEGER NOT NULL CHECK (sysid BETWEEN 0 AND 255), status TEXT NOT NULL);
CREATE INDEX uav_status_sysid ON uav_status (sysid, t_rx_us);
INSERT INTO schema_version VALUES (1, 1700000000000000);
INSERT INTO frames VALUES (1, 1700000000000000, 2, '[1,2]', '{"next_track": 8}');
-- out of track order: v6's blocks sort them
INSERT INTO objects VALUES (1, 7, -5.0, 2.0, 0.8, 4.4, 1.8, 1.5, -1.0, 0.6, '[1,2]');
INSERT INTO objects VALUES (1, 3, 10.0, 20.0, 0.8, 4.5, 1.9, 1.6, 0.5, 0.7, '[1]');
INSERT INTO messages VALUES (1, 1700000000000000, 1, 'fused_boxes', 1699999999990000, 4, 0, 1, 2, 5, X'FD01020304');
INSERT INTO uav_status VALUES (1, 1700000000000000, 2, '{"uptime_ms": 10}');
"""


def _make_v1(path: Path) -> None:
    c = sqlite3.connect(path)
    c.executescript(OLD_V1_SCRIPT)
    c.close()


def test_a_damaged_object_block_is_named_not_misread(tmp_path):
    db = tmp_path / "g.db"
    with GcsStore(db) as s:
        fid = s.commit_frame([_msg()], T0_US, [_obj(3), _obj(7)], [1], None)
    c = sqlite3.connect(db)
    c.execute("UPDATE object_blocks SET x = substr(x, 1, 12) WHERE frame_id = ?", (fid,))  # a torn BLOB
    c.commit()
    c.close()
    with GcsStore(db) as s:
        with pytest.raises(StoreError, match="object block"):
            s.objects_of(fid)
        assert s.messages_of(fid) == [_msg()]  # the rest of the frame reads as it was


def test_migration_from_a_v1_file(tmp_path):
    db = tmp_path / "v1.db"
    _make_v1(db)
    with GcsStore(db) as s:
        assert s.schema_version == SCHEMA_VERSION == 6
        assert s._conn is not None
        assert [r[0] for r in s._conn.execute("SELECT version FROM schema_version ORDER BY version")] == [1, 2, 3, 4, 5,
                                                                                                      6]
        tables = {r[0] for r in s._conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        assert "objects" not in tables and "object_blocks" in tables  # v6: the rows moved into a block
        assert s._conn.execute("PRAGMA page_size").fetchone()[0] == 4096  # an old file keeps its pages
        indices = {r[0] for r in s._conn.execute("SELECT name FROM sqlite_master WHERE type = 'index'")}
        assert not indices & {"objects_track", "messages_sender", "uav_status_sysid"}  # v5: the write path
        assert s.last_snapshot() == (1, T0_US, {"next_track": 8})  # every frame before v5 is a snapshot
        assert s.last_frame() == (1, T0_US, {"next_track": 8})
        old = s.objects_of(1)
        assert [o.track_id for o in old] == [3, 7] and old[0].vx == 0.0 and old[1].seen_by == (1, 2)
        assert s.messages_of(1) == []  # v1 messages carry no frame link
        assert s.counts() == {"frames": 1, "objects": 2, "messages": 1, "uav_status": 1}
        fid = s.commit_frame([_msg()], T0_US + 1, [_obj(3)], [1], {"next_track": 8})
        assert fid == 2 and s.messages_of(fid) == [_msg()] and s.objects_of(fid)[0].vy == -0.25
    with GcsStore(db) as s:  # reopening a current file applies nothing
        assert s._conn is not None and s._conn.execute("SELECT COUNT(*) FROM schema_version").fetchone()[0] == 6


def test_a_failing_migration_changes_nothing(tmp_path, monkeypatch):
    db = tmp_path / "v1.db"
    _make_v1(db)
    broken = "CREATE TABLE later (a INTEGER); INSERT INTO later VALUES (1); SELECT no_such_function();"
    monkeypatch.setattr(gstore, "MIGRATIONS", [*gstore.MIGRATIONS, broken])
    monkeypatch.setattr(gstore, "SCHEMA_VERSION", len(gstore.MIGRATIONS))
    with pytest.raises(StoreError, match="no_such_function"):
        GcsStore(db)
    c = sqlite3.connect(db)
    assert [r[0] for r in c.execute("SELECT version FROM schema_version")] == [1]
    cols = [r[1] for r in c.execute("PRAGMA table_info(objects)")]
    assert "vx" not in cols and c.execute("SELECT name FROM sqlite_master WHERE name = 'later'").fetchone() is None
    c.close()


# --- kill -9 durability --------------------------------------------------------------------------------------------

CHILD_SRC = '''
"""Writes deterministic frames to a store forever (bounded by a deadline), resuming from last_frame()."""
import hashlib
import sys
import time

from gcs.store import MessageRow, ObjectRow, StatusRow
from gcs.stores import open_store

T0_US = 1_700_000_000_000_000


def content(k):
    """(messages, t_us, objects, uavs, tracker_state, statuses) of frame number k."""
    n_obj = 3 + (k * 7) % 40
    objs = [ObjectRow(100 * k + i, k + 0.25 * i, -2.0 * i, 0.8, 4.5, 1.9, 1.6, 0.01 * i, 0.5 + 0.01 * (i % 50),
                      (1 + i % 3, 4)) for i in range(n_obj)]
    msgs = [MessageRow(T0_US + 100_000 * k + j, 1 + j, "fused_boxes",
                       hashlib.sha256(f"{k}:{j}".encode()).digest() * (1 + j), T0_US + 100_000 * k, k, j, 3, n_obj)
            for j in range(3)]
    stats = [StatusRow(T0_US + 100_000 * k, 1 + k % 3, {"uptime_ms": k, "frames_done": k})]
    return msgs, T0_US + 100_000 * k, objs, [1, 2, 3], {"k": k, "next_k": k + 1}, stats


if __name__ == "__main__":
    db, slow = sys.argv[1], sys.argv[2] == "slow"
    store = open_store(db)
    if slow and store.backend == "sqlite":  # stretch every statement so that a kill lands inside a transaction
        store._conn.set_progress_handler(lambda: time.sleep(0.0005) or 0, 200)
    elif slow:  # PostgreSQL: a pause before every statement of the transaction (BEGIN is not sent by a cursor)
        import psycopg

        def slowed(method):
            def run(self, *args, **kwargs):
                time.sleep(0.01)
                return method(self, *args, **kwargs)
            return run

        psycopg.Cursor.execute = slowed(psycopg.Cursor.execute)
        psycopg.Cursor.executemany = slowed(psycopg.Cursor.executemany)
    last = store.last_frame()
    k = 0 if last is None else last[2]["next_k"]
    print(f"start {k}", flush=True)
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        msgs, t_us, objs, uavs, state, stats = content(k)
        print(f"writing {k}", flush=True)
        fid = store.commit_frame(msgs, t_us, objs, uavs, state, stats)
        print(f"committed {fid} {k}", flush=True)
        k += 1
    print("deadline", flush=True)
'''


def _run_child_until(script: Path, db: str, slow: bool, n_commits: int) -> tuple[int, dict[int, int], bool]:
    """Start the writer, SIGKILL it after it reported ``n_commits`` (+ a random few ms).

    -> (start k, {frame id: k} of the commits it reported, whether it died inside commit_frame).
    """
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, str(script), str(db), "slow" if slow else "fast"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:  # ends at EOF, i.e. when the child is gone
            lines.put(line)
        lines.put(None)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    committed: dict[int, int] = {}
    start_k = -1
    deadline = time.monotonic() + 60.0
    try:
        while len(committed) < n_commits:
            left = deadline - time.monotonic()
            assert left > 0, "the writer child did not commit in time"
            try:
                line = lines.get(timeout=min(left, 5.0))
            except queue.Empty:
                continue
            assert line is not None, f"writer child exited early: {proc.stderr.read() if proc.stderr else ''}"
            word, *vals = line.split()
            if word == "start":
                start_k = int(vals[0])
            elif word == "committed":
                committed[int(vals[0])] = int(vals[1])
        time.sleep(random.uniform(0.0, 0.004))
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=20)
    reader.join(timeout=20)
    assert not reader.is_alive()
    last_word = ""
    while True:  # what it printed before dying was committed too
        line = lines.get_nowait()
        if line is None:
            break
        word, *vals = line.split()
        last_word = word
        if word == "committed":
            committed[int(vals[0])] = int(vals[1])
    assert proc.stderr is not None
    proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    return start_k, committed, last_word == "writing"


def _check_db(db: str, content, reported: dict[int, int]) -> list[int]:
    """Every frame intact and consistent, every reported frame present; -> the k of every stored frame."""
    if not gstore.is_postgres_url(db):  # (a server checks its own pages and foreign keys)
        c = sqlite3.connect(db)
        try:
            assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            assert c.execute("PRAGMA foreign_key_check").fetchall() == []
        finally:
            c.close()
    ks = []
    with open_store(db) as s:
        for table in ("object_blocks", "messages", "uav_status"):
            assert s._query(f"SELECT COUNT(*) FROM {table} WHERE frame_id IS NULL "
                            "OR frame_id NOT IN (SELECT id FROM frames)")[0][0] == 0, table
        assert s._query("SELECT COUNT(*) FROM frames f WHERE n_objects != "
                        "(SELECT COALESCE(SUM(n), 0) FROM object_blocks o WHERE o.frame_id = f.id)")[0][0] == 0
        frames = {f.id: f for f in s.frames()}
        for fid, k in reported.items():
            assert fid in frames, f"frame {fid} (k={k}) was reported committed but is gone"
            assert frames[fid].tracker_state["k"] == k
        for fid, f in frames.items():
            k = f.tracker_state["k"]
            msgs, t_us, objs, uavs, state, stats = content(k)
            assert f.t_us == t_us and f.uavs == tuple(uavs) and f.tracker_state == state
            assert s.objects_of(fid) == objs, f"objects of frame {fid} differ"
            assert s.messages_of(fid) == msgs, f"messages of frame {fid} differ"
            assert s.statuses_of(fid) == stats
            ks.append(k)
    return ks


def test_kill_9_loses_nothing_committed_and_resumes(tmp_path, store_db):
    script = tmp_path / "writer.py"
    script.write_text(CHILD_SRC)
    content = runpy.run_path(str(script))["content"]
    db = store_db
    expect_start = 0
    died_writing = 0
    for round_, (slow, n) in enumerate([(False, 6), (True, 4), (False, 25), (True, 9), (True, 2)]):
        start_k, committed, inside = _run_child_until(script, db, slow, n)
        died_writing += inside
        assert start_k == expect_start, f"round {round_} resumed at {start_k}, expected {expect_start}"
        ks = _check_db(db, content, committed)
        assert ks == list(range(len(ks))), "frames missing or repeated across restarts"
        # at most the one frame whose COMMIT returned just before the kill, before its line was printed
        assert len(ks) - (max(committed.values()) + 1) in (0, 1)
        expect_start = len(ks)
    # the slow rounds stretch each transaction to tens of ms: the kill lands inside commit_frame there
    assert died_writing >= 1, "no kill landed inside a commit; the test did not test what it claims"
    with open_store(db) as s:  # and a plain store carries on from where the killed writer stopped
        last = s.last_frame()
        assert last is not None and last[2]["next_k"] == expect_start
        msgs, t_us, objs, uavs, state, stats = content(last[2]["next_k"])
        fid = s.commit_frame(msgs, t_us, objs, uavs, state, stats)
        # SQLite reuses the id of a rolled-back frame; a PostgreSQL identity skips it (ids only increase)
        assert (fid == last[0] + 1 if s.backend == "sqlite" else fid > last[0]) and s.objects_of(fid) == objs
    assert _check_db(db, content, {}) == list(range(expect_start + 1))


# --- exports -------------------------------------------------------------------------------------------------------

@pytest.fixture()
def small_db(tmp_path) -> Path:
    db = tmp_path / "small.db"
    with GcsStore(db) as s:
        s.commit_frame([_msg(0)], T0_US, [ObjectRow(1, 10.0, 20.0, 0.8, 4.0, 2.0, 1.5, 0.0, 0.9, (1, 2), 1.0, 0.0),
                                          ObjectRow(2, -30.0, 5.0, 0.7, 4.6, 1.8, 1.4, math.pi / 2, 0.6, (3,))],
                       [1, 2, 3], {})
        s.commit_frame([], T0_US + 100_000, [], [1], {})  # a frame without objects exports nothing
        s.commit_frame([_msg(1)], T0_US + 200_000,
                       [ObjectRow(1, 10.5, 20.0, 0.8, 4.0, 2.0, 1.5, 0.7, 0.8, (1,), 5.0, 0.5)], [1], {})
    return db


def test_export_jsonl(small_db, tmp_path):
    out = tmp_path / "o.jsonl"
    assert export(small_db, "jsonl", out) == 3
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["frame_id"], r["track_id"]) for r in rows] == [(1, 1), (1, 2), (3, 1)]
    assert all(tuple(r) == COLUMNS for r in rows)
    r = rows[1]
    assert r["t_us"] == T0_US and r["seen_by"] == [3] and r["x_m"] == -30.0 and r["yaw_deg"] == pytest.approx(90.0)
    lat, lon, alt = geodetic_from_enu([-30.0, 5.0, 0.7], DEFAULT_ORIGIN)
    assert r["lat_deg"] == pytest.approx(lat, abs=1e-9) and r["lon_deg"] == pytest.approx(lon, abs=1e-9)
    assert r["alt_m"] == pytest.approx(alt)
    assert rows[2]["vx_mps"] == 5.0 and rows[2]["t_us"] == T0_US + 200_000
    assert export(small_db, "jsonl", out, since_t_us=T0_US + 1) == 1


def test_export_csv(small_db, tmp_path):
    out = tmp_path / "o.csv"
    assert export(small_db, "csv", out) == 3
    text = out.read_text()
    assert text.splitlines()[0] == ",".join(COLUMNS)
    rows = list(csv.DictReader(io.StringIO(text)))
    assert len(rows) == 3 and rows[0]["seen_by"] == "1;2" and rows[1]["seen_by"] == "3"
    assert float(rows[2]["x_m"]) == 10.5 and int(rows[2]["t_us"]) == T0_US + 200_000
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary file was renamed away


def _ring_area(ring: list[list[float]]) -> float:
    xy = np.asarray(ring)
    return 0.5 * float(np.sum(xy[:-1, 0] * xy[1:, 1] - xy[1:, 0] * xy[:-1, 1]))


def test_export_geojson_is_valid(small_db, tmp_path):
    origin = GeoOrigin(-33.9, 151.2, 20.0)  # southern / eastern hemisphere: lon and lat must not be swapped
    out = tmp_path / "o.geojson"
    assert export(small_db, "geojson", out, origin) == 3
    doc = json.loads(out.read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 3
    with GcsStore(small_db) as s:
        stored = s.objects_of(1) + s.objects_of(3)
    for feat, obj in zip(doc["features"], stored, strict=True):
        assert feat["type"] == "Feature" and feat["geometry"]["type"] == "Polygon"
        (ring,) = feat["geometry"]["coordinates"]
        assert len(ring) == 5 and ring[0] == ring[-1], "the ring must be closed"
        for lon, lat in ring:
            assert abs(lon - origin.lon_deg) < 0.01 and abs(lat - origin.lat_deg) < 0.01
        assert _ring_area(ring) > 0, "exterior ring counter-clockwise (RFC 7946)"
        back = enu_from_geodetic([[lat, lon, origin.alt_m] for lon, lat in ring[:4]], origin)[:, :2]
        np.testing.assert_allclose(back, footprint_enu([obj])[0], atol=1e-3)  # corners to 1 mm
        np.testing.assert_allclose(back.mean(axis=0), [obj.x, obj.y], atol=1e-3)
        p = feat["properties"]
        assert p["track_id"] == obj.track_id and p["score"] == obj.score and p["seen_by"] == list(obj.seen_by)
        assert p["yaw_deg"] == pytest.approx(math.degrees(obj.yaw)) and p["size"] == [obj.l, obj.w, obj.h]
        assert isinstance(p["t_us"], int)
    # an axis-aligned box (yaw 0, l 4 m east, w 2 m north): its footprint spans l in lon and w in lat
    (ring,) = doc["features"][0]["geometry"]["coordinates"]
    lons, lats = [q[0] for q in ring], [q[1] for q in ring]
    r_n, r_e = origin.radii_m()
    assert max(lons) - min(lons) == pytest.approx(math.degrees(4.0 / (r_e * math.cos(math.radians(-33.9)))), abs=3e-9)
    assert max(lats) - min(lats) == pytest.approx(math.degrees(2.0 / r_n), abs=3e-9)


def test_export_empty_db_and_bad_arguments(tmp_path):
    db = tmp_path / "e.db"
    GcsStore(db).close()
    assert export(db, "geojson", tmp_path / "e.geojson") == 0
    assert json.loads((tmp_path / "e.geojson").read_text())["features"] == []
    assert export(db, "csv", tmp_path / "e.csv") == 0 and (tmp_path / "e.csv").read_text() == ",".join(COLUMNS) + "\n"
    with pytest.raises(ValueError, match="unknown export format"):
        export(db, "kml", tmp_path / "x.kml")
    with pytest.raises(StoreError, match="no ground-station database"):
        export(tmp_path / "missing.db", "jsonl", tmp_path / "x.jsonl")
    with pytest.raises(ValueError, match="refusing to overwrite"):
        export(db, "jsonl", db)


def test_export_migrates_a_v1_file(tmp_path):
    db = tmp_path / "v1.db"
    _make_v1(db)
    assert export(db, "jsonl", tmp_path / "v1.jsonl") == 2
    rows = [json.loads(x) for x in (tmp_path / "v1.jsonl").read_text().splitlines()]
    assert [r["track_id"] for r in rows] == [3, 7] and rows[0]["vx_mps"] == 0.0


def _cli(argv: list[str]) -> int:
    from lif.errors import CliError

    parser = argparse.ArgumentParser(prog="lif gcs")
    register_export(parser.add_subparsers(dest="gcs_command"))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CliError as exc:
        return f"error: {exc}"  # type: ignore[return-value]


def test_export_cli(small_db, tmp_path, capsys):
    out = tmp_path / "cli.geojson"
    assert _cli(["export", "--db", str(small_db), "--format", "geojson", "--out", str(out),
                 "--origin", "10.5,20.25,100"]) == 0
    doc = json.loads(out.read_text())
    lon, lat = doc["features"][0]["geometry"]["coordinates"][0][0]
    assert abs(lat - 10.5) < 0.01 and abs(lon - 20.25) < 0.01 and doc["lif_origin"]["alt_m"] == 100.0
    assert "3 object records" in capsys.readouterr().err
    assert _cli(["export", "--db", str(small_db), "--format", "jsonl"]) == 0  # stdout by default
    assert len(capsys.readouterr().out.splitlines()) == 3
    assert _cli(["export", "--db", str(small_db), "--out", str(tmp_path / "x.csv")]) == 0  # format from the suffix
    assert (tmp_path / "x.csv").read_text().startswith("frame_id,")
    assert "cannot be told" in _cli(["export", "--db", str(small_db), "--out", str(tmp_path / "x.txt")])
    assert "no ground-station database" in _cli(["export", "--db", str(tmp_path / "nope.db"), "--format", "csv"])
    with pytest.raises(SystemExit):
        _cli(["export", "--db", str(small_db), "--format", "csv", "--origin", "95,0"])
    assert "bad --origin" in capsys.readouterr().err
    assert parse_origin("1,2") == GeoOrigin(1.0, 2.0, 0.0)


def test_message_rows_from_decoded_codec_results():
    header = codec.PartHeader(7, T0_US - 40_000, 12, 1, 2, (3.0, -4.0))
    part = codec.BoxesPart(header, np.zeros((5, 7)), np.full(5, 0.5), fused=True)
    m = MessageRow.from_decoded(T0_US, b"\xfd" * 60, part)
    assert (m.msg_type, m.sender_sysid, m.t_capture_us, m.frame_seq, m.part_index, m.part_count, m.n_records,
            m.wire_bytes) == ("fused_boxes", 7, T0_US - 40_000, 12, 1, 2, 5, 60)
    s = MessageRow.from_decoded(T0_US, b"\xfd" * 30, codec.NodeStatus(sender_sysid=9))
    assert (s.msg_type, s.sender_sysid, s.t_capture_us, s.n_records) == ("node_status", 9, None, 0)
    with pytest.raises(StoreError, match="t_capture_us"):  # a uint64 beyond SQLite's int64: refused clearly
        MessageRow.from_decoded(T0_US, b"\xfd", codec.BoxesPart(
            codec.PartHeader(7, 2**64 - 1, 0, 0, 1, (0.0, 0.0)), np.zeros((0, 7)), np.zeros(0), fused=True))


def test_object_columns_of_arrays_are_the_rows_made_one_at_a_time_and_bad_values_are_named():
    def rows_of(*arrays):
        return ObjectColumns.of_arrays(*arrays).rows()

    rng = np.random.default_rng(3)
    n = 300
    ids = rng.permutation(10_000)[:n].tolist()
    boxes = rng.normal(0, 50, (n, 7))
    boxes[:, 3:6] = np.abs(boxes[:, 3:6])
    scores, vel = rng.uniform(0, 1, n), rng.normal(0, 5, (n, 2))
    seen = [tuple(sorted(set(rng.integers(1, 256, rng.integers(1, 4)).tolist()))) for _ in range(n)]
    one_by_one = [ObjectRow(i, *b.tolist(), float(s), sb, *v.tolist())
                  for i, b, s, sb, v in zip(ids, boxes, scores, seen, vel, strict=True)]
    assert rows_of(ids, boxes, scores, seen, vel) == one_by_one
    assert rows_of([], np.zeros((0, 7)), [], [], np.zeros((0, 2))) == []
    bad = boxes.copy()
    bad[17, 4] = -1.0
    with pytest.raises(StoreError, match="object w"):
        rows_of(ids, bad, scores, seen, vel)
    with pytest.raises(StoreError, match="seen_by"):
        rows_of(ids, boxes, scores, seen[:-1] + [(300,)], vel)
    with pytest.raises(StoreError, match="lengths"):
        rows_of(ids[:-1], boxes, scores, seen, vel)


@settings(max_examples=200, deadline=None)
@given(st.tuples(st.integers(-5, 2**64), st.integers(-3, 300), st.sampled_from(["fused_boxes", "", "x" * 65]),
                 st.binary(max_size=8), st.integers(-2, 2**63), st.integers(-1, 70000), st.integers(-1, 9),
                 st.integers(-1, 9), st.integers(-1, 40)))
def test_a_part_row_is_the_row_the_checking_constructor_makes(values):
    # MessageRow.of_part (the station's receive path) skips only the frozen setattr, never a check
    try:
        want = MessageRow(*values)
    except StoreError as exc:
        with pytest.raises(StoreError, match=re.escape(str(exc))):
            MessageRow.of_part(*values)
        return
    got = MessageRow.of_part(*values)
    assert got == want and repr(got) == repr(want) and hash(got) == hash(want)
