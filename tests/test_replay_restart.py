"""Replays across a restart (issue 14): the receiver's signing marks per (link_id, sysid, compid) stream outlive
the process -- in the ground station's store and in the edge node's state file -- so genuine frames captured
before a restart and sent again afterwards are rejected as ``replay``, not taken as a new stream.

The live tests start ``lif gcs run`` / ``lif edge run`` on loopback, capture genuine signed datagrams, restart
the process on the same database / state file and send the captured bytes again.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from edge.checks import StartupError, check_paths
from edge.config import load_config
from gcs.station import GroundStation
from gcs.store import SCHEMA_VERSION, GcsStore, MessageRow, StoreError
from lifcore.clock import now_us
from lifcore.errors import LifError
from lifcore.mavlink import codec, secure_link
from lifcore.mavlink.secure_link import (
    REJECT_REASONS,
    FrameVerifier,
    SecureLink,
    StateFileError,
    TimestampStore,
    generate_key_file,
    load_key,
)
from lifcore.mavlink.transport import CaptureTransport, UdpTransport
from tests.net_helpers import free_udp_port

KEY = bytes(range(32))
T0 = 1_800_000_000_000_000
REPO = Path(__file__).resolve().parents[1]


def _status_msg(uptime_ms: int = 1000):
    return codec.encode_node_status(codec.NodeStatus(uptime_ms=uptime_ms, frames_done=1))


def _boxes(t_us: int, seq: int, fused: bool = True, x: float = 10.0) -> list:
    b = np.array([[x, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    enc = codec.encode_fused_boxes if fused else codec.encode_boxes_3d
    return enc(b, [0.8], (0.0, 0.0), t_us, seq)


def _captured(link_id: int, sysid: int, msgs: list, clock=time.time, key: bytes = KEY) -> list[bytes]:
    """The signed datagrams of ``msgs`` as a genuine sender (component 191) sends them, one per message."""
    sink = CaptureTransport()
    link = SecureLink(sink, key, link_id, sysid, 191, clock=clock)
    for m in msgs:
        link.send(m)
    return list(sink.sent)


# --- the state file (edge) --------------------------------------------------------------------------------------


def test_state_file_round_trip_keeps_the_larger_mark_per_stream(tmp_path):
    path = tmp_path / "edge.signing"
    store = TimestampStore(path, reserve_units=1000)
    assert store.load() == 0 and store.load_streams() == {} and not path.exists()
    store.reserve_through(5000)
    store.save_streams({(0, 2, 191): 700, (1, 3, 191): 900})
    store.save_streams({(0, 2, 191): 650})  # an older mark never lowers the stored one
    again = TimestampStore(path)
    assert again.reserved == 6000 and again.load() == 6000
    assert again.streams == {(0, 2, 191): 700, (1, 3, 191): 900}
    # a second store on the same file (the node's radio and GCS links): writes merge, the larger value wins
    other = TimestampStore(path, reserve_units=10)
    other.save_streams({(0, 2, 191): 800, (5, 6, 1): 1})
    other.reserve_through(100)  # would reserve 110: the file keeps 6000
    store.save_streams({(1, 3, 191): 950})
    assert TimestampStore(path).load() == 6000
    assert TimestampStore(path).load_streams() == {(0, 2, 191): 800, (1, 3, 191): 950, (5, 6, 1): 1}
    data = json.loads(path.read_text())
    assert data["version"] == 1 and data["send_timestamp"] == 6000
    assert oct(path.stat().st_mode & 0o777) == "0o600"


def test_state_file_of_the_older_format_reads_as_the_sending_timestamp(tmp_path):
    path = tmp_path / "old.signing"
    path.write_text("123456\n")
    store = TimestampStore(path)
    assert store.reserved == 123456 and store.streams == {}
    store.save_streams({(0, 1, 1): 5})
    assert json.loads(path.read_text()) == {"version": 1, "send_timestamp": 123456, "streams": [[0, 1, 1, 5]]}


@pytest.mark.parametrize("text", [
    "", "x1", "[1, 2]", "1.5", "-3", "true", '{"version": 2}',
    '{"version": 1, "send_timestamp": "7"}',
    '{"version": 1, "send_timestamp": 7, "streams": {"0": 1}}',
    '{"version": 1, "send_timestamp": 7, "streams": [[0, 1, 1]]}',
    '{"version": 1, "send_timestamp": 7, "streams": [[0, 256, 1, 5]]}',
    '{"version": 1, "send_timestamp": 7, "streams": [[0, 1, 1, -5]]}',
])
def test_a_corrupt_state_file_is_a_clear_error_naming_it(tmp_path, text):
    path = tmp_path / "edge-7.signing"
    path.write_text(text)
    with pytest.raises(StateFileError, match=r"signing state file .*edge-7\.signing is corrupt") as exc:
        TimestampStore(path)
    assert isinstance(exc.value, LifError) and "delete it" in exc.value.fix
    # lif edge run's startup check reports it before anything starts
    with pytest.raises(StartupError) as start:
        check_paths(load_config(None, {"radio.state_file": str(path)}))
    assert start.value.what == "signing state" and "edge-7.signing" in start.value.detail


def test_a_link_with_a_state_file_rejects_replays_after_a_restart(tmp_path):
    state = tmp_path / "rx.signing"
    old = _captured(3, 2, [_status_msg(k) for k in range(3)])

    def receiver() -> SecureLink:
        return SecureLink(CaptureTransport(), KEY, 0, 1, 191, timestamp_store=TimestampStore(state))

    rx = receiver()
    assert [len(rx.accept_frames(d)) for d in old] == [1, 1, 1]
    rx.close()  # writes the marks
    assert TimestampStore(state).load_streams() == {(3, 2, 191): int.from_bytes(old[-1][-12:-6], "little")}
    rx = receiver()
    assert [len(rx.accept_frames(d)) for d in old] == [0, 0, 0]
    assert rx.counters()["replay"] == 3 and rx.counters()["accepted"] == 0
    new = _captured(3, 2, [_status_msg()], clock=lambda: time.time() + 1)
    assert len(rx.accept_frames(new[0])) == 1  # the genuine sender goes on
    rx.close()


def test_marks_are_saved_once_a_period_not_per_frame(tmp_path, monkeypatch):
    monkeypatch.setattr(secure_link, "STREAMS_SAVE_PERIOD_S", 60.0)  # however slow this machine is today
    writes: list[dict] = []
    store = TimestampStore(tmp_path / "rx.signing")
    monkeypatch.setattr(store, "save_streams", lambda marks: writes.append(dict(marks)))
    rx = SecureLink(CaptureTransport(), KEY, 0, 1, 191, timestamp_store=store)
    frames = _captured(3, 2, [_status_msg(k) for k in range(50)])
    for d in frames:
        rx.accept_frames(d)
    assert len(writes) == 1  # the first datagram's, then none within STREAMS_SAVE_PERIOD_S
    rx.close()
    assert len(writes) == 2 and writes[-1] == {(3, 2, 191): int.from_bytes(frames[-1][-12:-6], "little")}


def test_a_failing_state_write_is_counted_and_retried_not_raised(tmp_path, monkeypatch):
    store = TimestampStore(tmp_path / "rx.signing")
    real = store.save_streams

    def full_disk(marks):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(store, "save_streams", full_disk)
    rx = SecureLink(CaptureTransport(), KEY, 0, 1, 191, timestamp_store=store)
    frames = _captured(3, 2, [_status_msg()])
    assert len(rx.accept_frames(frames[0])) == 1  # accepted; the write failed
    assert rx.counters()["state_save_errors"] == 1 and rx.verifier.has_unsaved
    monkeypatch.setattr(store, "save_streams", real)
    rx.close()  # the retry at shutdown writes it
    assert TimestampStore(tmp_path / "rx.signing").load_streams() == {(3, 2, 191): int.from_bytes(frames[0][-12:-6],
                                                                                                    "little")}


def test_restored_streams_get_no_new_stream_window():
    """A verifier that restored a stream's mark rejects every frame at or before it, even a second old."""
    frames = _captured(4, 9, [_status_msg(k) for k in range(2)])
    ts = [int.from_bytes(f[-12:-6], "little") for f in frames]
    fresh = FrameVerifier(KEY, codec_dialect(), lambda: ts[-1])
    assert fresh.verify(frames[0]) is None  # without marks: a new stream, inside the 60 s window
    v = FrameVerifier(KEY, codec_dialect(), lambda: ts[-1])
    v.restore_streams({(4, 9, 191): ts[0]})
    assert v.verify(frames[0]) == "replay" and v.verify(frames[1]) is None and v.verify(frames[1]) == "replay"
    assert v.unsaved_streams() == {(4, 9, 191): ts[1]}
    v.mark_saved({(4, 9, 191): ts[0]})  # an older value saved: still unsaved
    assert v.has_unsaved
    v.mark_saved({(4, 9, 191): ts[1]})
    assert not v.has_unsaved and v.unsaved_streams() == {}


