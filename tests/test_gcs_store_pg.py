"""The ground station's PostgreSQL store (gcs/store_pg.py) against a real throw-away server (tests/conftest.py).

The same reads as the SQLite store for the same frames, all-or-nothing frames, versioned migrations (from a v1
schema, a failing one changes nothing, a newer or foreign schema is refused, concurrent openers migrate once),
the area query (PostGIS ``ST_Intersects`` on the footprint column, the column filter without PostGIS and
SQLite's agree with gcs.footprint), ``lif gcs export --bbox`` and ``lif gcs migrate`` on a URL. The kill -9
durability tests of both stores are in test_gcs_store.py and test_gcs_station.py (parametrised).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import store_pg
from gcs.footprint import check_bbox, footprint_enu, intersects_bbox
from gcs.store import (
    SCHEMA_VERSION,
    GcsStore,
    MessageRow,
    ObjectRow,
    SchemaVersionError,
    StatusRow,
    StoreError,
)
from gcs.store_pg import PG_MIGRATIONS, PgStore, parse_url
from gcs.stores import open_store

REPO = Path(__file__).resolve().parents[1]
T0_US = 1_700_000_000_000_000


def _frame(k: int) -> tuple:
    objs = [ObjectRow(10 * k + i, 3.0 * i - k, 0.5 * i, 0.8, 4.5, 1.9, 1.6, 0.1 * i, 0.9 - 0.01 * i, (1, 2 + i % 3),
                      0.5 * i, -0.25) for i in range(5)]
    msgs = [MessageRow(T0_US + k * 100 + j, 1 + j, "fused_boxes", bytes([0xFD, k, j]) + bytes(range(30)),
                       T0_US - 5000, k, j, 2, 3) for j in range(2)]
    stats = [StatusRow(T0_US + k, 2, {"uptime_ms": k, "frame_rate_hz": 9.5, "name": "ü"})]
    state = {"next_track": 10 * k + 5, "tracks": [[1.0, 2.5e-7, -3]], "nested": {"b": 1, "a": [None, True]}}
    return msgs, T0_US + k * 100_000, objs, [1, 2, 3], state, stats


def _raw(url: str):
    import psycopg

    conninfo, schema, _ = parse_url(url)
    conn = psycopg.connect(conninfo, autocommit=True)
    conn.execute(f"CREATE SCHEMA IF NOT EXISTS {schema}")
    conn.execute(f"SET search_path TO {schema}")
    return conn


def test_same_frames_read_back_the_same_as_from_sqlite(pg_url, tmp_path):
    with PgStore(pg_url) as pg, GcsStore(tmp_path / "g.db") as lite:
        assert pg.schema_version == SCHEMA_VERSION and pg.backend == "postgresql"
        for s in (pg, lite):
            assert s.last_frame() is None and s.counts() == {"frames": 0, "objects": 0, "messages": 0,
                                                             "uav_status": 0}
            for k in range(3):
                s.commit_frame(*_frame(k), streams={(0, 1 + k, 191): 1000 + k})
            s.save_signing_streams({(0, 1, 191): 999, (0, 2, 191): 5000})  # per stream the larger mark stays
        assert pg.counts() == lite.counts() == {"frames": 3, "objects": 15, "messages": 6, "uav_status": 3}
        assert pg.frames() == lite.frames() and pg.last_frame() == lite.last_frame()
        assert pg.last_frame()[2] == _frame(2)[4]  # JSONB keeps the values (not the key order: nobody needs it)
        for f in pg.frames():
            assert pg.objects_of(f.id) == lite.objects_of(f.id) == sorted(_frame(f.id - 1)[2],
                                                                          key=lambda o: o.track_id)
            assert pg.messages_of(f.id) == lite.messages_of(f.id) == _frame(f.id - 1)[0]
            assert pg.statuses_of(f.id) == lite.statuses_of(f.id)
        assert pg.signing_streams() == lite.signing_streams() == {(0, 1, 191): 1000,
                                                                   (0, 2, 191): 5000, (0, 3, 191): 1002}
        assert pg.count_messages_from(1) == 3 and pg.count_messages_from(77) == 0
        assert [f.id for f in pg.iter_frames(page=2)] == [1, 2, 3]
        assert [f.id for f in pg.iter_frames(T0_US + 150_000)] == [3]
    with pytest.raises(StoreError, match="closed"):
        pg.counts()


def test_an_sqlite_store_moves_into_a_schema_with_its_objects(pg_url, tmp_path):
    # deploy/scale/SCALE.md's move: the frames with their ids (psql \copy there; SQL here), then the blocks
    with GcsStore(tmp_path / "g.db") as lite, PgStore(pg_url) as pg:
        for k in range(3):
            lite.commit_frame(*_frame(k)[:5])
        lite.commit_frame([], T0_US + 900_000, [], [1], None)  # an empty instant: no objects to move
        conn = _raw(pg_url)
        for f in lite.frames():
            conn.execute("INSERT INTO frames (id, t_us, n_objects, uavs, tracker_state) VALUES (%s, %s, %s, %s, %s)",
                         (f.id, f.t_us, f.n_objects, json.dumps(list(f.uavs)), json.dumps(f.tracker_state)))
        conn.close()
        assert pg.copy_object_blocks(lite) == 15
        assert [pg.objects_of(f.id) for f in pg.frames()] == [lite.objects_of(f.id) for f in lite.frames()]
        assert pg.objects_of(4) == [] and pg.counts()["objects"] == 15
        with pytest.raises(StoreError, match="not copied"):  # twice: the blocks are there, nothing more goes in
            pg.copy_object_blocks(lite)
        assert pg.counts()["objects"] == 15


def test_tables_and_types_on_the_server_are_the_documented_ones(pg_url):
    with PgStore(pg_url) as s:
        cols = dict(((t, c), d) for t, c, d in s._query(
            "SELECT table_name, column_name, data_type FROM information_schema.columns WHERE table_schema = ?",
            (s.schema,)))
    assert cols[("frames", "tracker_state")] == "jsonb" and cols[("messages", "raw")] == "bytea"
    assert cols[("object_blocks", "x")] == "ARRAY" and cols[("object_blocks", "seen_by")] == "jsonb"
    assert cols[("frames", "t_us")] == "bigint" and cols[("object_blocks", "n")] == "bigint"
    assert {t for t, _ in cols} == {"schema_version", "frames", "object_blocks", "messages", "uav_status",
                                    "signing_streams", "handover"}


def test_a_bad_frame_stores_nothing_and_the_store_goes_on(pg_url):
    with PgStore(pg_url) as s:
        s.commit_frame(*_frame(0))
        before = s.counts()
        with pytest.raises(StoreError, match="duplicate track ids"):
            s.commit_frame([], T0_US + 1, [_frame(0)[2][0]] * 2, [1], {})
        conn = _raw(pg_url)  # a failure inside the transaction, after the frame and objects rows went in
        conn.execute("CREATE FUNCTION poison() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
                     "IF NEW.msg_type = 'poison' THEN RAISE EXCEPTION 'poisoned message'; END IF; RETURN NEW; END $$")
        conn.execute("CREATE TRIGGER poison BEFORE INSERT ON messages FOR EACH ROW EXECUTE FUNCTION poison()")
        conn.close()
        msgs, t, objs, uavs, state, stats = _frame(1)
        with pytest.raises(StoreError, match="poisoned message"):
            s.commit_frame([*msgs, MessageRow(T0_US, 1, "poison", b"\x01")], t, objs, uavs, state, stats)
        assert s.counts() == before and s.last_frame()[2] == _frame(0)[4]
        assert s.commit_frame(*_frame(2)) > 1


def test_migration_from_a_v1_schema_and_refusals(pg_url, pg_server):
    conn = _raw(pg_url)
    conn.execute(PG_MIGRATIONS[0])
    conn.execute("INSERT INTO frames VALUES (1, %s, 2, '[1]', '{\"next_track\": 8}')", (T0_US,))
    conn.execute("INSERT INTO frames VALUES (2, %s, 0, '[]', '{\"next_track\": 8}')", (T0_US + 1,))
    # out of track order: v6's blocks sort them
    conn.execute("INSERT INTO objects VALUES (1, 7, -5.0, 2.0, 0.8, 4.4, 1.8, 1.5, -1.0, 0.6, '[1, 2]')")
    conn.execute("INSERT INTO objects VALUES (1, 3, 10.0, 20.0, 0.8, 4.5, 1.9, 1.6, 0.5, 0.7, '[1]')")
    with pytest.raises(Exception, match="already has a schema_version"):  # a version file guards itself
        conn.execute(PG_MIGRATIONS[0])
    with PgStore(pg_url) as s:
        assert s.schema_version == 6
        assert [r[0] for r in s._query("SELECT version FROM schema_version ORDER BY version")] == [1, 2, 3, 4, 5, 6]
        assert s.last_frame() == (2, T0_US + 1, {"next_track": 8}) and s.objects_of(2) == []
        assert s.objects_of(1) == [ObjectRow(3, 10.0, 20.0, 0.8, 4.5, 1.9, 1.6, 0.5, 0.7, (1,)),
                                   ObjectRow(7, -5.0, 2.0, 0.8, 4.4, 1.8, 1.5, -1.0, 0.6, (1, 2))]
        assert s.counts()["objects"] == 2 and s.allocate_track_ids(1)[0] >= 1
        assert s.commit_frame(*_frame(1)) == 3  # the identity goes on after the copied ids
    with PgStore(pg_url) as s:  # reopening a current schema applies nothing
        assert s._query("SELECT COUNT(*) FROM schema_version")[0][0] == 6
    conn.execute("INSERT INTO schema_version VALUES (%s, 0)", (SCHEMA_VERSION + 1,))
    with pytest.raises(SchemaVersionError, match=f"schema version {SCHEMA_VERSION + 1}, newer"):
        PgStore(pg_url)
    conn.execute("CREATE SCHEMA other")
    conn.execute("CREATE TABLE other.people (name TEXT)")
    conn.close()
    with pytest.raises(SchemaVersionError, match="not a LIF ground-station store"):
        PgStore(pg_server.url(schema="other"))
    with pytest.raises(StoreError, match=r"no ground-station store .*no such schema"):
        PgStore(pg_server.url(schema="never_made"), create=False)


def test_a_failing_migration_changes_nothing(pg_url, monkeypatch):
    conn = _raw(pg_url)
    conn.execute(PG_MIGRATIONS[0])
    broken = "CREATE TABLE later (a BIGINT); INSERT INTO later VALUES (1); SELECT no_such_function();"
    monkeypatch.setattr(store_pg, "PG_MIGRATIONS", [*PG_MIGRATIONS, broken])
    monkeypatch.setattr(store_pg, "SCHEMA_VERSION", len(PG_MIGRATIONS) + 1)
    with pytest.raises(StoreError, match="no_such_function"):
        PgStore(pg_url)
    assert [r[0] for r in conn.execute("SELECT version FROM schema_version")] == [1]
    assert conn.execute("SELECT to_regclass('later')").fetchone()[0] is None
    assert conn.execute("SELECT COUNT(*) FROM information_schema.columns WHERE table_name = 'objects' "
                        "AND column_name = 'vx' AND table_schema = current_schema()").fetchone()[0] == 0
    conn.close()


def test_stations_opening_one_new_schema_at_once_migrate_it_once(pg_url):
    errors: list[BaseException] = []
    stores: list[PgStore] = []

    def opener() -> None:
        try:
            stores.append(PgStore(pg_url))
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=opener) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    try:
        assert not errors and len(stores) == 4
        versions = stores[0]._query("SELECT version FROM schema_version ORDER BY version")
        assert [r[0] for r in versions] == list(range(1, SCHEMA_VERSION + 1))
    finally:
        for s in stores:
            s.close()


def test_the_url_names_the_schema_and_hides_the_password():
    conninfo, schema, shown = parse_url("postgresql://lif:s3cret@db.ops:5433/lif?schema=lif_shard_a&sslmode=require")
    assert schema == "lif_shard_a" and "schema" not in conninfo and "sslmode=require" in conninfo
    assert "s3cret" not in shown and "s3cret" in conninfo and shown.startswith("postgresql://lif:***@db.ops:5433")
    assert parse_url("postgresql:///lif")[1] == "lif"
    with pytest.raises(StoreError, match="schema='Robert; DROP'"):
        open_store("postgresql:///lif?schema=Robert; DROP")


# --- areas ---------------------------------------------------------------------------------------------------------

def _random_objects(rng: np.random.Generator, n: int) -> list[ObjectRow]:
    xy = rng.uniform(-60.0, 60.0, (n, 2))
    lw = rng.uniform(0.5, 12.0, (n, 2))
    yaw = rng.uniform(-math.pi, math.pi, n)
    return [ObjectRow(i, float(xy[i, 0]), float(xy[i, 1]), 0.8, float(lw[i, 0]), float(lw[i, 1]), 1.6,
                      float(yaw[i]), 0.5, (1,)) for i in range(n)]


def test_the_swarm_wide_view_holds_each_object_once(pg_server):
    # deploy/scale/postgres/100_global.sql over two shards' stores (its schema names, dropped after): each instant's
    # blocks unnested, an object from the shard whose core holds its centre only (a: x < 0, b: x >= 0)
    import psycopg

    text = (REPO / "deploy" / "scale" / "postgres" / "100_global.sql").read_text(encoding="utf-8")
    conninfo, _, _ = parse_url(pg_server.url())
    conn = psycopg.connect(conninfo, autocommit=True)
    try:
        for shard, xs in (("a", (-5.0, 3.0)), ("b", (-2.0, 7.0, 12.5))):
            with PgStore(pg_server.url(schema=f"lif_shard_{shard}")) as s:
                s.commit_frame([], T0_US, [ObjectRow(10 * (shard == "b") + i + 1, x, 1.0, 0.8, 4.5, 1.9, 1.6, 0.1,
                                                     0.9, (1, 2 + i), 0.5, 0.0) for i, x in enumerate(xs)], [1], None)
                s.commit_frame([], T0_US + 100_000, [], [1], None)  # an instant without objects adds no row
        for _ in range(2):  # rerunning it is safe
            conn.execute(text)
        rows = conn.execute("SELECT shard, t_us, frame_id, track_id, x, seen_by::text FROM lif_global.owned_objects "
                            "ORDER BY shard, track_id").fetchall()
        assert rows == [("a", T0_US, 1, 1, -5.0, "[1, 2]"), ("b", T0_US, 1, 12, 7.0, "[1, 3]"),
                        ("b", T0_US, 1, 13, 12.5, "[1, 4]")]
    finally:
        conn.execute("DROP SCHEMA IF EXISTS lif_global, lif_shard_a, lif_shard_b CASCADE")
        conn.close()


def test_area_queries_agree_on_every_store(pg_url, pg_server, tmp_path):
    rng = np.random.default_rng(7)
    objs = _random_objects(rng, 400)
    boxes = []
    for _ in range(30):
        (x0, x1), (y0, y1) = np.sort(rng.uniform(-50, 50, (2, 2)), axis=1).tolist()
        boxes.append(check_bbox((x0, y0, x1, y1)))
    boxes += [(-1000.0, -1000.0, 1000.0, 1000.0), (200.0, 200.0, 300.0, 300.0)]  # everything, nothing
    with PgStore(pg_url) as pg, PgStore(pg_url, postgis=False) as plain, GcsStore(tmp_path / "g.db") as lite:
        assert pg.postgis == pg_server.postgis and not plain.postgis
        fid = pg.commit_frame([], T0_US, objs, [1], {})
        assert lite.commit_frame([], T0_US, objs, [1], {}) == fid
        n_hits = []
        for b in boxes:
            want = [o for o, hit in zip(objs, intersects_bbox(objs, b), strict=True) if hit]
            assert pg.objects_of(fid, b) == plain.objects_of(fid, b) == lite.objects_of(fid, b) == want, b
            n_hits.append(len(want))
        assert n_hits[-2:] == [400, 0] and 0 < min(n_hits[:-2]) and max(n_hits[:-2]) < 400
    with pytest.raises(ValueError, match="minimum exceeds"):
        check_bbox((1.0, 0.0, 0.0, 1.0))


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-100, 100), y=st.floats(-100, 100), l=st.floats(0.1, 20), w=st.floats(0.1, 20),
       yaw=st.floats(-7, 7), dx=st.floats(-50, 50), dy=st.floats(-50, 50))
def test_footprint_area_test_properties(x, y, l, w, yaw, dx, dy):
    box = np.array([[x, y, l, w, yaw]])
    area = (x + dx - 1.0, y + dy - 1.0, x + dx + 1.0, y + dy + 1.0)
    hit = bool(intersects_bbox(box, area)[0])
    far = math.hypot(dx, dy) > 1.5 + 0.5 * math.hypot(l, w) + 1e-6  # apart by more than both half-diagonals
    near = abs(dx) <= 1.0 - 1e-6 and abs(dy) <= 1.0 - 1e-6  # the box's centre lies inside the area
    assert not (far and hit) and not (near and not hit)
    if abs(math.sin(yaw)) < 1e-12:  # axis-aligned: plain interval overlap (but where it only just touches)
        margin = min(abs(abs(dx) - 1.0 - l / 2), abs(abs(dy) - 1.0 - w / 2))
        assert hit == (abs(dx) <= 1.0 + l / 2 and abs(dy) <= 1.0 + w / 2) or margin < 1e-9
    corners = footprint_enu(box)[0]
    inside = ((corners[:, 0] >= area[0]) & (corners[:, 0] <= area[2]) & (corners[:, 1] >= area[1])
              & (corners[:, 1] <= area[3]))
    assert not (inside.any() and not hit)  # a corner in the area is a hit


# --- the command line ------------------------------------------------------------------------------------------------

def _lif(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lif", *argv], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_lif_gcs_migrate_and_export_bbox_on_postgresql(pg_url, tmp_path):
    r = _lif("gcs", "migrate", "--db", pg_url)
    assert r.returncode == 0 and f"is at store version {SCHEMA_VERSION}" in r.stderr, r.stderr
    lite_db = tmp_path / "g.db"
    with PgStore(pg_url) as pg, GcsStore(lite_db) as lite:
        for s in (pg, lite):
            for k in range(3):
                s.commit_frame(*_frame(k))
    area = "-1.5,-0.1,4,1.2"
    outs = {}
    for name, db in (("pg", pg_url), ("lite", str(lite_db))):
        out = tmp_path / f"{name}.jsonl"
        r = _lif("gcs", "export", "--db", db, "--out", str(out), f"--bbox={area}")  # = : it starts with -
        assert r.returncode == 0, r.stderr
        assert "in x,y [-1.5, 4.0] x [-0.1, 1.2] m" in r.stderr
        outs[name] = [json.loads(line) for line in out.read_text().splitlines()]
    assert outs["pg"] == outs["lite"]
    assert 0 < len(outs["pg"]) < 15 and all(-10 < rec["x_m"] < 10 for rec in outs["pg"])
    r = _lif("gcs", "export", "--db", pg_url.replace("&schema=", "&schema=z"), "--format", "jsonl")
    assert r.returncode != 0 and "no ground-station store" in r.stderr
    r = _lif("gcs", "export", "--db", pg_url, "--bbox", "1,2,3", "--format", "jsonl")
    assert r.returncode != 0 and "bad --bbox" in r.stderr
