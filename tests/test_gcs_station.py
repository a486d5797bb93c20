"""The ground station: signed fused boxes from several UAVs in, merged tracks in its store; intruders and kill -9
(on both stores: SQLite and a throw-away PostgreSQL server)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from gcs.station import GroundStation, ResumeError, due_gc_generation
from gcs.store import GcsStore
from gcs.stores import open_store
from lifcore.mavlink import codec
from lifcore.mavlink.bindings import new_mavlink
from lifcore.mavlink.secure_link import SecureLink, generate_key_file, load_key
from lifcore.mavlink.transport import CaptureTransport, UdpTransport
from tests.net_helpers import free_udp_port

KEY = bytes(range(32))
T0 = 1_800_000_000_000_000


def _uav_links(n: int, port: int, key: bytes = KEY) -> list[SecureLink]:
    return [SecureLink(UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port)), key, u, u + 1, 191) for u in range(n)]


def _send_frame(link: SecureLink, t_us: int, seq: int, cars_xy: list[tuple[float, float]], origin=(0.0, 0.0)):
    b = np.array([[x, y, 0.8, 4.5, 1.9, 1.6, 0.0] for x, y in cars_xy]).reshape(-1, 7)  # world frame
    for m in codec.encode_fused_boxes(b, np.full(len(b), 0.8), origin, t_us, seq):
        link.send(m)


def _station(port: int, db) -> GroundStation:
    link = SecureLink(UdpTransport(("127.0.0.1", port), None), KEY, 250, 255, 190)
    return GroundStation(link, GcsStore(db), frame_wait_ms=300)


def _serve(station: GroundStation, seconds: float) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:  # bounded
        station.step(0.02)


def test_three_uavs_merge_into_tracks_and_intruders_store_nothing(tmp_path):
    port = free_udp_port()
    station = _station(port, tmp_path / "gcs.sqlite")
    uavs = _uav_links(3, port)
    forged = SecureLink(UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port)), os.urandom(32), 9, 77, 191)
    try:
        for k in range(4):
            t = T0 + k * 500_000
            car_a, car_b = (10.0 + 5.0 * k, 0.0), (-30.0, 20.0)  # car A drives east at 10 m/s
            for u, link in enumerate(uavs):  # every UAV sees A (within 0.3 m), only UAV 3 sees B
                _send_frame(link, t + u * 1000, k, [(car_a[0] + 0.1 * u, car_a[1])] + ([car_b] if u == 2 else []),
                            origin=(5.0 * u, 0.0))
            _send_frame(forged, t, k, [(0.0, 0.0)])  # wrong key
            box = codec.encode_fused_boxes(np.zeros((1, 7)) + [0, 0, 0.8, 4.5, 1.9, 1.6, 0], [0.9], (0, 0), t, k)[0]
            station.link.transport.sock.sendto(bytes(box.pack(new_mavlink(77, 191))), ("127.0.0.1", port))  # unsigned
            _serve(station, 0.4)
        _serve(station, 0.5)
        station.close_due(force=True)
        store = station.store
        frames = store.frames()
        assert len(frames) == 4
        for f in frames:
            objs = store.objects_of(f.id)
            assert len(objs) == 2
            a = min(objs, key=lambda o: abs(o.y))
            assert tuple(a.seen_by) == (1, 2, 3)
        ids = {o.track_id for f in frames for o in store.objects_of(f.id)}
        assert len(ids) == 2  # the same two tracks through all four instants
        last_a = min(store.objects_of(frames[-1].id), key=lambda o: abs(o.y))
        assert abs(last_a.vx - 10.0) < 1.0
        c = station.link.counters()
        assert c["bad_signature"] >= 4 and c["unsigned"] >= 4
        assert store.count_messages_from(77) == 0 and store.count_messages_from(1) == 4
    finally:
        for link in [*uavs, forged, station.link]:
            link.close()
        station.store.close()


def _signed_parts(sysid: int, boxes: np.ndarray, t_us: int, seq: int, order: list[int], copies: int) -> list[bytes]:
    """The LIF_FUSED_BOXES parts ``order`` of one frame, each as ``copies`` signed datagrams, signed in that order
    (a signed link refuses older timestamps than it has seen, so parts arrive in the order they were signed)."""
    sink = CaptureTransport()
    link = SecureLink(sink, KEY, 0, sysid, 191)
    msgs = codec.encode_fused_boxes(boxes, np.full(len(boxes), 0.8), (0.0, 0.0), t_us, seq)
    for k in order:
        for _ in range(copies):
            link.send(msgs[k])  # a retransmission is signed anew
    return sink.sent


def test_parts_in_any_order_duplicated_or_lost_give_the_frame_of_what_arrived():
    k = np.arange(50)
    boxes = np.column_stack([(k % 10) * 10.0 - 45.0, (k // 10) * 10.0 - 20.0,
                             np.tile([0.8, 4.5, 1.9, 1.6, 0.0], (50, 1))])  # 50 cars 10 m apart: 3 parts (23, 23, 4)

    def run(order: list[int], copies: int) -> tuple[GroundStation, list]:
        station = GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), clock_us=lambda: T0 + 50_000)
        for datagram in _signed_parts(3, boxes, T0, 7, order, copies):
            station.receive(datagram)
        return station, station.close_due(force=True)

    ref, (agg,) = run([0, 1, 2], 1)
    assert ref.counters["fused_parts"] == 3 and ref.counters["incomplete_frames"] == 0 and len(agg.objects) == 50
    shuffled, (agg2,) = run([2, 0, 1], 2)  # out of order, every part twice
    assert shuffled.counters["fused_parts"] == 3 and shuffled.counters["duplicate_parts"] == 3
    assert sorted(o.box_world.tolist() for o in agg2.objects) == sorted(o.box_world.tolist() for o in agg.objects)
    lost, (agg3,) = run([2, 0], 1)  # part 1 never arrived: its 23 cars are missing, the others are there
    assert lost.counters["incomplete_frames"] == 1 and len(agg3.objects) == 50 - 23
    assert lost.uavs[3].frames == 1 and agg3.uavs == (3,)


def test_a_late_frame_is_late_not_lost_in_the_live_panel():
    """The live page showed 12.5 % loss for a UAV whose radio lost nothing: 1 of its 8 frames came after its
    instant had closed (5 nodes on 2 cores). Late frames are counted as ``late``; ``loss_pct`` is the radio's."""
    sink = CaptureTransport()
    uav = SecureLink(sink, KEY, 0, 2, 191)  # one link, so the datagrams are signed in the order they arrive
    station = GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), clock_us=lambda: T0 + 5_000_000)
    box = np.array([[10.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    for seq in (0, 2, 1, 3):  # frame 1 comes after frame 2's instant has closed
        for m in codec.encode_fused_boxes(box, [0.8], (0.0, 0.0), T0 + seq * 1_000_000, seq):
            uav.send(m)
        station.receive(sink.sent[-1])
        station.close_due(force=True)
    assert station.counters["late"] == 1
    assert station.uavs[2].panel(T0 + 5_000_000)["loss_pct"] == 0.0


def test_a_uavs_next_frame_is_the_next_instant_even_before_this_one_closed():
    """At 10 Hz a UAV's consecutive frames are 100 ms apart, the match tolerance. A station that fell behind took
    the next instant's frames into the slot still open: two frames of each UAV in one instant, twice the boxes
    (duplicates merged into clusters of 4), and it fell further behind (200 UAVs, live SQLite bench)."""
    sinks = {u: CaptureTransport() for u in (1, 2)}
    links = {u: SecureLink(sinks[u], KEY, 0, u, 191) for u in (1, 2)}
    station = GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), clock_us=lambda: T0 + 5_000_000)
    for k in range(2):  # both instants arrive before either closes
        for u, link in links.items():
            box = np.array([[10.0 + k, 5.0 * u, 0.8, 4.5, 1.9, 1.6, 0.0]])
            for m in codec.encode_fused_boxes(box, [0.8], (0.0, 0.0), T0 + k * 100_000 + u * 1_000, k):
                link.send(m)
            station.receive(sinks[u].sent[-1])
    aggs = station.close_due(force=True)
    assert [a.t_us for a in aggs] == [T0 + 1_000, T0 + 101_000]  # two instants, from each slot's first frame
    for a in aggs:
        assert a.uavs == (1, 2) and a.n_input_boxes == 2 and len(a.objects) == 2
        assert all(len(o.seen_by) == 1 for o in a.objects)


def _wait_bound(port: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Until the station holds its UDP port (a bind without SO_REUSEADDR fails): from then on datagrams queue in its
    socket while it opens its store, so a fixed start-up sleep is not needed (and is too short on a loaded box)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:  # bounded
        assert proc.poll() is None, proc.communicate(timeout=10)[0][-3000:]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                return
        time.sleep(0.05)
    raise AssertionError("lif gcs run did not bind its port in time")


def test_kill_9_loses_nothing_committed_and_the_station_resumes(tmp_path, store_db):
    """`lif gcs run` killed with SIGKILL mid-stream: committed frames stay; a restart continues the tracks."""
    key_file = tmp_path / "swarm.key"
    generate_key_file(key_file)
    db = store_db
    port = free_udp_port()
    cmd = [sys.executable, "-m", "lif", "gcs", "run", "--listen", f"udpin:127.0.0.1:{port}", "--key", str(key_file),
           "--db", str(db), "--http-port", "0", "--duration", "60", "--frame-wait-ms", "200"]

    def stream(k0: int, k1: int) -> None:
        uavs = _uav_links(2, port, load_key(key_file))
        for k in range(k0, k1):
            for link in uavs:
                _send_frame(link, T0 + k * 500_000, k, [(10.0 + 5.0 * k, 0.0)])
            time.sleep(0.3)
        for link in uavs:
            link.close()

    def stored() -> int:
        try:
            with open_store(db, create=False) as s:
                return s.counts()["frames"]
        except Exception:
            return 0

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        _wait_bound(port, proc)
        stream(0, 6)
        t_end = time.monotonic() + 30
        while stored() < 4 and time.monotonic() < t_end:  # bounded
            time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        with open_store(db, create=False) as s:
            before = [(f.id, f.t_us, [(o.track_id, o.x) for o in s.objects_of(f.id)]) for f in s.frames()]
        assert len(before) >= 4
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        _wait_bound(port, proc)
        stream(6, 9)
        t_end = time.monotonic() + 30
        while stored() < len(before) + 3 and time.monotonic() < t_end:  # bounded
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=15)
        assert b"resumed" in out
        with open_store(db, create=False) as s:
            frames = s.frames()
            after = [(f.id, f.t_us, [(o.track_id, o.x) for o in s.objects_of(f.id)]) for f in frames]
            assert after[: len(before)] == before  # nothing committed before the kill changed
            new = [o.track_id for f in frames[len(before):] for o in s.objects_of(f.id)]
        assert len(after) >= len(before) + 3
        assert set(new) == {before[-1][2][0][0]}  # the car keeps its track id across the restart
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


# --- resume = the last tracker snapshot + the instants after it, replayed ------------------------------------------

def _instants(n_instants: int, n_uavs: int = 3) -> list[list[bytes]]:
    """Signed datagrams of each instant: cars that drive, appear and leave (tracks born, coasting and ended),
    seen by overlapping UAVs with their own noise."""
    from lif.bench_gcs import swarm_views

    cap = CaptureTransport()
    links = [SecureLink(cap, KEY, u + 1, u + 1, 191) for u in range(n_uavs)]
    rng = np.random.default_rng(5)
    out = []
    for k in range(n_instants):
        cap.sent.clear()
        for u, link in enumerate(links):
            # 10 cars, then 4 for three instants: six tracks end (missed > max_misses) and come back as new ones
            (origin, views), = swarm_views(1, boxes=10 if (k // 3) % 2 == 0 else 4, seed=u)
            boxes, scores = views[k % len(views)]
            boxes = boxes.copy()
            boxes[:, 0] += 2.0 * k + rng.normal(0, 0.1, len(boxes))  # driving east at 20 m/s
            for m in codec.encode_fused_boxes(boxes, scores, (origin[0] + 2.0 * k, origin[1]), T0 + k * 100_000, k):
                link.send(m)
        out.append(list(cap.sent))
    return out


def _feed(station: GroundStation, instants: list[list[bytes]]) -> list[dict]:
    states = []
    for datagrams in instants:
        station.receive_batch([(d, ("127.0.0.1", 5000)) for d in datagrams])
        station.close_due(force=True)
        states.append(station.aggregator.tracker.state())
    return states


def _gcs(db, snapshot_every: int) -> GroundStation:
    return GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), open_store(db),
                         clock_us=lambda: T0 + 10**9, snapshot_every=snapshot_every)


def test_a_station_stopped_anywhere_resumes_to_the_tracker_of_one_that_never_stopped(tmp_path, store_db):
    """Killed after any instant (before or after a snapshot was written, or with one still waiting), a restarted
    station has the same tracker -- state, track ids, id counter -- as one that ran through, and goes on to commit
    the same objects."""
    instants = _instants(14)
    reference = _gcs(tmp_path / "reference.sqlite", 4)
    expect = _feed(reference, instants)
    ref_store = reference.store
    ref_objects = [[(o.track_id, o.x, o.y) for o in ref_store.objects_of(f.id)] for f in ref_store.frames()]
    assert len({o[0] for f in ref_objects for o in f}) > 15  # tracks were born and ended on the way
    db = store_db
    station = _gcs(db, 4)
    done = 0
    for stop_after, flush in ((2, False), (5, True), (8, False), (9, False), (12, True)):
        _feed(station, instants[done:stop_after])
        if flush:  # the waiting snapshot written (as when nothing was arriving); otherwise lost with the process
            station.save_snapshot()
        station.store.close()  # what kill -9 leaves: the committed instants only
        station = _gcs(db, 4)
        assert station.counters["resumed"] == 1 and station.last_t_us == T0 + (stop_after - 1) * 100_000
        assert station.aggregator.tracker.state() == expect[stop_after - 1], f"stopped after {stop_after}"
        done = stop_after
    _feed(station, instants[done:])
    assert station.aggregator.tracker.state() == expect[-1]
    got = [[(o.track_id, o.x, o.y) for o in station.store.objects_of(f.id)] for f in station.store.frames()]
    assert got == ref_objects
    assert 0 < station.store.last_snapshot()[0] and station.counters["replayed_frames"] <= 4
    station.store.close()
    ref_store.close()


def test_resume_refuses_a_store_its_replay_does_not_reproduce(tmp_path):
    db = tmp_path / "gcs.sqlite"
    station = _gcs(db, 100)
    _feed(station, _instants(3))
    station.store.close()
    with GcsStore(db) as s:  # as if another aggregator had written it: a track id that replay cannot give
        blob = s._conn.execute("SELECT track_id FROM object_blocks WHERE frame_id = 2").fetchone()[0]
        moved = (np.frombuffer(blob, dtype="<i8") + 1000).astype("<i8").tobytes()
        s._conn.execute("UPDATE object_blocks SET track_id = ? WHERE frame_id = 2", (moved,))
    with pytest.raises(ResumeError, match="replaying frame 2"):
        _gcs(db, 100)


# --- idle upkeep: the WAL checkpoint and the garbage collector wait for a moment no instant waits ------------------

def test_due_gc_generation_follows_cpythons_counts():
    th = (700, 10, 10)
    assert due_gc_generation((699, 9, 9), th) is None  # generation 0 not full yet
    assert due_gc_generation((700, 0, 0), th) == 0
    assert due_gc_generation((900, 9, 3), th) == 0  # this collection makes generation 1's count 10: not past
    assert due_gc_generation((900, 10, 3), th) == 1
    assert due_gc_generation((900, 10, 10), th) == 2
    assert due_gc_generation((10**6, 10, 10), (0, 10, 10)) is None  # collection switched off


def test_idle_upkeep_checkpoints_between_instants_and_collects_cycles(tmp_path):
    """With ``idle_upkeep`` no commit runs SQLite's automatic checkpoint: the log grows while instants follow one
    another and is moved into the database when nothing waits (the next commits reuse it from its start); the
    process's automatic collector is off and the station collects cycles itself; a station that is never idle
    still checkpoints every UPKEEP_MAX_DEFERRED_INSTANTS instants."""
    import gc
    import weakref

    from gcs.station import UPKEEP_MAX_DEFERRED_INSTANTS

    db = tmp_path / "gcs.sqlite"
    wal = tmp_path / "gcs.sqlite-wal"
    instants = _instants(2 * UPKEEP_MAX_DEFERRED_INSTANTS + 6)
    station = GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), open_store(db),
                            clock_us=lambda: T0 + 10**9, idle_upkeep=True)
    checkpoints = []
    checkpoint = station.store.checkpoint
    station.store.checkpoint = lambda: (checkpoints.append(station.counters["frames"]), checkpoint())[1]
    try:
        assert not gc.isenabled()
        sizes = []
        for k in range(3):  # one instant after another, never idle: the log grows with each commit
            _feed(station, instants[k : k + 1])
            sizes.append(wal.stat().st_size)
        assert sizes[0] < sizes[1] < sizes[2] and checkpoints == []
        for k in range(3, 6):  # idle after each: checkpointed, and the next commit writes the log from its start
            station.step(0.0)
            _feed(station, instants[k : k + 1])
        assert checkpoints == [3, 4, 5] and wal.stat().st_size <= sizes[2]

        class Cycle:
            pass

        a, b = Cycle(), Cycle()
        a.other, b.other = b, a
        gone = weakref.ref(a)
        del a, b
        junk = []
        while gc.get_count()[0] < gc.get_threshold()[0]:  # generation 0 due (while these live); bounded by it
            junk.append([])
        assert gone() is not None  # the automatic collector is off
        station.step(0.0)
        assert gone() is None  # collected by the station's upkeep
        del junk

        checkpoints.clear()
        _feed(station, instants[6:])  # never idle again: upkeep after every UPKEEP_MAX_DEFERRED_INSTANTS commits
        assert checkpoints == [6 + UPKEEP_MAX_DEFERRED_INSTANTS, 6 + 2 * UPKEEP_MAX_DEFERRED_INSTANTS]
        assert station.counters["frames"] == len(instants) and not station.counters["checkpoint_errors"]
    finally:
        station.store.close()
        gc.enable()


def test_a_failed_idle_checkpoint_is_counted_and_loses_no_instant(tmp_path):
    from gcs.store import StoreError

    instants = _instants(3)
    station = GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), open_store(tmp_path / "g.sqlite"),
                            clock_us=lambda: T0 + 10**9, idle_upkeep=True)

    def fail() -> None:
        raise StoreError("disk full")

    station.store.checkpoint = fail
    try:
        for k in range(3):
            _feed(station, instants[k : k + 1])
            station.step(0.0)
        assert station.counters["checkpoint_errors"] == 3 and "disk full" in station.last_error
        assert len(station.store.frames()) == 3
    finally:
        station.store.close()
        import gc

        gc.enable()
