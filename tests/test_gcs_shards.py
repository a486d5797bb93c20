"""Sharded ground stations (gcs/shards.py): the layout, swarm-wide track ids, the handover of identities at a
border, and two real `lif gcs run` shards on a throw-away PostgreSQL server with cars driving across their border,
one shard killed with SIGKILL and restarted."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from gcs.aggregate import Aggregator, Tracker, UavFrame
from gcs.shards import Layout, LayoutError, ShardRole, load_layout, match_rows, shard_url
from gcs.station import GroundStation
from gcs.store import GcsStore, HandoverRow, ObjectRow
from gcs.stores import open_store
from lifcore.mavlink import codec
from lifcore.mavlink.secure_link import SecureLink, generate_key_file, load_key
from lifcore.mavlink.transport import CaptureTransport
from tests.net_helpers import free_udp_port
from tests.test_gcs_station import KEY, _wait_bound

ROOT = Path(__file__).resolve().parents[1]
LAYOUT_FILE = ROOT / "deploy" / "scale" / "shards.toml"
T0 = 1_800_000_000_000_000
STEP_US = 500_000  # 2 Hz keyframes


def test_the_deploy_layout_gives_every_point_one_owner_and_the_neighbours():
    layout = load_layout(LAYOUT_FILE)
    assert [s.name for s in layout.shards] == ["a", "b"]
    assert layout.owner(-0.01, 0.0) == "a" and layout.owner(0.0, 0.0) == "b"  # half-open at the border
    assert layout.owner(5000.0, 0.0) is None
    assert [s.name for s in layout.neighbours("a")] == ["b"]
    assert layout.handover_m > 0 and layout.margin_m == 102.4


def test_a_layout_with_overlapping_cores_is_refused_with_its_names(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[shard]]\nname = "a"\npg_schema = "s_a"\ncore_x_m = [0.0, 10.0]\ncore_y_m = [0.0, 10.0]\n'
                   '[[shard]]\nname = "b"\npg_schema = "s_b"\ncore_x_m = [5.0, 20.0]\ncore_y_m = [0.0, 10.0]\n')
    with pytest.raises(LayoutError, match="shards a and b overlap"):
        load_layout(bad)
    with pytest.raises(ValueError, match="PostgreSQL"):
        shard_url(str(tmp_path / "gcs.sqlite"), "s_a")
    with pytest.raises(ValueError, match="schema=other"):
        shard_url("postgresql:///lif?schema=other", "s_a")
    assert "schema=s_b" in shard_url("postgresql:///lif?schema=s_a", "s_b", strict=False)


def test_tracker_takes_ids_from_its_source_and_relabels_without_duplicates():
    drawn = iter(range(100, 200))
    tr = Tracker()
    tr.id_source = lambda n: [next(drawn) for _ in range(n)]
    det = [(np.array([x, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]), 0.9, (1,)) for x in (0.0, 30.0)]
    assert [o.track_id for o in tr.update(T0, det)] == [100, 101]
    assert tr.relabel({100: 7, 101: 7}) == {100: 7}  # 7 twice: the second would duplicate it
    assert tr.relabel({101: 7}) == {}
    objs = tr.update(T0 + STEP_US, det)
    assert sorted(o.track_id for o in objs) == [7, 101]
    again = Tracker.from_state(json.loads(json.dumps(tr.state())))  # a relabelled state resumes
    assert sorted(again.track_ids()) == [7, 101]


def test_a_neighbours_track_is_matched_where_its_velocity_puts_it():
    rows = [(T0, 5, 10.0, 0.0, 10.0, 0.0, True), (T0, 6, 30.0, 0.0, 0.0, 0.0, True)]
    xy = np.array([[15.2, 0.1], [30.5, 0.0], [60.0, 0.0]])
    assert sorted(match_rows(T0 + STEP_US, xy, rows)) == [(0, 5), (1, 6)]  # the third has no counterpart
    assert match_rows(T0 + STEP_US, np.array([[10.0, 0.0]]), rows[:1]) == []  # where it was, not where it is


def test_sqlite_track_ids_never_repeat_what_the_file_holds(tmp_path):
    db = tmp_path / "gcs.sqlite"
    with GcsStore(db) as s:
        a = s.allocate_track_ids(3)
        s.commit_frame([], T0, [ObjectRow(a[-1], 0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.9, (1,))], [1], {"next_id": 2},
                       handover=[HandoverRow(a[-1], 0.0, 0.0, 1.0, 0.0, True)])
        assert s.handover_rows(T0, T0) == [(T0, a[-1], 0.0, 0.0, 1.0, 0.0, True)]
    with GcsStore(db) as s:
        assert min(s.allocate_track_ids(2)) > max(a)


def test_postgres_track_ids_are_one_sequence_for_every_shard(pg_server):
    g = f"g_{uuid.uuid4().hex[:12]}"
    urls = [pg_server.url(schema=f"s_{uuid.uuid4().hex[:12]}") + f"&global={g}" for _ in range(2)]
    with open_store(urls[0]) as a, open_store(urls[1]) as b:
        ids = a.allocate_track_ids(3) + b.allocate_track_ids(2) + a.allocate_track_ids(1)
    assert len(set(ids)) == 6


def test_a_car_entering_the_core_takes_the_id_its_owner_gave_it_even_when_the_rows_came_late(tmp_path):
    """Shard a follows a car in its band before any row of shard b names it (b's rows come late: b started
    later, or commits later); when the car crosses into a's core, a takes b's id. Deterministic, in one process:
    b's store is an SQLite file here, written as b's station writes it."""
    layout = load_layout(LAYOUT_FILE)
    b_db = tmp_path / "b.sqlite"
    role = ShardRole(layout, "a", lambda spec: str(b_db))
    agg = Aggregator(area=(-1122.4, 20.0, -622.4, 622.4))
    agg.tracker.id_source = lambda n: list(range(500, 500 + n))  # a's own ids

    def instant(k: int, x: float):
        box = np.array([[x, 8.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
        frame = UavFrame(1, T0 + k * STEP_US, (-40.0, 0.0), box, np.array([0.8]))
        return role.resolve(agg.aggregate(T0 + k * STEP_US, [frame]), agg.tracker)

    kept, rows = instant(0, 8.0)  # in b's core: a follows it, stores nothing, offers it as not owned
    assert kept.objects == () and [(r.track_id, r.owned) for r in rows] == [(500, False)]
    kept, _ = instant(1, 3.0)  # b's store does not exist yet: a keeps its own id, still not stored
    assert kept.objects == ()
    with GcsStore(b_db) as b:  # b comes up and commits the instant: it owns the car as track 7
        b.commit_frame([], T0 + STEP_US, [], [1], {}, handover=[HandoverRow(7, 3.0, 8.0, -10.0, 0.0, True)])
    role._next_try.clear()  # (b's store is looked for again at once, not REOPEN_PERIOD_S later)
    kept, rows = instant(2, -2.0)  # the car crossed into a's core: a takes b's id
    assert [o.track_id for o in kept.objects] == [7] and [(r.track_id, r.owned) for r in rows] == [(7, True)]
    assert role.counters["handover_adopted"] == 1
    kept, _ = instant(3, -7.0)
    assert [o.track_id for o in kept.objects] == [7]
    role.close()


# --- two real shards, a border and a kill -9 ---------------------------------------------------------------------

# cars (x0, y0, vx m/s): two drive across the border x = 0 in opposite directions, one parked in each core
CARS = [(-22.0, 0.0, 10.0), (23.0, 8.0, -10.0), (-60.0, -20.0, 0.0), (70.0, 15.0, 0.0)]
UAVS = {1: (-40.0, 0.0), 6: (40.0, 0.0)}  # sysid -> ground point: one UAV of mesh a (sysid 1), one of b (sysid 6)


def car_xy(k: int) -> np.ndarray:
    return np.array([(x + vx * k * STEP_US * 1e-6, y) for x, y, vx in CARS])


def _layout_copy(tmp_path: Path, tag: str) -> tuple[Path, Layout]:
    """deploy/scale/shards.toml with schemas of this test only (the server is shared by the whole run)."""
    text = LAYOUT_FILE.read_text(encoding="utf-8")
    text = text.replace('"lif_shard_a"', f'"{tag}_a"').replace('"lif_shard_b"', f'"{tag}_b"')
    text = text.replace('global_schema = "lif_global"', f'global_schema = "{tag}_g"')
    path = tmp_path / "shards.toml"
    path.write_text(text, encoding="utf-8")
    layout = load_layout(path)
    assert layout.global_schema == f"{tag}_g"
    return path, layout


class Swarm:
    """The UAVs: each signs its frames once and sends every datagram to both shards (what the backhaul does)."""

    def __init__(self, key: bytes, ports: list[int], cars: Callable[[int], np.ndarray] = car_xy) -> None:
        self.cars = cars  # the cars' world (x, y) at instant k
        self.sinks = {s: CaptureTransport() for s in UAVS}
        self.links = {s: SecureLink(self.sinks[s], key, 0, s, 191) for s in UAVS}
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ports = ports

    def datagrams(self, k: int) -> list[bytes]:
        """The signed datagrams of instant ``k``, every UAV's."""
        cars = self.cars(k)
        out = []
        for s, origin in UAVS.items():
            seen = cars[np.all(np.abs(cars - origin) < 102.4, axis=1)]
            off = 0.1 if s == 1 else -0.1  # the two views differ a little
            boxes = np.array([[x + off, y, 0.8, 4.5, 1.9, 1.6, 0.0] for x, y in seen]).reshape(-1, 7)
            sink = self.sinks[s]
            sink.sent.clear()
            for m in codec.encode_fused_boxes(boxes, np.full(len(boxes), 0.8), origin, T0 + k * STEP_US, k):
                self.links[s].send(m)
            out += sink.sent
        return out

    def send(self, k: int) -> None:
        for data in self.datagrams(k):
            for port in self.ports:
                self.sock.sendto(data, ("127.0.0.1", port))

    def close(self) -> None:
        self.sock.close()


