"""Radio emulator: the seeded link model's statistics, and the UDP mesh on 127.0.0.1."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

from lifcore.link_model import LinkModel, LinkParams, link_rng
from sim_link.radio.emulator import RadioEmulator

N = 20_000


def _run(params: LinkParams, n: int = N, seed: int = 1, spacing_s: float = 0.001, size: int = 100):
    """Offer n packets; returns (lost mask, per-packet delivery lists, model)."""
    m = LinkModel(params, link_rng(seed, 0, 1))
    out = [m.deliveries(k * spacing_s, size) for k in range(n)]
    return np.array([len(d) == 0 for d in out]), out, m


def _burst_lengths(lost: np.ndarray) -> np.ndarray:
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_independent_loss_rate_and_no_bursts():
    lost, _, m = _run(LinkParams(loss=0.2))
    assert lost.mean() == pytest.approx(0.2, abs=0.01)
    # independent losses: runs are geometric with mean 1 / (1 - p) = 1.25
    assert _burst_lengths(lost).mean() == pytest.approx(1.25, abs=0.05)
    assert m.counters["lost_random"] == lost.sum() and m.counters["lost_burst"] == 0


def test_gilbert_elliott_loss_rate_and_mean_burst_length():
    params = LinkParams.bursty(loss=0.2, mean_burst=5.0)
    assert params.expected_loss == pytest.approx(0.2)
    lost, _, m = _run(params, n=50_000)
    assert lost.mean() == pytest.approx(0.2, abs=0.02)
    assert _burst_lengths(lost).mean() == pytest.approx(5.0, abs=0.5)
    assert m.counters["lost_burst"] == lost.sum()


def test_latency_and_jitter_are_applied():
    _, out, _ = _run(LinkParams(latency_ms=30.0), n=100)
    delays = np.array([d[0] - k * 0.001 for k, d in enumerate(out)])
    np.testing.assert_allclose(delays, 0.030, atol=1e-12)
    _, out, _ = _run(LinkParams(latency_ms=30.0, jitter_ms=5.0), n=5000)
    delays = np.array([d[0] - k * 0.001 for k, d in enumerate(out)])
    assert delays.min() >= 0.030
    assert delays.mean() == pytest.approx(0.030 + 0.005 * math.sqrt(2 / math.pi), abs=3e-4)  # half-normal mean


def test_duplicates_and_reorders_happen_at_their_rates():
    _, out, m = _run(LinkParams(duplicate=0.05, reorder=0.1, reorder_delay_ms=20.0, latency_ms=5.0))
    dup = np.array([len(d) == 2 for d in out])
    assert dup.mean() == pytest.approx(0.05, abs=0.006) and m.counters["duplicated"] == dup.sum()
    assert m.counters["reordered"] / N == pytest.approx(0.1, abs=0.008)
    first = np.array([d[0] for d in out])
    overtaken = np.sum(first[:-1] > first[1:])  # a packet arriving after its successor
    assert overtaken / N == pytest.approx(0.1 * 0.9, abs=0.01)
    assert m.counters["delivered"] == N + dup.sum()


def test_rate_cap_spaces_packets_and_drops_beyond_the_queue():
    params = LinkParams(rate_bytes_s=10_000.0, latency_ms=0.0, queue_limit_bytes=10**9)
    _, out, _ = _run(params, n=100, spacing_s=0.0, size=100)  # a burst of 10 kB at t = 0
    t = np.array([d[0] for d in out])
    np.testing.assert_allclose(np.diff(t), 0.010, atol=1e-12)  # 100 B at 10 kB/s
    assert t[-1] == pytest.approx(1.0)
    lost, _, m = _run(LinkParams(rate_bytes_s=10_000.0, queue_limit_bytes=2_000), n=100, spacing_s=0.0, size=100)
    assert m.counters["lost_queue"] == lost.sum() > 0
    assert 20 <= (~lost).sum() <= 22  # about queue / size packets pass at once


def test_same_seed_same_outcome_and_links_are_independent():
    p = LinkParams(loss=0.3, jitter_ms=2.0)
    ma, mb = LinkModel(p, link_rng(7, 0, 1)), LinkModel(p, link_rng(7, 0, 1))
    a = [ma.deliveries(k * 0.01, 10) for k in range(200)]
    b = [mb.deliveries(k * 0.01, 10) for k in range(200)]
    assert a == b and any(not d for d in a)
    la, _, _ = _run(p, n=2000, seed=3)
    m2 = LinkModel(p, link_rng(3, 1, 0))
    lb = np.array([len(m2.deliveries(k * 0.001, 10)) == 0 for k in range(2000)])
    assert not np.array_equal(la, lb)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="loss"):
        LinkParams(loss=1.5)
    with pytest.raises(ValueError, match="latency_ms"):
        LinkParams(latency_ms=-1.0)
    with pytest.raises(ValueError, match="rate"):
        LinkParams(rate_bytes_s=0.0)
    with pytest.raises(ValueError, match="at least 2"):
        RadioEmulator(["only"])


# --- over sockets ----------------------------------------------------------------------


def _node(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.connect(("127.0.0.1", port))
    s.settimeout(2.0)
    return s


def _recv_all(s: socket.socket, n: int, timeout_s: float = 3.0) -> list[tuple[float, bytes]]:
    got = []
    t_end = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < t_end:
        s.settimeout(max(0.01, t_end - time.monotonic()))
        try:
            data = s.recv(65535)
            got.append((time.monotonic(), data))
        except TimeoutError:
            break
    return got


def test_mesh_broadcasts_with_latency_and_counts_per_link():
    emu = RadioEmulator(["uav1", "uav2", "gcs"], params=LinkParams(latency_ms=60.0))
    nodes = [_node(p) for p in emu.ports]
    emu.start(10.0)
    try:
        for s in nodes[1:]:  # the emulator learns each node's address from its first packet
            s.send(b"hello")
        time.sleep(0.1)
        t_send = time.monotonic()
        for k in range(5):
            nodes[0].send(bytes([k]) * 50)
        for s in nodes[1:]:
            got = _recv_all(s, 6)  # the other node's hello + 5 from uav1
            payloads = [p for _, p in got if p != b"hello"]
            assert payloads == [bytes([k]) * 50 for k in range(5)]
            assert min(t for t, p in got if p != b"hello") - t_send >= 0.055
        nodes[0].settimeout(0.2)
        own = _recv_all(nodes[0], 10, timeout_s=0.3)
        assert all(p == b"hello" for _, p in own)  # a node never hears itself
    finally:
        emu.close()
        for s in nodes:
            s.close()
    st = emu.stats()
    assert st["uav1->uav2"]["offered"] == 5 and st["uav1->uav2"]["delivered_bytes"] == 250
    assert st["uav1->gcs"]["delivered"] == 5 and st["uav2->uav1"]["offered"] == 1
    assert "uav1->uav2" in emu.table()


def test_mesh_rate_cap_holds_over_sockets():
    emu = RadioEmulator(["a", "b"], params=LinkParams(latency_ms=0.0, rate_bytes_s=20_000.0, queue_limit_bytes=10**6))
    a, b = _node(emu.ports[0]), _node(emu.ports[1])
    emu.start(10.0)
    try:
        b.send(b"x")
        time.sleep(0.05)
        t0 = time.monotonic()
        for _ in range(10):
            a.send(b"\x00" * 1000)  # 10 kB at 20 kB/s: 0.5 s on the air
        got = _recv_all(b, 10)
    finally:
        emu.close()
        a.close()
        b.close()
    assert len(got) == 10
    assert got[-1][0] - t0 >= 0.48


def test_cli_radio_runs_and_prints_the_link_table(capsys):
    from lif.cli import main

    assert main(["sim", "radio", "--uavs", "2", "--gcs", "--base-port", "0", "--duration", "0.2",
                 "--loss", "0.1", "--burst", "3"]) == 0
    out = capsys.readouterr().out
    assert "uav1->gcs" in out and "gcs->uav2" in out and "udpout:127.0.0.1:" in out
    assert main(["sim", "radio", "--uavs", "2", "--intruder", "--gcs", "--base-port", "0", "--duration", "0.1"]) == 0
    out = capsys.readouterr().out  # an intruder's slot is no third UAV (the demo's radio log had a "uav6")
    assert "intruder->gcs" in out and "uav2->intruder" in out and "uav3" not in out
    assert main(["sim", "radio", "--uavs", "2", "--loss", "2", "--duration", "0.1", "--base-port", "0"]) == 2
    assert "loss" in capsys.readouterr().err


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_cli_radio_stops_on_a_signal_even_started_with_sigint_ignored(sig):
    """A shell's background job inherits SIGINT ignored; the demo stops its radio with SIGINT and once had to
    kill it after its timeout instead (exit -9, the link table lost). Both signals stop it, the table printed."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-m", "lif", "sim", "radio", "--uavs", "2", "--gcs", "--base-port", "0",
                             "--duration", "60"], stdout=subprocess.PIPE, text=True, cwd=root,
                            env={**os.environ, "PYTHONPATH": str(root)},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        lines = [proc.stdout.readline() for _ in range(3)]  # the three slots: it is running
        assert all("udpout:127.0.0.1:" in line for line in lines), lines
        t0 = time.monotonic()
        proc.send_signal(getattr(signal, sig))
        out, _ = proc.communicate(timeout=10)
        assert proc.returncode == 0 and time.monotonic() - t0 < 5.0
        assert "uav1->gcs" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