def codec_dialect():
    from lifcore.mavlink.bindings import mavlink_module

    return mavlink_module()


# --- the store (ground station) ---------------------------------------------------------------------------------


def _msg(t: int = T0) -> MessageRow:
    return MessageRow(t, 1, "fused_boxes", b"\xfd\x01raw", t, 1, 0, 1, 1)


def test_store_signing_streams_round_trip_and_per_stream_max(tmp_path):
    db = tmp_path / "gcs.sqlite"
    with GcsStore(db) as s:
        assert s.schema_version == SCHEMA_VERSION >= 3 and s.signing_streams() == {}
        s.commit_frame([_msg()], T0, [], [1], {}, streams={(0, 1, 191): 500, (1, 2, 191): 600})
        s.commit_frame([_msg(T0 + 1)], T0 + 1, [], [1], {}, streams={(0, 1, 191): 400})  # older: kept at 500
        s.save_signing_streams({(1, 2, 191): 650, (250, 255, 190): 1})
    with GcsStore(db) as s:
        assert s.signing_streams() == {(0, 1, 191): 500, (1, 2, 191): 650, (250, 255, 190): 1}
        for bad in ({(0, 1): 5}, {(0, 1, 256): 5}, {(0, 1, 1): -1}, {(0, 1, 1): 1 << 48}, {(0, 1, 1): "5"}):
            with pytest.raises(StoreError, match="signing stream"):
                s.commit_frame([_msg(T0 + 2)], T0 + 2, [], [1], {}, streams=bad)
        assert s.counts()["frames"] == 2  # a bad mark stores nothing of its frame


