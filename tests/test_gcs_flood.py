"""The ground station under floods (issue 14, item 4), tested on a live ``lif gcs run`` over loopback.

Genuine frames all stored under a flood that drowned them before (batch reads, first-bytes rejects, per-source
budgets); one reject per bad datagram, by reason, every reason in the exit line and in ``/state``; garbage does
not redirect a ``udpin`` station's heartbeats. Assertions are on what was stored and counted, never on timing.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from gcs.station import GroundStation
from lif.bench_gcs import udp_socket_stats
from lif.bench_gcs_flood import parse_exit_line, run_one
from lifcore.mavlink import codec
from lifcore.mavlink.admission import Budget, SourceBudgets
from lifcore.mavlink.bindings import new_mavlink
from lifcore.mavlink.secure_link import (
    REJECT_REASONS,
    SecureLink,
    generate_key_file,
    load_key,
    sign_frame,
    signing_timestamp_from_unix,
)
from lifcore.mavlink.transport import CaptureTransport
from tests.net_helpers import free_udp_port

UNKNOWN_ID = 60500  # no dialect of ours knows it
# ~1400-byte datagrams of small unsigned and wrong-key frames from 4 ports: the code before issue 14 item 4 checked
# every frame of each and stored 27 of 60 genuine frames at this rate on the 2-core dev machine (51 of 60 at 5000/s),
# now all of them at ~20 % of a core. The kernel's buffer (8 MiB) holds ~0.35 s of this flood, so a station that
# stalls that long (a loaded machine) still loses none; the mix flood of the issue (47 000/s of small datagrams) only
# ~0.15 s, which is why the test floods with this kind (`lif bench gcs --flood` measures both)
FLOOD_RATE = 10_000.0


def _signed(key: bytes, sysid: int, msgs: list, link_id: int | None = None) -> list[bytes]:
    """Datagrams of ``msgs`` signed by a fresh link of system ``sysid``."""
    sink = CaptureTransport()
    link = SecureLink(sink, key, sysid if link_id is None else link_id, sysid, 191)
    for m in msgs:
        link.send(m)
    return sink.sent


def _status():
    return codec.encode_node_status(codec.NodeStatus(frame_rate_hz=10.0, peers_heard=0, latency_p50_ms=80))


def _boxes_msg(n: int = 5):
    b = np.zeros((n, 7)) + [0.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]
    return codec.encode_fused_boxes(b, np.full(n, 0.8), (0.0, 0.0), int(time.time() * 1e6), 0)[0]


def _unknown_id_frame(key: bytes) -> bytes:
    """An authentic (right key) signed frame of a message id our dialect does not know."""
    payload = b"\x01\x02\x03"
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0x01, 0, 0, 9, 191, UNKNOWN_ID & 0xFFFF, UNKNOWN_ID >> 16)
    return sign_frame(key, head + payload + b"\x00\x00", 7, signing_timestamp_from_unix(time.time()))


class _Station:
    """``lif gcs run`` on loopback, its stderr collected."""

    def __init__(self, tmp: Path, port: int, http_port: int = 0) -> None:
        self.key_file = tmp / "swarm.key"
        generate_key_file(self.key_file)
        self.key = load_key(self.key_file)
        self.token_file = tmp / "token"
        cmd = [sys.executable, "-m", "lif", "gcs", "run", "--listen", f"udpin:127.0.0.1:{port}", "--key",
               str(self.key_file), "--db", str(tmp / "gcs.sqlite"), "--http-port", str(http_port),
               "--http-token-file", str(self.token_file), "--duration", "120", "--frame-wait-ms", "200"]
        self.http_port = http_port
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        t_end = time.monotonic() + 60.0
        while udp_socket_stats(port) is None or (http_port and not self.token_file.exists()):  # bounded by t_end
            assert self.proc.poll() is None and time.monotonic() < t_end, "lif gcs run did not start"
            time.sleep(0.05)

    def state(self) -> dict:
        token = self.token_file.read_text(encoding="utf-8").strip()
        req = urllib.request.Request(f"http://127.0.0.1:{self.http_port}/state",
                                     headers={"Authorization": f"Bearer {token}"})
        with urllib.request.urlopen(req, timeout=5) as r:
            return json.loads(r.read())

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            _, err = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate(timeout=10)
        return err or ""


def _free_tcp_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.slow
def test_genuine_frames_all_stored_under_a_flood_that_drowned_them_before() -> None:
    row = run_one(FLOOD_RATE, kind="packed", ports=4, uavs=3, seconds=2.0)
    if row["flood_rate"] < 0.8 * FLOOD_RATE:  # the flood itself needs a core: without it the test says nothing
        pytest.skip(f"this machine sent only {row['flood_rate']:.0f} of {FLOOD_RATE:.0f} datagrams/s")
    assert row["genuine_sent"] == 60
    assert row["genuine_stored"] == row["genuine_sent"], row
    c = row["exit_counts"]
    assert c["accepted"] == 60 and c["rejected"] > 0, row


@pytest.mark.slow
def test_one_reject_per_bad_datagram_with_its_reason_in_the_exit_line_and_state(tmp_path: Path) -> None:
    port, http_port = free_udp_port(), _free_tcp_port()
    station = _Station(tmp_path, port, http_port)
    key, wrong = station.key, os.urandom(32)
    genuine_sock, junk_sock, burst_sock = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3))
    dst = ("127.0.0.1", port)
    try:
        (genuine,) = _signed(key, 1, [_status()])
        crc_bad = bytearray(_signed(key, 2, [_status()])[0])
        crc_bad[-13 - 1] ^= 0xFF  # a CRC byte: radio corruption
        (forged_one,) = _signed(wrong, 3, [_boxes_msg(23)])
        forged_many = _signed(wrong, 3, [_boxes_msg(23)] * (65000 // len(forged_one)))
        rnd = np.random.default_rng(0)
        sent = {
            "malformed": [b"\x00" + rnd.bytes(65000)],  # 64 KB of junk: ONE reject (it was thousands)
            "unsigned": [bytes(_boxes_msg().pack(new_mavlink(5, 191)))],
            "bad_signature": [forged_one, b"".join(forged_many)],  # the second: 235 forged frames, one datagram
            "crc": [bytes(crc_bad)],
            "unknown_id": [_unknown_id_frame(key)],
            "replay": [genuine],  # sent again below, after the genuine copy
        }
        assert len(sent["bad_signature"][1]) > 60_000
        genuine_sock.sendto(genuine, dst)
        time.sleep(0.3)
        for datagrams in sent.values():
            for d in datagrams:
                junk_sock.sendto(d, dst)
        burst = _signed(wrong, 4, [_status() for _ in range(200)])  # one unverified source, back to back
        for d in burst:
            burst_sock.sendto(d, dst)
        n_bad = sum(len(v) for v in sent.values()) + len(burst)
        t_end = time.monotonic() + 30.0
        state = station.state()
        while state["counters"].get("rejected", 0) < n_bad and time.monotonic() < t_end:  # bounded by t_end
            time.sleep(0.1)
            state = station.state()
        err = station.stop()
    finally:
        station.stop()
        for s in (genuine_sock, junk_sock, burst_sock):
            s.close()
    exit_counts = parse_exit_line(err)
    line = next(ln for ln in err.splitlines() if "frames stored" in ln)
    for reason in REJECT_REASONS:  # every reason named, zeros included
        assert re.search(rf"\b{reason.replace('_', ' ')} \d+", line), line
        assert reason in state["counters"], state["counters"]
    for counts in (state["counters"], exit_counts):
        got = {k: counts[k] for k in ("accepted", "rejected", *REJECT_REASONS)}
        # the burst: its source's budget lets the first ~50 through to the HMAC, the rest are dropped unchecked
        assert got["over_budget"] >= 1 and got["bad_signature"] - 2 + got["over_budget"] == len(burst), got
        assert got == {"accepted": 1, "rejected": n_bad, "unsigned": 1, "bad_signature": got["bad_signature"],
                       "replay": 1, "unknown_id": 1, "crc": 1, "malformed": 1, "over_budget": got["over_budget"]}, got


@pytest.mark.slow
def test_garbage_does_not_redirect_the_heartbeats_of_a_udpin_station(tmp_path: Path) -> None:
    port = free_udp_port()
    station = _Station(tmp_path, port)
    uav, junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (uav, junk):
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
    dst = ("127.0.0.1", port)
    forged = _signed(os.urandom(32), 3, [_status() for _ in range(100)])
    garbage = [b"\x00garbage", bytes(_boxes_msg().pack(new_mavlink(5, 191)))]
    got: dict[socket.socket, list[bytes]] = {uav: [], junk: []}

    def spray(seconds: float) -> None:
        t_end = time.monotonic() + seconds
        k = 0
        while time.monotonic() < t_end:  # bounded by t_end
            junk.sendto(garbage[k % 2] if k % 3 else forged[k % len(forged)], dst)
            k += 1
            for s, out in got.items():
                try:
                    out.append(s.recv(65535))
                except BlockingIOError:
                    pass
            time.sleep(0.02)

    try:
        spray(2.5)  # before any genuine frame: nobody to send heartbeats to (it used to be the garbage's source)
        assert got[junk] == [] and got[uav] == []
        uav.sendto(_signed(station.key, 1, [_status()])[0], dst)
        spray(3.0)  # the garbage goes on: the heartbeats stay with the UAV (it used to move at the next datagram)
    finally:
        station.stop()
        uav.close()
        junk.close()
    assert got[junk] == []
    assert len(got[uav]) >= 1 and all(d[0] == 0xFD and d[2] & 0x01 for d in got[uav])  # signed heartbeats


# --- budgets, in process ------------------------------------------------------------------------------------------

class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_flooding_source_spends_its_own_budget_not_the_others() -> None:
    clock = _Clock()
    budgets = SourceBudgets(Budget(10, 10), Budget(100, 40), Budget(1000, 100), clock=clock)
    flooder, other = ("10.0.0.9", 5000), ("10.0.0.1", 14550)
    assert sum(budgets.take(flooder) for _ in range(1000)) == 10  # its burst, then nothing
    assert budgets.take(other)  # the other unverified source still gets checked
    many = [("10.0.0.9", 6000 + k) for k in range(100)]  # the flood from many ports: the shared bucket caps it
    assert sum(budgets.take(s) for s in many for _ in range(5)) == 40 - 11
    budgets.mark_verified(other)
    assert sum(budgets.take(other) for _ in range(1000)) == 100  # a verified source: its own, larger bucket
    clock.t += 1.0
    assert sum(budgets.take(flooder) for _ in range(1000)) == 10  # refilled at its rate


def test_a_genuine_uav_is_heard_beside_a_flooding_source_in_process() -> None:
    """A forged flood from one port, then a genuine UAV's first frame from another: the UAV's frame is checked
    (its own unverified budget), the flood's beyond its budget is not."""
    key = bytes(range(32))
    station = GroundStation(SecureLink(CaptureTransport(), key, 250, 255, 190))
    for d in _signed(os.urandom(32), 3, [_status() for _ in range(500)]):
        station.receive(d, ("127.0.0.1", 40000))
    station.receive(_signed(key, 1, [_status()])[0], ("127.0.0.1", 40001))
    c = station.link_counters()
    assert c["accepted"] == 1 and c["bad_signature"] + c["over_budget"] == 500 and c["over_budget"] >= 400, c
    assert station.counters["status"] == 1 and station.budgets.is_verified(("127.0.0.1", 40001))
