"""``lif bench gcs --flood``: how many genuine frames a live ground station stores while it is flooded.

    lif bench gcs --flood 4000,16000,47000,max [--flood-kind mix] [--flood-ports 4] [--uavs 4] [--duration 3]
                  [--rate-hz 10] [--json FILE]

Per flood rate, three processes on loopback (started by :func:`run_flood`):

* **the station**: ``lif gcs run --listen udpin:127.0.0.1:PORT --http-port 0`` itself (the real receive loop, store
  and exit line), stopped with SIGTERM once everything was sent;
* **the flooder** (``python -m lif.bench_gcs_flood --flooder``): datagrams of ``--flood-kind`` at RATE per second
  (``max``: as fast as one Python process can send), round-robin from ``--flood-ports`` source ports, from 1 s
  before the genuine traffic until 0.5 s after it. Kinds: ``unsigned`` (well-formed unsigned MAVLink 2 frames:
  LIF_FUSED_BOXES and HEARTBEAT), ``junk`` (random bytes, 16..512), ``forged`` (signed frames, wrong key, random
  streams), ``mix`` (40 % unsigned, 40 % junk, 20 % forged), ``packed`` (~1400-byte datagrams of 40-70 small
  unsigned or wrong-key frames back to back: one datagram, dozens of frames to check for a receiver that checks
  each), ``big`` (random 65000-byte datagrams: few per
  second, but each one a long scan for a receiver that looks for frames inside junk);
* **the swarm** (``--genuine``): ``--uavs`` UAVs, each on its own port and signing link, send one fused frame (10
  boxes: one LIF_FUSED_BOXES part) every ``1 / rate_hz`` s for ``--duration`` s, capture times aligned.

A row: the flood rate asked and achieved, genuine frames stored (the store's message rows of the UAVs' sysids after
the station exited) of those sent, the kernel's drops on the station's socket (``/proc/net/udp``) during the row,
the station's CPU over the row, and its exit line's reject counts. ``loss_starts_at`` is the lowest rate of the
sweep at which a genuine frame was not stored. Rates compete for the same cores as the station (the flooder and the
swarm run beside it), so the achieved rate of ``max`` says what this machine could offer.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lif.bench_gcs import READY_TIMEOUT_S, REPO, ready_line, spawn_worker, worker_env

DEFAULT_RATES = ("4000", "16000", "47000", "max")
FLOOD_KINDS = ("unsigned", "junk", "forged", "mix", "packed", "big")
PACKED_BYTES = 1400  # "packed": small frames back to back up to about an Ethernet MTU
BIG_BYTES = 65000  # "big": random datagrams near UDP's 65507-byte limit
DEFAULT_UAVS = 4
DEFAULT_SECONDS = 3.0
DEFAULT_PORTS = 4
LEAD_S = 1.0  # the flood runs this long before the first genuine frame
TAIL_S = 0.5  # ... and this long after the last
DRAIN_S = 1.5  # the station serves this long after the flood, then gets SIGTERM (it commits what is pending)
FRAME_WAIT_MS = 300
BOXES = 10  # one LIF_FUSED_BOXES part per frame
POOL = 512  # distinct flood datagrams, cycled
SEND_BURST = 256  # most datagrams the flooder sends between two clock readings


def parse_rates(text: str) -> list[float | None]:
    """``4000,16000,max`` -> [4000.0, 16000.0, None] (None: unpaced). ValueError names a bad item."""
    out: list[float | None] = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        if item.lower() == "max":
            out.append(None)
            continue
        try:
            rate = float(item)
        except ValueError:
            raise ValueError(f"--flood: {item!r} is neither a rate (datagrams/s) nor 'max'") from None
        if not rate > 0:
            raise ValueError(f"--flood: rates must be > 0, got {item!r}")
        out.append(rate)
    if not out:
        raise ValueError("--flood: give at least one rate, e.g. --flood 4000,47000,max")
    return out


# --- the flood ---------------------------------------------------------------------------------------------------

def flood_datagrams(kind: str, n: int = POOL, seed: int = 0) -> list[bytes]:
    """``n`` datagrams of one flood kind (see the module docstring): nothing a genuine key signed."""
    from lifcore.mavlink import codec
    from lifcore.mavlink.bindings import new_mavlink
    from lifcore.mavlink.secure_link import SecureLink
    from lifcore.mavlink.transport import CaptureTransport

    if kind not in FLOOD_KINDS:
        raise ValueError(f"flood kind {kind!r}: choose from {', '.join(FLOOD_KINDS)}")
    rng = np.random.default_rng(seed)
    boxes = np.zeros((23, 7)) + [0.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]
    t_us = int(time.time() * 1e6)

    def unsigned() -> bytes:
        mav = new_mavlink(int(rng.integers(1, 255)), 191)
        if rng.random() < 0.5:
            return bytes(mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav))
        return bytes(codec.encode_fused_boxes(boxes, np.full(23, 0.9), (0.0, 0.0), t_us, 0)[0].pack(mav))

    def junk() -> bytes:
        return rng.bytes(int(rng.integers(16, 513)))

    forger_sink = CaptureTransport()
    forgers = [SecureLink(forger_sink, rng.bytes(32), int(rng.integers(0, 256)), int(rng.integers(1, 255)), 191)
               for _ in range(8)]

    def forged() -> bytes:
        link = forgers[int(rng.integers(0, len(forgers)))]
        k = int(rng.integers(1, 24))
        link.send(codec.encode_fused_boxes(boxes[:k], np.full(k, 0.9), (0.0, 0.0), t_us, 0)[0])
        return forger_sink.sent.pop()

    def packed() -> bytes:  # 40-70 small frames (unsigned heartbeats or wrong-key ones) in one datagram
        mav = new_mavlink(int(rng.integers(1, 255)), 191)
        link = forgers[int(rng.integers(0, len(forgers)))]
        out = b""
        while len(out) < PACKED_BYTES - 40:
            if rng.random() < 0.5:
                out += bytes(mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav))
            else:
                link.send(link.mav.heartbeat_encode(6, 8, 0, 0, 4))
                out += forger_sink.sent.pop()
        return out

    makers = {"unsigned": unsigned, "junk": junk, "forged": forged, "packed": packed}
    if kind == "big":  # 16 distinct are enough (and 512 would be 33 MB); never a magic byte first
        return [b"\x00" + rng.bytes(BIG_BYTES - 1) for _ in range(min(n, 16))]
    if kind != "mix":
        return [makers[kind]() for _ in range(n)]
    return [makers[k]() for k in rng.choice(["unsigned", "junk", "forged"], n, p=[0.4, 0.4, 0.2])]


def flooder_worker(a: argparse.Namespace) -> int:
    """``--flooder``: send the flood at ``--rate`` (0: unpaced) from ``--ports`` sockets; JSON of what was sent."""
    pool = flood_datagrams(a.kind)
    socks = []
    for _ in range(a.ports):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    dst = ("127.0.0.1", a.port)
    print("ready", flush=True)
    t0 = float(sys.stdin.readline().split()[1])
    time.sleep(max(0.0, t0 - time.time()))
    rate = a.rate if a.rate > 0 else None
    start = time.monotonic()
    t_end = start + a.seconds
    sent = errors = 0
    n_pool, n_socks = len(pool), len(socks)
    while True:  # bounded by t_end
        now = time.monotonic()
        if now >= t_end:
            break
        burst = SEND_BURST if rate is None else min(SEND_BURST, int((now - start) * rate) - sent)
        if burst <= 0:
            time.sleep(min(0.001, 1.0 / rate) if rate else 0.0)
            continue
        for _ in range(burst):
            try:
                socks[sent % n_socks].sendto(pool[sent % n_pool], dst)
            except OSError:  # a full socket buffer somewhere: the datagram is lost like any other
                errors += 1
            sent += 1
    elapsed = time.monotonic() - start
    for s in socks:
        s.close()
    Path(a.out).write_text(json.dumps({"sent": sent, "seconds": elapsed, "send_errors": errors,
                                       "rate": sent / max(1e-9, elapsed)}), encoding="utf-8")
    return 0


# --- the genuine swarm -------------------------------------------------------------------------------------------

def genuine_worker(a: argparse.Namespace) -> int:
    """``--genuine``: ``--uavs`` signed UAVs send one fused frame each per period; JSON of what was sent."""
    from lifcore.mavlink import codec
    from lifcore.mavlink.secure_link import SecureLink, load_key
    from lifcore.mavlink.transport import UdpTransport

    key = load_key(a.key)
    links = [SecureLink(UdpTransport(("127.0.0.1", 0), ("127.0.0.1", a.port)), key, u + 1, u + 1, 191)
             for u in range(a.uavs)]
    rng = np.random.default_rng(1)
    views = []
    for u in range(a.uavs):
        b = np.zeros((BOXES, 7)) + [0.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]
        b[:, 0] = 10.0 * u + 5.0 * np.arange(BOXES)
        b[:, 1] = rng.normal(0.0, 0.1, BOXES)
        views.append(codec.encode_fused_boxes(b, np.full(BOXES, 0.8), (10.0 * u, 0.0), 0, 0))
    print("ready", flush=True)
    t0 = float(sys.stdin.readline().split()[1])
    period_us = round(1e6 / a.rate_hz)
    n_frames = round(a.seconds * a.rate_hz)
    t0_us = int(t0 * 1e6)
    sent = 0
    for k in range(n_frames):
        t_cap_us = t0_us + k * period_us
        while (dt := t_cap_us / 1e6 - time.time()) > 0:  # bounded: sleeps until the instant
            time.sleep(dt)
        for link, msgs in zip(links, views, strict=True):
            for m in msgs:
                m.t_capture_us, m.frame_seq = t_cap_us, k
                link.send(m)
                sent += 1
    for link in links:
        link.close()
    Path(a.out).write_text(json.dumps({"sent": sent, "frames": n_frames * a.uavs}), encoding="utf-8")
    return 0


# --- the orchestrator --------------------------------------------------------------------------------------------

def _spawn_worker(args: list[str]) -> subprocess.Popen[str]:
    return spawn_worker(args, module="lif.bench_gcs_flood")


def _cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) process ``pid`` has used, from /proc (None where it cannot be read)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text(encoding="ascii").rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


EXIT_COUNT = re.compile(r"([a-z_]+) (\d+)")


def parse_exit_line(text: str) -> dict[str, int]:
    """The counts of ``lif gcs run``'s exit line (``accepted 12, rejected 3 (unsigned 2, bad signature 1, ...)``)
    by the reasons' names (``bad_signature``)."""
    from lifcore.mavlink.secure_link import REJECT_REASONS

    line = next((ln for ln in reversed(text.splitlines()) if "frames stored" in ln), "")
    for reason in REJECT_REASONS:
        line = line.replace(reason.replace("_", " "), reason)
    return {k: int(v) for k, v in EXIT_COUNT.findall(line.split(";", 1)[-1])}