def _frames(url: str) -> int:
    try:
        with open_store(url, create=False) as s:
            return s.counts()["frames"]
    except Exception:
        return 0


def _wait_frames(url: str, n: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    t_end = time.monotonic() + timeout_s
    while _frames(url) < n:  # bounded
        assert proc.poll() is None, proc.communicate(timeout=10)[0][-3000:]
        assert time.monotonic() < t_end, f"{url}: {_frames(url)} of {n} frames committed in {timeout_s} s"
        time.sleep(0.1)


def _stored(url: str) -> list[tuple]:
    with open_store(url, create=False) as s:
        return [(f.id, f.t_us, [(o.track_id, o.x) for o in s.objects_of(f.id)]) for f in s.frames()]


def test_two_shards_hand_cars_over_at_the_border_and_survive_a_kill_9(tmp_path, pg_server):
    tag = f"t{uuid.uuid4().hex[:10]}"
    layout_path, layout = _layout_copy(tmp_path, tag)
    base = pg_server.url().split("&schema=")[0]
    url = {s.name: shard_url(base, s.pg_schema, layout.global_schema) for s in layout.shards}
    key_file = tmp_path / "swarm.key"
    generate_key_file(key_file)
    ports = {"a": free_udp_port(), "b": free_udp_port()}
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def start(name: str) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "lif", "gcs", "run", "--shards", str(layout_path), "--shard", name, "--db", base,
               "--listen", f"udpin:127.0.0.1:{ports[name]}", "--key", str(key_file), "--http-port", "0",
               "--duration", "180", "--frame-wait-ms", "200"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
        _wait_bound(ports[name], proc)
        return proc

    procs = {n: start(n) for n in ("a", "b")}
    swarm = Swarm(load_key(key_file), [ports["a"], ports["b"]])
    try:
        def stream(k0: int, k1: int, alive: list[str], n0: dict[str, int]) -> None:
            for k in range(k0, k1):
                swarm.send(k)
                for n in alive:  # one instant at a time: each shard commits it before the next comes
                    _wait_frames(url[n], n0[n] + k - k0 + 1, procs[n])

        stream(0, 6, ["a", "b"], {"a": 0, "b": 0})  # both cars cross the border at k = 4..5
        procs["b"].send_signal(signal.SIGKILL)
        procs["b"].wait(10)
        before_b = _stored(url["b"])
        assert len(before_b) == 6
        stream(6, 8, ["a"], {"a": 6})  # b is down: what it owns now is seen by nobody
        procs["b"] = start("b")
        stream(8, 13, ["a", "b"], {"a": 8, "b": 6})
        outs = {}
        for n, p in procs.items():
            p.send_signal(signal.SIGTERM)
            outs[n] = p.communicate(timeout=30)[0].decode(errors="replace")
        assert "resumed" in outs["b"], outs["b"][-2000:]
        assert _stored(url["b"])[:6] == before_b  # nothing b committed before the kill changed

        out = tmp_path / "swarm.jsonl"
        subprocess.run([sys.executable, "-m", "lif", "gcs", "export", "--db", base, "--shards", str(layout_path),
                        "--format", "jsonl", "--out", str(out)], check=True, env=env, timeout=120,
                       capture_output=True)
        recs = [json.loads(line) for line in out.read_text().splitlines()]
        if os.environ.get("LIF_SHARDS_PLOT"):  # the README's picture (README, "Sharded stations")
            subprocess.run([sys.executable, "-m", "lif", "gcs", "plot", "--jsonl", str(out), "--shards",
                            str(layout_path), "--out", os.environ["LIF_SHARDS_PLOT"]], check=True, env=env,
                           timeout=120)
    finally:
        swarm.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(10)

    ids_of_car: dict[int, set[int]] = {c: set() for c in range(len(CARS))}
    shards_of_car: dict[int, set[str]] = {c: set() for c in range(len(CARS))}
    for k in range(13):
        at = [r for r in recs if r["t_us"] == T0 + k * STEP_US]
        truth = car_xy(k)
        owners = [layout.owner(x, y) for x, y in truth]
        expect = [c for c in range(len(CARS)) if k not in (6, 7) or owners[c] == "a"]  # b was down at 6, 7
        assert len({r["track_id"] for r in at}) == len(at), f"instant {k}: a track id twice: {at}"
        got = []
        for r in at:
            d = np.hypot(truth[:, 0] - r["x_m"], truth[:, 1] - r["y_m"])
            c = int(np.argmin(d))
            assert d[c] < 1.0 and r["shard"] == owners[c], r
            got.append(c)
            ids_of_car[c].add(r["track_id"])
            shards_of_car[c].add(r["shard"])
        assert sorted(got) == expect, f"instant {k}: cars {sorted(got)} reported, {expect} expected (each once)"
    assert shards_of_car[0] == shards_of_car[1] == {"a", "b"}  # the two cars did cross
    assert all(len(ids) == 1 for ids in ids_of_car.values()), ids_of_car  # one identity each, border and kill
    assert len(set().union(*ids_of_car.values())) == len(CARS)


def _car_ids(stores: list, cars: Callable[[int], np.ndarray], n_instants: int) -> dict[int, set[int]]:
    """{car (its index in ``cars(k)``): the track ids the shards' stores gave it}, checking that every instant
    holds each car once."""
    ids: dict[int, set[int]] = {}
    objects = [(f.t_us, o) for st in stores for f in st.frames() for o in st.objects_of(f.id)]
    for k in range(n_instants):
        truth, got = cars(k), []
        for o in (o for t, o in objects if t == T0 + k * STEP_US):
            d = np.hypot(truth[:, 0] - o.x, truth[:, 1] - o.y)
            assert d.min() < 1.0, (k, o)
            got.append(int(np.argmin(d)))
            ids.setdefault(got[-1], set()).add(o.track_id)
        assert sorted(got) == list(range(len(truth))), f"instant {k}: cars {sorted(got)} stored"
    return ids


def _two_more_cars(k: int) -> np.ndarray:
    """:data:`CARS`, and from instant 4 on two parked cars more: one in b's core, one in a's core within b's band
    (b follows it under a's id)."""
    return np.vstack([car_xy(k), [(40.0, -30.0), (-10.0, -30.0)]]) if k >= 4 else car_xy(k)


def test_a_shard_restarted_long_after_its_snapshot_replays_its_instants_with_the_ids_it_committed(tmp_path,
                                                                                                  pg_server):
    """Shard b snapshots its tracker every 3 instants and stops as kill -9 leaves it after instant 5: its newest
    snapshot is of instant 2; after it, the cars crossed the border (b adopting a's ids) and two cars appeared (b
    drew an id for each from the swarm's sequence, then took a's for the one in a's core). Started again, b
    replays instants 3..5 to the tracker it had -- the same tracks with the same swarm-wide ids, the same owned
    tracks -- without drawing an id from the sequence, and goes on with one id per car."""
    tag = f"r{uuid.uuid4().hex[:10]}"
    _, layout = _layout_copy(tmp_path, tag)
    base = pg_server.url().split("&schema=")[0]
    url = {s.name: shard_url(base, s.pg_schema, layout.global_schema) for s in layout.shards}
    swarm = Swarm(KEY, [], _two_more_cars)

    def station(name: str) -> GroundStation:
        return GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), open_store(url[name]),
                             clock_us=lambda: T0 + 10**9, snapshot_every=3,
                             shard=ShardRole(layout, name, lambda spec: url[spec.name]))

    def feed(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            data = [(d, ("127.0.0.1", 5000)) for d in swarm.datagrams(k)]
            for st in stations.values():  # a commits each instant first, then b
                st.receive_batch(data)
                st.close_due(force=True)

    def drawn() -> int:
        return int(stations["a"].store._query(f"SELECT last_value FROM {layout.global_schema}.track_ids")[0][0])

    stations = {n: station(n) for n in ("a", "b")}
    try:
        feed(0, 6)
        b = stations["b"]
        assert b.shard.counters["handover_adopted"] >= 1  # b took a's id for a car crossing into its core
        tracks, last_t, owned = b.aggregator.tracker.state()["tracks"], b.last_t_us, dict(b.shard._owned)
        b.store.close()  # what kill -9 leaves: the committed instants, the snapshot of instant 2
        b.shard.close()
        before = drawn()
        stations["b"] = b = station("b")
        assert b.store.last_snapshot()[0] == 3 and b.counters["replayed_frames"] == 3
        assert b.aggregator.tracker.state()["tracks"] == tracks and b.last_t_us == last_t
        assert b.shard._owned == owned
        assert drawn() == before  # the replay took its ids from the store, none from the sequence
        feed(6, 13)
        ids = _car_ids([s.store for s in stations.values()], _two_more_cars, 13)
        assert all(len(v) == 1 for v in ids.values()), ids  # one identity per car: border, snapshot and restart
        assert len(set().union(*ids.values())) == len(CARS) + 2
    finally:
        swarm.close()
        for st in stations.values():
            st.store.close()
            st.shard.close()


@pytest.mark.parametrize("first", ["a", "b"])
def test_a_neighbour_whose_store_appears_after_a_failed_look_still_names_the_car_that_crosses(tmp_path, pg_server,
                                                                                              monkeypatch, first):
    """What two `lif gcs run` shards do when b binds its port before its store exists (it creates its schema after,
    then replays): shard a aggregates the first instant while b's schema is not there yet, so its first look at
    b's store fails. b comes up and commits every instant from then on, and the cars cross at instants 4..5 --
    sooner than a's next timed look (REOPEN_PERIOD_S, made longer here so that the crossing falls inside it
    whatever this machine's speed). a must still see b's rows when they matter: the car b owns keeps b's id when
    it crosses into a's core (before, a took it for a new car, stored it under its own id, and b adopted that)."""
    import gcs.shards

    monkeypatch.setattr(gcs.shards, "REOPEN_PERIOD_S", 3600.0)
    tag = f"o{uuid.uuid4().hex[:10]}"
    _, layout = _layout_copy(tmp_path, tag)
    base = pg_server.url().split("&schema=")[0]
    url = {s.name: shard_url(base, s.pg_schema, layout.global_schema) for s in layout.shards}
    swarm = Swarm(KEY, [])

    def station(name: str) -> GroundStation:
        return GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), open_store(url[name]),
                             clock_us=lambda: T0 + 10**9,
                             shard=ShardRole(layout, name, lambda spec: url[spec.name]))

    def feed(st: GroundStation, k: int) -> None:
        st.receive_batch([(d, ("127.0.0.1", 5000)) for d in swarm.datagrams(k)])
        st.close_due(force=True)

    stations = {"a": station("a")}
    try:
        feed(stations["a"], 0)  # b's schema does not exist yet: a's look at b's store fails
        assert stations["a"].shard._stores == {}
        stations["b"] = station("b")
        feed(stations["b"], 0)
        for k in range(1, 13):
            for n in (first, "b" if first == "a" else "a"):
                feed(stations[n], k)
        ids = _car_ids([s.store for s in stations.values()], car_xy, 13)
        assert all(len(v) == 1 for v in ids.values()), ids  # one identity per car across the border
        assert len(set().union(*ids.values())) == len(CARS)
    finally:
        swarm.close()
        for st in stations.values():
            st.store.close()
            st.shard.close()