@pytest.mark.parametrize("failing", ["messages", "signing_streams"])
def test_marks_and_the_frame_they_admitted_commit_together(tmp_path, failing):
    """A write that fails half-way (here a trigger) leaves neither the frame nor its marks."""
    with GcsStore(tmp_path / "gcs.sqlite") as s:
        assert s._conn is not None
        s._conn.execute(f"CREATE TEMP TRIGGER fail BEFORE INSERT ON {failing} BEGIN SELECT RAISE(ABORT, 'disk full');"
                        " END")
        with pytest.raises(StoreError, match="disk full"):
            s.commit_frame([_msg()], T0, [], [1], {}, streams={(0, 1, 191): 500})
        assert s.signing_streams() == {} and s.counts()["frames"] == 0


def test_migration_to_v3_keeps_a_v2_file(tmp_path):
    import gcs.store as gstore

    db = tmp_path / "v2.sqlite"
    conn = sqlite3.connect(db)
    for k, script in enumerate(gstore.MIGRATIONS[:2], start=1):
        conn.executescript(script)
        conn.execute("INSERT INTO schema_version VALUES (?, 0)", (k,))
    conn.execute("INSERT INTO frames (t_us, n_objects, uavs, tracker_state) VALUES (?, 0, '[]', '{}')", (T0,))
    conn.commit()
    conn.close()
    with GcsStore(db) as s:
        assert s.schema_version == gstore.SCHEMA_VERSION and s.counts()["frames"] == 1 and s.signing_streams() == {}


def test_a_station_on_the_same_store_rejects_what_the_last_one_stored(tmp_path):
    """In-process: the marks stored with a frame are restored by the next station on that store."""
    db = tmp_path / "gcs.sqlite"
    old = _captured(0, 1, [_status_msg(), *_boxes(T0, 0)])

    def station() -> GroundStation:
        return GroundStation(SecureLink(CaptureTransport(), KEY, 250, 255, 190), GcsStore(db),
                             clock_us=lambda: T0 + 50_000)

    st = station()
    for d in old:
        st.receive(d)
    st.close_due(force=True)
    assert st.store.counts() == {"frames": 1, "objects": 1, "messages": 1, "uav_status": 1}
    st.store.close()
    st = station()
    for d in old:
        st.receive(d)
    st.close_due(force=True)
    assert st.link.counters()["replay"] == 2 and st.link.counters()["accepted"] == 0
    assert st.counters["status"] == 0 and st.statuses == []
    st.store.close()


# --- live processes ---------------------------------------------------------------------------------------------