def run_one(rate: float | None, kind: str = "mix", ports: int = DEFAULT_PORTS, uavs: int = DEFAULT_UAVS,
            seconds: float = DEFAULT_SECONDS, rate_hz: float = 10.0) -> dict[str, Any]:
    """One flood rate (None: unpaced) against a fresh ``lif gcs run``: the row's dict."""
    from gcs.store import GcsStore
    from lif.bench_gcs import udp_socket_stats
    from lifcore.mavlink.secure_link import generate_key_file
    from lifcore.mavlink.transport import free_udp_base_port

    flood_s = LEAD_S + seconds + TAIL_S
    with tempfile.TemporaryDirectory(prefix="lif-bench-flood-") as tmp:
        d = Path(tmp)
        key = d / "swarm.key"
        generate_key_file(key)
        port = free_udp_base_port(1)
        db = d / "gcs.sqlite"
        station = subprocess.Popen(
            [sys.executable, "-m", "lif", "gcs", "run", "--listen", f"udpin:127.0.0.1:{port}", "--key", str(key),
             "--db", str(db), "--http-port", "0", "--duration", str(flood_s + DRAIN_S + 60.0),
             "--frame-wait-ms", str(FRAME_WAIT_MS)],
            cwd=str(REPO), env=worker_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        workers: list[subprocess.Popen[str]] = []
        try:
            t_ready = time.monotonic() + READY_TIMEOUT_S
            while udp_socket_stats(port) is None:  # bounded by t_ready: the station has bound its port
                if station.poll() is not None or time.monotonic() > t_ready:
                    raise RuntimeError(f"the station did not start (exit status {station.poll()})")
                time.sleep(0.05)
            flooder = _spawn_worker(["--flooder", "--port", str(port), "--rate", str(rate or 0), "--kind", kind,
                                     "--ports", str(ports), "--seconds", str(flood_s), "--out", str(d / "flood.json")])
            workers.append(flooder)
            ready_line(flooder, "flooder")
            swarm = _spawn_worker(["--genuine", "--port", str(port), "--key", str(key), "--uavs", str(uavs),
                                   "--rate-hz", str(rate_hz), "--seconds", str(seconds), "--out",
                                   str(d / "genuine.json")])
            workers.append(swarm)
            ready_line(swarm, "swarm")
            t0 = time.time() + 0.3
            for p, start in ((flooder, t0), (swarm, t0 + LEAD_S)):
                assert p.stdin is not None
                p.stdin.write(f"start {start!r}\n")
                p.stdin.flush()
            time.sleep(max(0.0, t0 - time.time()))
            udp0, cpu0, wall0 = udp_socket_stats(port), _cpu_s(station.pid), time.monotonic()
            for p, what in ((swarm, "swarm"), (flooder, "flooder")):
                if p.wait(timeout=flood_s + 120.0) != 0:
                    raise RuntimeError(f"the {what} process failed (exit status {p.returncode})")
            udp1, cpu1, wall1 = udp_socket_stats(port), _cpu_s(station.pid), time.monotonic()
            time.sleep(DRAIN_S)
            station.send_signal(signal.SIGTERM)
            _, err = station.communicate(timeout=60.0)
            if station.returncode != 0:
                raise RuntimeError(f"the station failed (exit status {station.returncode}): {err.strip()[-500:]}")
        finally:
            for p in (*workers, station):
                if p.poll() is None:
                    p.kill()
                    p.wait()
        flood = json.loads((d / "flood.json").read_text(encoding="utf-8"))
        genuine = json.loads((d / "genuine.json").read_text(encoding="utf-8"))
        with GcsStore(db, create=False) as s:
            stored = sum(s.count_messages_from(u + 1) for u in range(uavs))
    drops = udp1["drops"] - udp0["drops"] if udp0 and udp1 else None
    cpu = (cpu1 - cpu0) / max(1e-9, wall1 - wall0) if cpu0 is not None and cpu1 is not None else None
    return {"rate": rate, "kind": kind, "ports": ports, "flood_sent": flood["sent"], "flood_rate": flood["rate"],
            "genuine_sent": genuine["sent"], "genuine_stored": stored, "kernel_drops": drops,
            "station_cpu_percent": None if cpu is None else 100.0 * cpu, "exit_counts": parse_exit_line(err)}


def run_flood(rates: Sequence[float | None], kind: str = "mix", ports: int = DEFAULT_PORTS,
              uavs: int = DEFAULT_UAVS, seconds: float = DEFAULT_SECONDS, rate_hz: float = 10.0,
              progress: bool = True) -> dict[str, Any]:
    """The sweep over flood rates: ``{"rows": [...], "machine", "settings", "loss_starts_at"}``."""
    from lif.bench_gcs import machine_info

    if kind not in FLOOD_KINDS or ports < 1 or not 1 <= uavs <= 254 or seconds <= 0 or rate_hz <= 0:
        raise ValueError(f"need a kind in {FLOOD_KINDS}, ports >= 1, 1..254 UAVs, seconds > 0, rate > 0 (got "
                         f"{kind!r}, {ports}, {uavs}, {seconds}, {rate_hz})")
    rows = []
    for rate in rates:
        if progress:
            print(f"lif bench gcs --flood: {'max' if rate is None else f'{rate:g}'}/s ...", file=sys.stderr,
                  flush=True)
        rows.append(run_one(rate, kind, ports, uavs, seconds, rate_hz))
    lossy = [r for r in rows if r["genuine_stored"] < r["genuine_sent"]]
    return {"machine": machine_info(), "rows": rows,
            "settings": {"kind": kind, "ports": ports, "uavs": uavs, "seconds": seconds, "rate_hz": rate_hz},
            "loss_starts_at": min((r["flood_rate"] for r in lossy), default=None)}


def format_flood_table(doc: dict[str, Any]) -> str:
    """The flood sweep as a fixed-width table."""
    head = f"{'flood/s':>9}{'achieved/s':>12}{'genuine stored':>16}{'drops':>8}{'CPU %':>7}  rejects (datagrams)"
    lines = [head, "-" * len(head)]
    for r in doc["rows"]:
        c = r["exit_counts"]
        rejects = ", ".join(f"{k} {v}" for k, v in c.items() if k not in ("accepted", "rejected", "late") and v)
        cpu, drops = r["station_cpu_percent"], r["kernel_drops"]
        lines.append(f"{'max' if r['rate'] is None else format(r['rate'], '.0f'):>9}{r['flood_rate']:>12.0f}"
                     f"{r['genuine_stored']:>8} / {r['genuine_sent']:<5}{'-' if drops is None else drops:>8}"
                     f"{'-' if cpu is None else format(cpu, '.0f'):>7}  {rejects}")
    s, m = doc["settings"], doc["machine"]
    lines += ["", f"flood: {s['kind']} datagrams from {s['ports']} ports; genuine: {s['uavs']} UAVs x "
              f"{s['rate_hz']:g} Hz x {s['seconds']:g} s, one signed part per frame; drops: the kernel's on the "
              "station's socket; CPU: the station's, of one core",
              f"machine: {m['cpu']}, {m['usable_cores']}/{m['cores']} cores, load average "
              f"{'-' if m['load_avg_1m'] is None else format(m['load_avg_1m'], '.2f')} at the start",
              "genuine loss starts at: " + ("none in this sweep" if doc["loss_starts_at"] is None
                                            else f"{doc['loss_starts_at']:.0f} datagrams/s")]
    return "\n".join(lines)


def worker_main(argv: list[str] | None = None) -> int:
    """``python -m lif.bench_gcs_flood --flooder|--genuine ...`` (started by :func:`run_one`)."""
    p = argparse.ArgumentParser(prog="python -m lif.bench_gcs_flood", description="lif bench gcs --flood workers")
    role = p.add_mutually_exclusive_group(required=True)
    role.add_argument("--flooder", action="store_true")
    role.add_argument("--genuine", action="store_true")
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--rate", type=float, default=0.0)
    p.add_argument("--kind", default="mix", choices=FLOOD_KINDS)
    p.add_argument("--ports", type=int, default=DEFAULT_PORTS)
    p.add_argument("--key", default="")
    p.add_argument("--uavs", type=int, default=DEFAULT_UAVS)
    p.add_argument("--rate-hz", type=float, default=10.0)
    a = p.parse_args(argv)
    return flooder_worker(a) if a.flooder else genuine_worker(a)


if __name__ == "__main__":
    sys.exit(worker_main())