class _Proc:
    """A ``python -m lif ...`` process whose output lines are collected by a thread (bounded waits only)."""

    def __init__(self, args: list[str]) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "lif", *args], cwd=str(REPO), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def wait_for(self, pattern: str, timeout_s: float) -> str:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:  # bounded
            for line in list(self.lines):
                if re.search(pattern, line):
                    return line
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no line matching {pattern!r}; output:\n{''.join(self.lines)[-3000:]}")

    def stop(self, timeout_s: float = 30.0) -> str:
        """SIGTERM, wait for the exit; the whole output."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(10)
        self._reader.join(10)
        return "".join(self.lines)


def _counts(db: Path) -> dict[str, int]:
    with GcsStore(db, create=False) as s:
        return s.counts()


def _wait_counts(db: Path, key: str, n: int, timeout_s: float = 20.0) -> dict[str, int]:
    t_end = time.monotonic() + timeout_s
    c = _counts(db)
    while c[key] < n and time.monotonic() < t_end:  # bounded
        time.sleep(0.1)
        c = _counts(db)
    return c


def _gcs_ready(db: Path, proc: _Proc, timeout_s: float = 60.0) -> None:
    """The fresh store is migrated: the station opened its socket before its store, so datagrams now queue."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:  # bounded
        assert proc.proc.poll() is None, proc.stop()
        if db.exists():
            try:
                c = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1.0)
                try:
                    if c.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] == SCHEMA_VERSION:
                        return
                finally:
                    c.close()
            except sqlite3.Error:
                pass
        time.sleep(0.05)
    raise AssertionError(f"lif gcs run did not start: {proc.stop()[-3000:]}")


def _summary(out: str) -> dict[str, int]:
    m = re.search(r"accepted (\d+), rejected (\d+) \(([a-z_ 0-9,]+)\)", out)
    assert m, out[-3000:]
    reasons = {k.replace(" ", "_"): int(v) for k, v in re.findall(r"([a-z_ ]+?) (\d+)(?:, |$)", m.group(3))}
    assert set(reasons) == set(REJECT_REASONS), m.group(0)  # the exit line names every reason
    return {"accepted": int(m.group(1)), "rejected": int(m.group(2)), **reasons}


@pytest.mark.slow
def test_lif_gcs_run_restarted_on_its_db_rejects_replays_of_what_it_stored(tmp_path):
    key_file = tmp_path / "swarm.key"
    generate_key_file(key_file)
    key = load_key(key_file)
    db = tmp_path / "gcs.sqlite"
    port = free_udp_port()
    args = ["gcs", "run", "--listen", f"udpin:127.0.0.1:{port}", "--key", str(key_file), "--db", str(db),
            "--http-port", "0", "--duration", "120", "--frame-wait-ms", "200"]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))

    # two UAVs, each: a status and its fused boxes of two instants -- 6 genuine datagrams
    captured = [d for u in range(2) for d in _captured(u, u + 1, [
        _status_msg(), *_boxes(T0, 0, x=10.0 + u * 0.1), *_boxes(T0 + 500_000, 1, x=15.0 + u * 0.1)], key=key)]
    assert len(captured) == 6
    station = _Proc(args)
    try:
        _gcs_ready(db, station)
        for d in captured:
            sock.sendto(d, ("127.0.0.1", port))
        before = _wait_counts(db, "frames", 2)
        assert before == {"frames": 2, "objects": 2, "messages": 4, "uav_status": 2}, before
        first = _summary(station.stop())
        assert first["accepted"] == 6 and first["replay"] == 0, first
        with GcsStore(db, create=False) as s:
            assert set(s.signing_streams()) >= {(0, 1, 191), (1, 2, 191)}

        station = _Proc(args)  # the same db: resumes
        station.wait_for(r"lif gcs: resumed", 60.0)
        for d in captured:  # the attack: the genuine datagrams again, seconds later
            sock.sendto(d, ("127.0.0.1", port))
        # then the genuine UAV 1 goes on: its new instant is stored, nothing of the replays is
        for d in _captured(0, 1, _boxes(T0 + 1_000_000, 2), key=key):
            sock.sendto(d, ("127.0.0.1", port))
        after = _wait_counts(db, "frames", 3)
        time.sleep(0.5)  # anything the replays could have added would be committed by now
        second = _summary(station.stop())
        after = _counts(db)
    finally:
        station.stop()
        sock.close()
    assert second["replay"] == 6 and second["accepted"] == 1, second
    assert after == {"frames": 3, "objects": 3, "messages": 5, "uav_status": 2}, after


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from sim_link.synth import generate_dataset

    root = tmp_path_factory.mktemp("replay-restart") / "ds"
    generate_dataset(root, scenes=[1], n_frames=1, seed=0, image_size=(160, 90), progress=False)
    return root


def _status_listener(port: int, key: bytes) -> SecureLink:
    return SecureLink(UdpTransport(("127.0.0.1", port), None), key, 200, 255, 190)


def _next_status(link: SecureLink, timeout_s: float, ok=lambda st: True) -> codec.NodeStatus:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:  # bounded
        for m in link.recv(0.1):
            if m.get_type() == "LIF_NODE_STATUS":
                st = codec.decode_node_status(m)
                if ok(st):
                    return st
    raise AssertionError("no matching LIF_NODE_STATUS from the node")


@pytest.mark.slow
def test_lif_edge_run_restarted_on_its_state_file_rejects_replayed_peer_messages(tmp_path, tiny_dataset):
    from lifcore.transforms import make_transform
    from sim_link.replay.swarm import ReplaySwarm, UavTrack
    from sim_link.replay.trajectory import Trajectory

    key_file = tmp_path / "swarm.key"
    generate_key_file(key_file)
    key = load_key(key_file)
    state = tmp_path / "edge-0.signing"
    radio_port, gcs_port, ap_port = free_udp_port(), free_udp_port(), free_udp_port()
    sets = {"node.uav_index": "0", "node.status_period_s": "0.2", "models.threads": "1",
            "autopilot.url": f"udpin:127.0.0.1:{ap_port}", "autopilot.silent_timeout_s": "60",
            "camera.dataset": str(tiny_dataset), "camera.split": "val", "camera.scene": "1",
            "radio.url": f"udpin:127.0.0.1:{radio_port}", "radio.key_file": str(key_file),
            "radio.state_file": str(state), "gcs.url": f"udpout:127.0.0.1:{gcs_port}"}
    args = ["edge", "run", "--duration", "120", *(a for k, v in sets.items() for a in ("--set", f"{k}={v}"))]
    # an autopilot holding still whose camera triggers name no frame of the dataset: the node takes no picture,
    # it only listens to its peers (the part under test) and reports its status
    poses = np.stack([make_transform(np.eye(3), [0.0, 0.0, 65.0])] * 2)
    autopilot = ReplaySwarm([UavTrack(0, Trajectory(np.arange(2) * 500_000, poses), (998, 999))], base_port=ap_port)
    autopilot.start(300.0)
    listener = _status_listener(gcs_port, key)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))

    def peer() -> list[bytes]:  # a genuine peer (UAV 2, link id 1): its request and boxes, captured now
        t = now_us()
        return _captured(1, 2, [codec.encode_uncertainty_request(np.ones((4, 4), bool), 10.0, (0.0, 0.0), t, 0),
                                *_boxes(t, 0, fused=False)], key=key)

    captured = peer()
    node = _Proc(args)
    try:
        node.wait_for(r"node 1 .* running", 120.0)
        for d in captured:
            sock.sendto(d, ("127.0.0.1", radio_port))
        st = _next_status(listener, 20.0, lambda s: s.msgs_in >= len(captured))
        assert st.msgs_in == len(captured) and st.rejects_old_timestamp == 0
        node.stop()
        assert TimestampStore(state).load_streams().get((1, 2, 191), 0) == int.from_bytes(captured[-1][-12:-6],
                                                                                           "little")

        node = _Proc(args)  # the same state file
        node.wait_for(r"node 1 .* running", 120.0)
        for d in captured:  # the attack: the peer's genuine datagrams again
            sock.sendto(d, ("127.0.0.1", radio_port))
        fresh = peer()  # then the genuine peer goes on (its stream's timestamps move on with the clock)
        for d in fresh:
            sock.sendto(d, ("127.0.0.1", radio_port))
        st = _next_status(listener, 20.0, lambda s: s.msgs_in + s.rejects_old_timestamp >= 2 * len(captured))
        out = node.stop()
    finally:
        node.stop()
        autopilot.close()
        listener.close()
        sock.close()
    assert st.rejects_old_timestamp == len(captured) and st.msgs_in == len(fresh), st
    assert f"'replay': {len(captured)}" in out, out[-2000:]
