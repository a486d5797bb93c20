"""``lif bench gcs``: the ground station at swarm scale -- N simulated UAVs at 10 Hz over loopback, as a table.

    lif bench gcs [--uavs 10,50,100,200,500] [--store sqlite,postgresql] [--db postgresql://...]
                  [--rate-hz 10] [--duration 10] [--warmup 2] [--boxes 30]
                  [--spread-ms 10] [--frame-wait-ms 600] [--json FILE] [--profile DIR]
    lif bench gcs --instant-costs [--uavs 10,50,200,500] [--store sqlite,postgresql] [--instants 20] [--json FILE]

Each UAV count runs once per store: ``sqlite`` (a file in a temporary folder) and ``postgresql`` (a schema of its
own on the server ``--db`` names, or on a throw-away cluster the bench starts and removes -- :mod:`gcs.pg_cluster`,
the tests' -- when ``--db`` is not given; the PostgreSQL rows are left out, saying why, where no server can start).
MAVLink has 254 UAV system ids: above 254 UAVs, UAV u sends as sysid ``1 + u % 254`` with component id
``191 + u // 254`` and its own frame numbers, right after the UAV it shares the id with, so the station receives,
merges and stores the traffic of N UAVs (its live panel sees 254).

Per UAV count N, three processes (``python -m lif.bench_gcs --station | --load``, started by :func:`run_bench`):

* **the station**, pinned to ONE core (``os.sched_setaffinity``): a :class:`~gcs.station.GroundStation` built as
  ``lif gcs run`` builds it -- a :class:`~lifcore.mavlink.secure_link.SecureLink` on ``udpin:127.0.0.1:PORT``
  (every packet through the hardened signed receive path), the store (SQLite: WAL, ``synchronous=FULL``;
  PostgreSQL: ``synchronous_commit`` on; one durable transaction per instant, a tracker snapshot every
  :data:`~gcs.station.SNAPSHOT_EVERY` instants; the WAL checkpoint and the garbage collector when no instant waits:
  ``idle_upkeep``), no live page (``--http-port 0``),
  ``frame_wait_ms`` 600 (``lif gcs run``'s default) -- driven by ``GroundStation.step`` in a loop;
* **the load**, pinned to another core: N UAVs, sysid 1..N, each its own ``SecureLink`` (its own link id, signing
  key of the swarm, timestamps) over one shared UDP socket. Every ``1 / rate`` seconds each UAV sends one fused
  frame: ``--boxes`` (30) boxes -> 2 LIF_FUSED_BOXES parts of 23 + 7 boxes, both sent back to back; once a second
  (staggered over the instants) one LIF_NODE_STATUS. Capture times are aligned (the same instant for every
  UAV, every 100 ms); each UAV sends its instant ``U(0, spread_ms)`` after it (its processing time; 10 ms by
  default), in that order. The scene: objects 5 m apart on rows of 25; UAV u sees objects 20u .. 20u + 29, so
  neighbours share 10 objects (seen twice, merged at the station) and an instant carries 30 N boxes of
  20 N + 10 objects. Each UAV cycles through 8 pre-encoded noisy views (sigma 0.15 m, scores 0.4-0.95);
  only ``t_capture_us`` and ``frame_seq`` change per send. Each instant's datagrams are signed before the
  instant (in what is left of the previous one), so that at its due time a UAV only calls ``sendto`` (~5 us a
  datagram) and the load stays on schedule up to thousands of messages per second (its lag is reported);
* this process: starts both, hands them one start time, collects their JSON.

Measured in the station over the window ``[start + warmup, start + warmup + duration]`` (all times Unix us of the
one machine clock):

* ``msgs_per_s``: frames the signed link accepted per second (ingest), against ``offered_msgs_per_s``;
* ``p50_ms`` / ``p99_ms``: per fused-box message, commit time (``GcsStore.commit_frame`` returned: the instant's
  aggregate is durable) minus arrival time (``MessageRow.t_rx_us``: the station's clock when it read the
  datagram). This INCLUDES waiting for the instant's other UAVs: a slot closes when every UAV of the previous
  instant that is still heard has sent all its parts (or at ``frame_wait_ms``), so the first UAV's packets wait
  for the last one's -- up to ``spread_ms`` -- by design of aggregation per instant;
* ``capture_p50_ms`` / ``capture_p99_ms``: commit time minus capture time: also counts time queued in the
  kernel's socket buffer before the station read it, so it grows when the station falls behind (arrival =
  read time does not);
* ``cpu_percent``: the station process's CPU time (``time.process_time``) over the window's wall time (at most 100:
  one core); ``cpu_ms_per_1000_msgs``: CPU ms it spent per 1000 accepted messages (100 ms per 1000 msgs = one
  full core at 1000 msgs/s);
* ``kernel_drops``: the ``drops`` column of ``/proc/net/udp`` for the station's socket (datagrams the kernel
  threw away because the receive buffer was full) during the window; ``rx_queue_bytes`` at the window's end;
* ``behind``: true when the station did not keep up: kernel drops, ingest below 98 % of what the load sent in
  the window, fewer than 90 % of the window's instants committed, or capture-to-commit growing by more than
  100 ms from the window's first fifth to its last (the backlog grows).

Each row also says how many cores other processes kept busy meanwhile (from /proc/stat; above ~0.1 the row was
measured on a shared machine), the median time to merge, track and store one instant (``commit_p50_ms``; also
``store_p50_ms``, the SQLite part) and the load's send lag (p99 ms behind its schedule). ``--profile DIR`` runs the
station under cProfile and writes ``station_N.prof`` and ``station_N.txt`` (top functions) into DIR.

``--instant-costs`` (:func:`run_instant_costs`) instead runs one station in this process, feeds it whole instants
of N UAVs (the same signed datagrams, one batch per instant, committed at once) and prints the median CPU ms per
instant of each stage: receive (verify, decode, slots), join (parts into UAV frames), merge, track, rows (the
object columns), store (``commit_frame``), trails (the live state). The per-instant path is columnar: an
:class:`~gcs.aggregate.AggregatedFrame` holds the instant's objects as arrays, the store writes them straight from
those as one row of arrays per instant (``object_blocks``: SQLite little-endian BLOBs, PostgreSQL arrays in one
binary COPY made in numpy), and an
:class:`~gcs.aggregate.AggObject` per object is made only where a caller iterates objects. The tracker snapshot
(~6 ms at 200 UAVs: its columns as base64) is written every :data:`~gcs.station.SNAPSHOT_EVERY` instants when
no instant waits. A message waits for its instant's last UAV and then for that commit.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gcs.station import FRAME_WAIT_MS
from lifcore.clock import now_us

REPO = Path(__file__).resolve().parent.parent
DEFAULT_UAVS = (10, 50, 100, 200, 500)
STORES = ("sqlite", "postgresql")
MAX_SYSID = 254  # MAVLink system ids of UAVs (the station is 255)
DEFAULT_RATE_HZ = 10.0
DEFAULT_DURATION_S = 10.0
DEFAULT_WARMUP_S = 2.0
DEFAULT_BOXES = 30
DEFAULT_SPREAD_MS = 10.0
DRAIN_S = 1.5  # the station serves this long after the last send, then commits what is pending
STATUS_PERIOD_S = 1.0
OBJECT_SPACING_M = 5.0
ROW_OBJECTS = 25
UAV_STRIDE = 20  # UAV u sees objects UAV_STRIDE * u .. + boxes - 1: neighbours share boxes - UAV_STRIDE objects
VIEW_VARIANTS = 8
NOISE_M = 0.15
SEED = 0
TARGET_UAVS, TARGET_P99_MS = 200, 50.0  # issue 15: 200 UAVs x 10 Hz on one core with p99 < 50 ms
BUSY_WINDOW_FRACTION = 0.2  # behind: capture-to-commit growth from the first to the last fifth of the window
BEHIND_GROWTH_MS = 100.0
READY_TIMEOUT_S = 60.0


# --- the swarm --------------------------------------------------------------------------------------------------

def swarm_views(n_uavs: int, boxes: int = DEFAULT_BOXES, variants: int = VIEW_VARIANTS, seed: int = SEED
                ) -> list[tuple[tuple[float, float], list[tuple[np.ndarray, np.ndarray]]]]:
    """Per UAV (sysid u + 1): (origin_xy_world_m, [(boxes_world (boxes, 7), scores (boxes,)) per noisy view]).

    Objects lie 5 m apart on rows of 25 (8 m between rows); UAV u sees objects 20u .. 20u + boxes - 1, so
    neighbouring UAVs share ``boxes - 20`` of them. Its origin is the centre of what it sees (offsets stay
    well inside the codec's +-163 m).
    """
    rng = np.random.default_rng(seed)
    n_obj = UAV_STRIDE * max(0, n_uavs - 1) + boxes
    k = np.arange(n_obj)
    obj = np.zeros((n_obj, 7))
    obj[:, 0] = (k % ROW_OBJECTS) * OBJECT_SPACING_M
    obj[:, 1] = (k // ROW_OBJECTS) * 8.0
    obj[:, 2:6] = (0.8, 4.5, 1.9, 1.6)
    obj[:, 6] = rng.uniform(-np.pi, np.pi, n_obj)
    out = []
    for u in range(n_uavs):
        seen = obj[UAV_STRIDE * u: UAV_STRIDE * u + boxes]
        origin = (float(np.round(seen[:, 0].mean(), 2)), float(np.round(seen[:, 1].mean(), 2)))
        views = []
        for _ in range(variants):
            b = seen.copy()
            b[:, :2] += rng.normal(0.0, NOISE_M, (len(b), 2))
            b[:, 6] += rng.normal(0.0, 0.02, len(b))
            views.append((b, rng.uniform(0.4, 0.95, len(b))))
        out.append((origin, views))
    return out


def offered_msgs_per_s(n_uavs: int, rate_hz: float, boxes: int = DEFAULT_BOXES) -> float:
    """Messages per second N UAVs send: fused parts per frame x rate, plus one status per UAV per second."""
    from lifcore.mavlink import codec

    return n_uavs * (codec.packets_for(boxes)[0] * rate_hz + 1.0 / STATUS_PERIOD_S)


# --- helpers ----------------------------------------------------------------------------------------------------

def _pin(cpu: int | None) -> list[int]:
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def udp_socket_stats(port: int) -> dict[str, int] | None:
    """``/proc/net/udp``'s rx_queue (bytes waiting) and drops of the socket bound to ``port``; None if absent."""
    try:
        lines = Path("/proc/net/udp").read_text(encoding="ascii").splitlines()[1:]
    except OSError:
        return None
    want = f":{port:04X}"
    for line in lines:
        f = line.split()
        if len(f) >= 13 and f[1].endswith(want):
            return {"rx_queue_bytes": int(f[4].split(":")[1], 16), "drops": int(f[12])}
    return None


def _busy_cpu_s() -> float | None:
    """CPU seconds all processes spent busy on every core (/proc/stat), None where it cannot be read."""
    try:
        with open("/proc/stat", encoding="utf-8") as f:
            v = [float(x) for x in f.readline().split()[1:]]
        return (sum(v[:8]) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def speed_calibration_ms(repeats: int = 3) -> float:
    """Milliseconds this core takes for a fixed pure-Python loop (best of ``repeats``): the same code's timings
    scale with it. On a virtual machine it can change by +-30 % from minute to minute (the host's other work),
    so compare rows measured at similar calibrations."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        acc = 0
        for i in range(200_000):
            acc += i * i
        best = min(best, time.perf_counter() - t)
    return 1e3 * best


def _trend(values: Sequence[float]) -> list[float] | None:
    """[median of the first fifth, median of the last fifth] of a series (None under 10 values)."""
    if len(values) < 10:
        return None
    k = len(values) // 5
    return [float(np.median(values[:k])), float(np.median(values[-k:]))]


def _pct(values: Sequence[float] | np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def machine_info() -> dict[str, Any]:
    """:func:`lifcore.machine.machine_info` plus the SQLite version."""
    import sqlite3

    from lifcore.machine import machine_info as base

    return {**base(), "sqlite": sqlite3.sqlite_version}


# --- the station worker -----------------------------------------------------------------------------------------

def _timed_store(path: str) -> Any:
    """The store ``path`` names (SQLite file or PostgreSQL URL), noting per committed fused-box message commit time
    - arrival and - capture (us)."""
    from gcs.store import GcsStore, is_postgres_url

    if is_postgres_url(path):
        from gcs.store_pg import PgStore

        base: type = PgStore
    else:
        base = GcsStore

    class TimedStore(base):  # type: ignore[valid-type,misc]
        window_us = (0, 0)

        def __init__(self, p: str) -> None:
            super().__init__(p)
            self.rx_lat_us: list[int] = []
            self.cap_lat: list[tuple[int, int]] = []  # (t_rx_us, commit - capture)
            self.frames_in_window = 0
            self.objects: list[int] = []
            self.store_ms: list[float] = []  # commit_frame's own time per instant (JSON, SQLite, fsync)
            self.commit_ms: list[float] = []  # GroundStation._commit per instant (merge, track, store)

        def commit_frame(self, messages: Any, t_us: int, objects: Any, *args: Any, **kwargs: Any) -> int:
            t_start = time.perf_counter()
            fid = super().commit_frame(messages, t_us, objects, *args, **kwargs)
            t = now_us()
            w0, w1 = self.window_us
            if w0 <= t_us < w1:
                self.frames_in_window += 1
                self.objects.append(len(objects))
                self.store_ms.append(1e3 * (time.perf_counter() - t_start))
            for m in messages:
                if w0 <= m.t_rx_us < w1:
                    self.rx_lat_us.append(t - m.t_rx_us)
                    if m.t_capture_us is not None:
                        self.cap_lat.append((m.t_rx_us, t - m.t_capture_us))
            return fid

    return TimedStore(path)


def station_worker(a: argparse.Namespace) -> int:
    """``python -m lif.bench_gcs --station``: serve the swarm on one core, write what was measured as JSON."""
    from gcs.station import GCS_COMPID, GCS_SYSID, GroundStation
    from lifcore.mavlink.secure_link import SecureLink, load_key
    from lifcore.mavlink.transport import open_transport

    cores = _pin(a.cpu)
    link = SecureLink(open_transport("udpin:127.0.0.1:0"), load_key(a.key), 250, GCS_SYSID, GCS_COMPID)
    port = int(link.transport.local_address[1])
    store = _timed_store(a.db)
    station = GroundStation(link, store, None, frame_wait_ms=a.frame_wait_ms, idle_upkeep=True)
    rcvbuf = link.transport.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)  # what the kernel granted
    calib_ms = speed_calibration_ms()
    commit = station._commit

    def timed_commit(slot: Any) -> Any:  # the instant's whole commit: merge, track, store
        t_start = time.perf_counter()
        try:
            return commit(slot)
        finally:
            if store.window_us[0] <= slot.t_us < store.window_us[1]:
                store.commit_ms.append(1e3 * (time.perf_counter() - t_start))

    station._commit = timed_commit  # type: ignore[method-assign]
    print(f"ready {port}", flush=True)
    t0 = float(sys.stdin.readline().split()[1])
    w0, w1 = t0 + a.warmup, t0 + a.warmup + a.duration
    t_stop = w1 + DRAIN_S
    store.window_us = (int(w0 * 1e6), int(w1 * 1e6))
    prof = None
    if a.profile:
        import cProfile

        prof = cProfile.Profile()
    snaps: dict[str, dict[str, Any]] = {}

    def snap() -> dict[str, Any]:
        return {"wall": time.time(), "cpu": time.process_time(), "accepted": link.verifier.counters["accepted"],
                "bytes": link.bytes_received, "udp": udp_socket_stats(port)}

    while True:  # bounded by t_stop
        now = time.time()
        if "start" not in snaps and now >= w0:
            snaps["start"] = snap()
            if prof is not None:
                prof.enable()
        if "end" not in snaps and now >= w1:
            if prof is not None:
                prof.disable()
            snaps["end"] = snap()
        if now >= t_stop:
            break
        nxt = w0 if now < w0 else w1 if now < w1 else t_stop
        station.step(min(0.05, max(0.0, nxt - now)))
    station.close_due(force=True)
    store.close()
    link.close()
    s, e = snaps["start"], snaps["end"]
    wall = e["wall"] - s["wall"]
    out: dict[str, Any] = {
        "cores": cores, "port": port, "rcvbuf_bytes": rcvbuf, "calibration_ms": [calib_ms, speed_calibration_ms()],
        "wall_s": wall,
        "cpu_s": e["cpu"] - s["cpu"],
        "accepted": e["accepted"] - s["accepted"], "bytes": e["bytes"] - s["bytes"],
        "kernel_drops": (e["udp"]["drops"] - s["udp"]["drops"]) if e["udp"] and s["udp"] else None,
        "rx_queue_bytes": e["udp"]["rx_queue_bytes"] if e["udp"] else None,
        "rx_lat_us": store.rx_lat_us, "cap_lat": store.cap_lat, "frames": store.frames_in_window,
        "objects": store.objects, "commit_ms": store.commit_ms, "store_ms": store.store_ms,
        "counters": dict(station.counters),
        "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "link": station.link.counters(), "decode_rejects": station.decode_rejects.as_dict()["rejects"],
    }
    if prof is not None:
        import io
        import pstats

        prof_dir = Path(a.profile)
        prof_dir.mkdir(parents=True, exist_ok=True)
        prof.dump_stats(str(prof_dir / f"station_{a.uavs}.prof"))
        buf = io.StringIO()
        st = pstats.Stats(prof, stream=buf).sort_stats("tottime")
        st.print_stats(30)
        st.sort_stats("cumulative").print_stats(30)
        (prof_dir / f"station_{a.uavs}.txt").write_text(buf.getvalue(), encoding="utf-8")
    Path(a.out).write_text(json.dumps(out), encoding="utf-8")
    return 0


# --- the load worker --------------------------------------------------------------------------------------------

def load_worker(a: argparse.Namespace) -> int:
    """``python -m lif.bench_gcs --load``: N signed UAVs on one socket, on schedule; writes what it sent as JSON."""
    from lifcore.mavlink import codec
    from lifcore.mavlink.secure_link import SecureLink, load_key
    from lifcore.mavlink.transport import CaptureTransport, UdpTransport

    cores = _pin(a.cpu)
    key = load_key(a.key)
    tx = UdpTransport(None, ("127.0.0.1", a.port))
    station_addr = ("127.0.0.1", a.port)
    rate = float(a.rate_hz)
    uavs = []
    for u, (origin, views) in enumerate(swarm_views(a.uavs, a.boxes)):
        sysid, shared = 1 + u % MAX_SYSID, u // MAX_SYSID  # above 254 UAVs: another component of a used sysid
        # each UAV signs into a sink of its own; the datagrams go out on the shared socket at their due time
        link = SecureLink(CaptureTransport(), key, (u + 1) % 256, sysid, 191 + shared)
        frames = [codec.encode_fused_boxes(b, s, origin, 0, 0) for b, s in views]
        status = codec.encode_node_status(codec.NodeStatus(frame_rate_hz=rate, peers_heard=min(a.uavs - 1, 255),
                                                           latency_p50_ms=80))
        uavs.append((link, frames, status, shared))
    rng = np.random.default_rng(SEED + 1)
    print("ready", flush=True)
    t0 = float(sys.stdin.readline().split()[1])
    w0, w1 = t0 + a.warmup, t0 + a.warmup + a.duration
    n_instants = round((a.warmup + a.duration) * rate)
    period_us = round(1e6 / rate)
    t0_us = int(t0 * 1e6)
    per_status = max(1, round(rate * STATUS_PERIOD_S))
    lags: list[float] = []
    sent = sent_window = 0
    cpu0 = time.process_time()
    for k in range(n_instants):
        t_cap_us = t0_us + k * period_us
        offsets = rng.uniform(0.0, a.spread_ms * 1e-3, len(uavs))
        offsets = offsets[np.arange(len(uavs)) % MAX_SYSID]  # UAVs sharing a sysid send back to back
        # the instant's datagrams, signed before its first send (in the time left after the previous instant's):
        # at its due time a UAV only hands them to the kernel, so the load keeps its schedule (the signing of
        # ~420 messages per instant at 200 UAVs, done in the burst, put the last UAVs ~20 ms behind it)
        datagrams = []
        for u, (link, frames, status, shared) in enumerate(uavs):
            sink = link.transport
            sink.sent.clear()
            for m in frames[k % len(frames)]:
                m.t_capture_us = t_cap_us
                m.frame_seq = (k + 16384 * shared) % 65536  # its own frames, not its sysid-sharer's
                link.send(m)
            if k % per_status == u % per_status:
                status.uptime_ms = k * period_us // 1000
                status.frames_done = k
                link.send(status)
            datagrams.append(list(sink.sent))
        for u in np.argsort(offsets, kind="stable"):
            due = t_cap_us / 1e6 + float(offsets[u])
            while True:  # bounded: sleeps until due
                dt = due - time.time()
                if dt <= 0:
                    break
                time.sleep(dt if dt > 0.002 else dt / 2)
            lags.append(time.time() - due)
            for d in datagrams[u]:
                tx.sock.sendto(d, station_addr)
            n = len(datagrams[u])
            sent += n
            if w0 <= due < w1:
                sent_window += n
    cpu = time.process_time() - cpu0
    lag_ms = np.asarray(lags) * 1e3
    out = {"cores": cores, "sent": sent, "sent_window": sent_window, "instants": n_instants,
           "lag_p50_ms": _pct(lag_ms, 50), "lag_p99_ms": _pct(lag_ms, 99),
           "lag_max_ms": float(lag_ms.max()) if len(lag_ms) else None,
           "cpu_percent": 100.0 * cpu / max(1e-9, a.warmup + a.duration)}
    tx.close()
    Path(a.out).write_text(json.dumps(out), encoding="utf-8")
    return 0


# --- the orchestrator -------------------------------------------------------------------------------------------

def worker_env() -> dict[str, str]:
    """This environment with the checkout first on PYTHONPATH, for the bench's worker processes."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def spawn_worker(args: list[str], module: str = "lif.bench_gcs") -> subprocess.Popen[str]:
    """``python -m module args`` with pipes to its stdin and stdout (it prints "ready ..." when it is)."""
    return subprocess.Popen([sys.executable, "-m", module, *args], cwd=str(REPO), env=worker_env(), text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE)


def ready_line(p: subprocess.Popen[str], what: str) -> str:
    """The worker's "ready ..." line; RuntimeError (the worker killed) when it does not come in time."""
    import select

    assert p.stdout is not None
    ready, _, _ = select.select([p.stdout], [], [], READY_TIMEOUT_S)
    line = p.stdout.readline() if ready else ""
    if not line.startswith("ready"):
        p.kill()
        raise RuntimeError(f"the {what} process did not start (exit status {p.poll()}): {line.strip()!r}")
    return line


def summarise(n_uavs: int, rate_hz: float, duration_s: float, st: dict[str, Any], ld: dict[str, Any],
              others: float | None, spread_ms: float, boxes: int, store: str = "sqlite") -> dict[str, Any]:
    """One row of the table from the two workers' JSON."""
    wall = max(1e-9, st["wall_s"])
    msgs_per_s = st["accepted"] / wall
    rx = np.asarray(st["rx_lat_us"], dtype=np.float64) / 1e3
    cap = np.asarray(st["cap_lat"], dtype=np.float64).reshape(-1, 2)
    growth = None
    if len(cap) >= 10:
        t = cap[:, 0]
        lo, hi = t.min(), t.max()
        span = hi - lo
        first = cap[t <= lo + BUSY_WINDOW_FRACTION * span, 1]
        last = cap[t >= hi - BUSY_WINDOW_FRACTION * span, 1]
        growth = (float(np.median(last)) - float(np.median(first))) / 1e3
    instants = duration_s * rate_hz
    drops = st["kernel_drops"]
    reasons = []
    if drops:
        reasons.append(f"{drops} kernel drops")
    if st["accepted"] < 0.98 * ld["sent_window"]:
        reasons.append(f"ingested {st['accepted']} of {ld['sent_window']} sent")
    if st["frames"] < 0.9 * instants:
        reasons.append(f"{st['frames']} of {instants:.0f} instants committed")
    if growth is not None and growth > BEHIND_GROWTH_MS:
        reasons.append(f"capture-to-commit grew {growth:.0f} ms")
    cpu_frac = st["cpu_s"] / wall
    return {
        "store": store, "uavs": n_uavs, "rate_hz": rate_hz, "boxes_per_frame": boxes, "spread_ms": spread_ms,
        "offered_msgs_per_s": offered_msgs_per_s(n_uavs, rate_hz, boxes), "sent_msgs_per_s": ld["sent_window"] / wall,
        "msgs_per_s": msgs_per_s, "p50_ms": _pct(rx, 50), "p99_ms": _pct(rx, 99),
        "max_ms": float(rx.max()) if len(rx) else None,
        "capture_p50_ms": _pct(cap[:, 1] / 1e3, 50), "capture_p99_ms": _pct(cap[:, 1] / 1e3, 99),
        "capture_growth_ms": growth,
        "cpu_percent": 100.0 * cpu_frac,
        "cpu_ms_per_1000_msgs": (1e6 * st["cpu_s"] / st["accepted"]) if st["accepted"] else None,
        "kernel_drops": drops, "rx_queue_bytes": st["rx_queue_bytes"],
        "frames": st["frames"], "instants": instants,
        "objects_per_frame": float(np.median(st["objects"])) if st["objects"] else 0.0,
        "commit_p50_ms": _pct(st["commit_ms"], 50), "commit_p99_ms": _pct(st["commit_ms"], 99),
        "store_p50_ms": _pct(st["store_ms"], 50), "store_p99_ms": _pct(st["store_ms"], 99),
        # the store's median commit in the window's first and last fifth (it grew with the database while the
        # store had per-track / per-UAV indices: one scattered page per track per instant; schema v5 dropped them)
        "store_trend_ms": _trend(st["store_ms"]),
        "behind": bool(reasons), "behind_why": "; ".join(reasons),
        "station_counters": {k: v for k, v in st["counters"].items() if k in (
            "late", "incomplete_frames", "duplicate_parts", "refused_frames", "frames", "fused_parts", "status",
            "snapshots")},
        "link_rejects": {k: v for k, v in st["link"].items() if k not in ("accepted", "bytes_received", "bytes_sent")
                         and v},
        "station_cores": st["cores"], "rcvbuf_bytes": st.get("rcvbuf_bytes"), "station_peak_rss_mib": st["rss_mib"],
        "calibration_ms": st["calibration_ms"],
        "load": ld, "others_cores": others,
    }


def fresh_schema_url(db: str, prefix: str) -> str:
    """The PostgreSQL URL ``db`` with its ``schema`` replaced by a fresh one (``prefix`` and a random suffix)."""
    import urllib.parse
    import uuid

    parts = urllib.parse.urlsplit(db)
    query = [(k, v) for k, v in urllib.parse.parse_qsl(parts.query) if k != "schema"]
    query.append(("schema", f"{prefix}_{uuid.uuid4().hex[:8]}"))
    return urllib.parse.urlunsplit(parts._replace(query=urllib.parse.urlencode(query)))


def run_one(n_uavs: int, rate_hz: float = DEFAULT_RATE_HZ, duration_s: float = DEFAULT_DURATION_S,
            warmup_s: float = DEFAULT_WARMUP_S, boxes: int = DEFAULT_BOXES, spread_ms: float = DEFAULT_SPREAD_MS,
            frame_wait_ms: int = FRAME_WAIT_MS, profile_dir: str | None = None, db: str | None = None
            ) -> dict[str, Any]:
    """One UAV count on one store: station + load processes (see the module docstring); the row's dict. ``db``:
    a PostgreSQL URL (its ``schema`` replaced by a fresh one), or None for an SQLite file in a temporary folder."""
    from gcs.store import is_postgres_url
    from lifcore.mavlink.secure_link import generate_key_file

    if not 1 <= n_uavs <= 255 * MAX_SYSID:
        raise ValueError(f"UAV count must be in 1..{255 * MAX_SYSID}, got {n_uavs}")
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    st_cpu = cores[0] if cores else None
    ld_cpu = cores[1] if len(cores) > 1 else st_cpu
    with tempfile.TemporaryDirectory(prefix="lif-bench-gcs-") as tmp:
        d = Path(tmp)
        generate_key_file(d / "swarm.key")
        common = ["--key", str(d / "swarm.key"), "--uavs", str(n_uavs), "--warmup", str(warmup_s),
                  "--duration", str(duration_s)]
        store = "postgresql" if db is not None and is_postgres_url(db) else "sqlite"
        if store == "postgresql":
            assert db is not None
            db_arg = fresh_schema_url(db, f"bench_{n_uavs}")
        else:
            db_arg = str(d / "gcs.sqlite")
        st_args = ["--station", *common, "--db", db_arg, "--out", str(d / "station.json"),
                   "--frame-wait-ms", str(frame_wait_ms)]
        if st_cpu is not None:
            st_args += ["--cpu", str(st_cpu)]
        if profile_dir:
            st_args += ["--profile", str(Path(profile_dir).resolve())]
        station = spawn_worker(st_args)
        load = None
        try:
            port = int(ready_line(station, "station").split()[1])
            ld_args = ["--load", *common, "--port", str(port), "--rate-hz", str(rate_hz), "--boxes", str(boxes),
                       "--spread-ms", str(spread_ms), "--out", str(d / "load.json")]
            if ld_cpu is not None:
                ld_args += ["--cpu", str(ld_cpu)]
            load = spawn_worker(ld_args)
            ready_line(load, "load")
            t0 = time.time() + 0.3
            for p in (station, load):
                assert p.stdin is not None
                p.stdin.write(f"start {t0!r}\n")
                p.stdin.flush()
            time.sleep(max(0.0, t0 + warmup_s - time.time()))
            busy0, wall0 = _busy_cpu_s(), time.time()
            time.sleep(max(0.0, t0 + warmup_s + duration_s - time.time()))
            busy1, wall1 = _busy_cpu_s(), time.time()
            limit = warmup_s + duration_s + DRAIN_S + 120.0
            for p, what in ((load, "load"), (station, "station")):
                if p.wait(timeout=limit) != 0:
                    raise RuntimeError(f"the {what} process failed (exit status {p.returncode})")
        finally:
            for p in (station, load):
                if p is not None and p.poll() is None:
                    p.kill()
                    p.wait()
        st = json.loads((d / "station.json").read_text(encoding="utf-8"))
        ld = json.loads((d / "load.json").read_text(encoding="utf-8"))
    others = None
    if busy0 is not None and busy1 is not None:
        # busy core-seconds of everything else: all busy time minus the station's and the load's own
        own = st["cpu_s"] + ld["cpu_percent"] / 100.0 * (wall1 - wall0)
        others = max(0.0, ((busy1 - busy0) - own) / max(1e-9, wall1 - wall0))
    return summarise(n_uavs, rate_hz, duration_s, st, ld, others, spread_ms, boxes, store)


def _verdict(rows: dict[str, dict[str, Any]], rate_hz: float) -> dict[str, Any]:
    behind = [int(n) for n, r in rows.items() if r["behind"]]
    held = [int(n) for n, r in rows.items() if not r["behind"]]
    t = rows.get(str(TARGET_UAVS))
    return {
        "falls_behind_at_uavs": min(behind) if behind else None,
        "max_held_uavs": max((n for n in held if not behind or n < min(behind)), default=None),
        "target": f"{TARGET_UAVS} UAVs x {rate_hz:g} Hz on one core, p99 < {TARGET_P99_MS:g} ms",
        "target_met": None if t is None else bool(not t["behind"] and t["p99_ms"] is not None
                                                  and t["p99_ms"] < TARGET_P99_MS),
    }


def run_bench(uavs: Sequence[int] = DEFAULT_UAVS, rate_hz: float = DEFAULT_RATE_HZ,
              duration_s: float = DEFAULT_DURATION_S, warmup_s: float = DEFAULT_WARMUP_S,
              boxes: int = DEFAULT_BOXES, spread_ms: float = DEFAULT_SPREAD_MS,
              frame_wait_ms: int = FRAME_WAIT_MS, profile_dir: str | None = None,
              progress: bool = True, stores: Sequence[str] = STORES, db: str | None = None) -> dict[str, Any]:
    """The whole sweep, per store; returns the JSON document ``{"stores": {store: {"counts": {N: row},
    "verdict"}}, "skipped": {store: why}, "machine", "settings"}``. ``db``: the PostgreSQL server to use (None: a
    throw-away cluster, :func:`gcs.pg_cluster.pg_cluster`)."""
    from contextlib import ExitStack

    if not uavs or rate_hz <= 0 or duration_s <= 0 or warmup_s < 0 or boxes < 1 or spread_ms < 0:
        raise ValueError(f"need UAV counts, rate > 0, duration > 0, warm-up >= 0, boxes >= 1, spread >= 0 (got "
                         f"{list(uavs)}, {rate_hz}, {duration_s}, {warmup_s}, {boxes}, {spread_ms})")
    unknown = sorted(set(stores) - set(STORES))
    if not stores or unknown:
        raise ValueError(f"stores must be some of {', '.join(STORES)}, got {list(stores)}")
    doc: dict[str, Any] = {
        "machine": machine_info(),
        "settings": {"uavs": list(uavs), "rate_hz": rate_hz, "duration_s": duration_s, "warmup_s": warmup_s,
                     "boxes_per_frame": boxes, "spread_ms": spread_ms, "frame_wait_ms": frame_wait_ms,
                     "status_period_s": STATUS_PERIOD_S, "stores": list(stores)},
        "stores": {}, "skipped": {},
    }
    with ExitStack() as stack:
        for store in stores:
            url = None
            if store == "postgresql":
                url = db
                if url is None:
                    from gcs.pg_cluster import pg_cluster, skip_reason

                    why = skip_reason()
                    if why:
                        doc["skipped"][store] = why
                        print(f"lif bench gcs: no PostgreSQL rows: {why}", file=sys.stderr, flush=True)
                        continue
                    url = stack.enter_context(pg_cluster()).url()
            rows: dict[str, dict[str, Any]] = {}
            for n in uavs:
                if progress:
                    print(f"lif bench gcs: {store}, {n} UAVs ...", file=sys.stderr, flush=True)
                rows[str(n)] = run_one(n, rate_hz, duration_s, warmup_s, boxes, spread_ms, frame_wait_ms,
                                       profile_dir, url)
            doc["stores"][store] = {"counts": rows, "verdict": _verdict(rows, rate_hz)}
    return doc


def _f(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def format_table(doc: dict[str, Any]) -> str:
    """The benchmark document as a fixed-width table, with the verdict."""
    head = (f"{'store':>11}{'UAVs':>5}{'offered/s':>10}{'ingest/s':>10}{'p50 ms':>8}{'p99 ms':>8}{'cap p99':>9}"
            f"{'CPU %':>7}"
            f"{'ms/1k':>7}{'drops':>7}{'behind':>7}{'objs':>6}{'commit':>7}{'others':>7}{'lag p99':>8}{'calib':>6}")
    lines = [head, "-" * len(head)]
    every = [(store, n, r) for store, d in doc["stores"].items() for n, r in d["counts"].items()]
    for store, n, r in every:
        lines.append(f"{store:>11}{n:>5}{r['offered_msgs_per_s']:>10.0f}{r['msgs_per_s']:>10.0f}"
                     f"{_f(r['p50_ms'], '.1f'):>8}"
                     f"{_f(r['p99_ms'], '.1f'):>8}{_f(r['capture_p99_ms'], '.1f'):>9}{r['cpu_percent']:>7.1f}"
                     f"{_f(r['cpu_ms_per_1000_msgs'], '.0f'):>7}{_f(r['kernel_drops'], 'd'):>7}"
                     f"{'yes' if r['behind'] else 'no':>7}{r['objects_per_frame']:>6.0f}"
                     f"{_f(r['commit_p50_ms'], '.1f'):>7}"
                     f"{_f(r['others_cores'], '.2f'):>7}{_f(r['load']['lag_p99_ms'], '.1f'):>8}"
                     f"{max(r['calibration_ms']):>6.0f}")
    s, m = doc["settings"], doc["machine"]
    lines += [
        "",
        f"{s['rate_hz']:g} Hz per UAV, {s['boxes_per_frame']} boxes per frame (fused parts) + 1 status/s; sends spread "
        f"over {s['spread_ms']:g} ms after each aligned instant; {s['duration_s']:g} s measured after "
        f"{s['warmup_s']:g} s warm-up; frame_wait {s['frame_wait_ms']} ms",
        "p50/p99: datagram read -> the instant's aggregate committed (includes waiting for the instant's last UAV); "
        "cap p99: capture -> commit (also counts time queued in the socket); CPU % of the station's one core; "
        "ms/1k: station CPU ms per 1000 msgs; drops: kernel drops on the station's socket; objs: objects per "
        "instant; commit: ms to merge, track and store one instant (median); others: cores other processes kept "
        "busy (above ~0.1: shared machine); lag p99: load behind its schedule; calib: ms of a fixed Python loop on "
        "the station's core, before/after the row (worse of the two; the host's speed varies)",
    ]
    for store, n, r in every:
        if r["behind"]:
            lines.append(f"  {store}, {n} UAVs behind: {r['behind_why']}")
    for store, why in doc.get("skipped", {}).items():
        lines.append(f"  {store}: not measured ({why})")
    lines.append(f"machine: {m['cpu']}, {m['usable_cores']}/{m['cores']} cores, Python {m['python']}, numpy "
                 f"{m['numpy']}, SQLite {m['sqlite']}, load average {_f(m['load_avg_1m'], '.2f')} at the start")
    for store, d in doc["stores"].items():
        v = d["verdict"]
        lines.append(f"{store}: falls behind at {_f(v['falls_behind_at_uavs'], 'd')} UAVs; {v['target']}: "
                     f"{'-' if v['target_met'] is None else 'yes' if v['target_met'] else 'no'}")
    return "\n".join(lines)


# --- per-instant stage costs, in process ----------------------------------------------------------------------

INSTANT_STAGES = ("receive", "join", "merge", "track", "shard", "rows", "store", "trails")
DEFAULT_INSTANTS = 20
INSTANT_WARMUP = 3  # instants not counted: the tracker fills, the store's pages warm up
_BENCH_KEY = bytes(range(32))
_T0_US = 1_800_000_000_000_000


def instant_datagrams(n_uavs: int, instants: int, boxes: int = DEFAULT_BOXES) -> list[list[tuple[bytes, Any]]]:
    """Per instant k (capture time ``_T0_US + k * 100 ms``), the signed datagrams of N UAVs as the load sends them
    (:func:`swarm_views`; above 254 UAVs the sysids are shared as :func:`load_worker` shares them), each with a
    source address of its own."""
    from lifcore.mavlink import codec
    from lifcore.mavlink.secure_link import SecureLink
    from lifcore.mavlink.transport import CaptureTransport

    uavs = []
    for u, (origin, views) in enumerate(swarm_views(n_uavs, boxes)):
        shared = u // MAX_SYSID
        sink = CaptureTransport()
        uavs.append((sink, SecureLink(sink, _BENCH_KEY, (u + 1) % 256, 1 + u % MAX_SYSID, 191 + shared), shared,
                     origin, views))
    out = []
    for k in range(instants):
        batch = []
        for u, (sink, link, shared, origin, views) in enumerate(uavs):
            b, sc = views[k % len(views)]
            sink.sent.clear()
            for m in codec.encode_fused_boxes(b, sc, origin, _T0_US + k * 100_000, (k + 16384 * shared) % 65536):
                link.send(m)
            batch += [(d, ("127.0.0.1", 10_000 + u)) for d in sink.sent]
        out.append(batch)
    return out


def instant_costs(n_uavs: int, db: str, instants: int = DEFAULT_INSTANTS, boxes: int = DEFAULT_BOXES,
                  progress: Any = None) -> dict[str, Any]:
    """One in-process station (the store ``db`` names, as ``lif gcs run`` opens it) fed ``instants`` instants of N
    UAVs, each received as one batch and committed at once: per stage the median CPU ms per instant over the
    instants after the first :data:`INSTANT_WARMUP` (``receive``: verify + decode + slot bookkeeping; ``join``:
    parts into UAV frames; ``merge``; ``track``; ``shard``: a waiting snapshot, shard handover (none here);
    ``rows``: the object columns; ``store``: ``commit_frame`` (SQLite / psycopg in this process; the PostgreSQL
    server's own work is another process); ``trails``: last frame, history, trails), their sum, and the median
    wall ms of the whole commit (it waits for the disk's fsync / the server). The station's upkeep (the WAL
    checkpoint, the garbage collector) runs after each instant, outside the measurement, as ``lif gcs run``
    runs it when no instant waits."""
    from gcs.station import GCS_COMPID, GCS_SYSID, GroundStation
    from gcs.stores import open_store
    from lifcore.mavlink.secure_link import SecureLink
    from lifcore.mavlink.transport import CaptureTransport

    feed = instant_datagrams(n_uavs, instants, boxes)
    store = open_store(db)
    collecting = gc.isenabled()
    try:
        # as lif gcs run has it (idle_upkeep): the WAL checkpoint and the garbage collector run between instants,
        # not inside a commit; its upkeep runs after each instant, outside the measurement
        st = GroundStation(SecureLink(CaptureTransport(), _BENCH_KEY, 250, GCS_SYSID, GCS_COMPID), store,
                           clock_us=lambda: _T0_US + 10**9, idle_upkeep=True)
        per: list[dict[str, float]] = []
        objects = 0
        for batch in feed:
            c = time.thread_time()
            st.receive_batch(batch)
            receive_ms = 1e3 * (time.thread_time() - c)
            w = time.perf_counter()
            done = st.close_due(force=True)
            wall_ms = 1e3 * (time.perf_counter() - w)
            if len(done) != 1:
                raise RuntimeError(f"instant-costs: {len(done)} instants committed from one batch, expected 1 "
                                   f"(station: {st.last_error or dict(st.counters)})")
            objects = len(done[0])
            per.append({"receive": receive_ms, **st.stage_ms, "wall": wall_ms})
            st.upkeep()
            if progress is not None:
                progress()
    finally:
        store.close()
        if collecting:  # the station turned the process's automatic collection off
            gc.enable()
    kept = per[INSTANT_WARMUP:] or per
    med = {k: float(np.median([r.get(k, 0.0) for r in kept])) for k in (*INSTANT_STAGES, "wall")}
    return {"uavs": n_uavs, "boxes_per_instant": n_uavs * boxes, "objects_per_instant": objects,
            "instants": len(kept), "cpu_ms": {k: med[k] for k in INSTANT_STAGES},
            "cpu_ms_total": float(np.median([sum(r.get(k, 0.0) for k in INSTANT_STAGES) for r in kept])),
            "commit_wall_ms": med["wall"]}


def run_instant_costs(uavs: Sequence[int], stores: Sequence[str] = STORES, instants: int = DEFAULT_INSTANTS,
                      boxes: int = DEFAULT_BOXES, db: str | None = None, progress: bool = True) -> dict[str, Any]:
    """:func:`instant_costs` per store and UAV count: ``{"stores": {store: {N: row}}, "skipped", "machine",
    "settings"}`` (SQLite: a file in a temporary folder; PostgreSQL: a schema per row on ``db`` or on a
    throw-away cluster)."""
    from contextlib import ExitStack

    from tqdm import tqdm

    unknown = sorted(set(stores) - set(STORES))
    if not stores or unknown or not uavs or instants <= INSTANT_WARMUP or boxes < 1:
        raise ValueError(f"need stores among {', '.join(STORES)}, UAV counts, instants > {INSTANT_WARMUP} and "
                         f"boxes >= 1 (got {list(stores)}, {list(uavs)}, {instants}, {boxes})")
    doc: dict[str, Any] = {"machine": machine_info(), "stores": {}, "skipped": {},
                           "settings": {"uavs": list(uavs), "instants": instants, "warmup_instants": INSTANT_WARMUP,
                                        "boxes_per_frame": boxes, "stores": list(stores)}}
    with ExitStack() as stack, tempfile.TemporaryDirectory(prefix="lif-instant-") as tmp:
        bar = stack.enter_context(tqdm(total=len(stores) * len(uavs) * instants, desc="instant costs",
                                       unit="instant", disable=not progress))
        for store in stores:
            if store == "postgresql" and db is None:
                from gcs.pg_cluster import pg_cluster, skip_reason

                why = skip_reason()
                if why:
                    doc["skipped"][store] = why
                    bar.update(len(uavs) * instants)
                    continue
                db_here = stack.enter_context(pg_cluster()).url()
            rows = {}
            for n in uavs:
                if store == "sqlite":
                    target = str(Path(tmp) / f"gcs_{n}.sqlite")
                else:
                    target = fresh_schema_url(db if db is not None else db_here, f"instant_{n}")
                rows[str(n)] = instant_costs(n, target, instants, boxes, progress=lambda: bar.update(1))
            doc["stores"][store] = rows
    return doc


def format_instant_costs(doc: dict[str, Any]) -> str:
    """The per-instant stage costs as a fixed-width table."""
    head = (f"{'store':>11}{'UAVs':>6}{'boxes':>7}{'objs':>6}" + "".join(f"{k:>8}" for k in INSTANT_STAGES)
            + f"{'total':>8}{'wall':>8}")
    lines = [head, "-" * len(head)]
    for store, rows in doc["stores"].items():
        for n, r in rows.items():
            lines.append(f"{store:>11}{n:>6}{r['boxes_per_instant']:>7}{r['objects_per_instant']:>6}"
                         + "".join(f"{r['cpu_ms'][k]:>8.1f}" for k in INSTANT_STAGES)
                         + f"{r['cpu_ms_total']:>8.1f}{r['commit_wall_ms']:>8.1f}")
    s, m = doc["settings"], doc["machine"]
    lines += ["",
              f"CPU ms per instant of this process (median of {s['instants'] - s['warmup_instants']} instants after "
              f"{s['warmup_instants']}), one station in process, {s['boxes_per_frame']} boxes per UAV frame: receive "
              "= verify + decode + slots, join = parts into UAV frames, shard = waiting snapshot / handover, rows = "
              "object columns, store = commit_frame in this process (not the PostgreSQL server's work), trails = "
              "live state; total = their sum; wall = wall ms of the whole commit (fsync / server included)"]
    for store, why in doc.get("skipped", {}).items():
        lines.append(f"  {store}: not measured ({why})")
    lines.append(f"machine: {m['cpu']}, {m['usable_cores']}/{m['cores']} cores, Python {m['python']}, numpy "
                 f"{m['numpy']}, SQLite {m['sqlite']}, load average {_f(m['load_avg_1m'], '.2f')} at the start")
    return "\n".join(lines)


def worker_main(argv: list[str] | None = None) -> int:
    """``python -m lif.bench_gcs --station|--load ...`` (started by :func:`run_one`)."""
    p = argparse.ArgumentParser(prog="python -m lif.bench_gcs", description="lif bench gcs worker processes")
    role = p.add_mutually_exclusive_group(required=True)
    role.add_argument("--station", action="store_true")
    role.add_argument("--load", action="store_true")
    p.add_argument("--key", required=True)
    p.add_argument("--uavs", type=int, required=True)
    p.add_argument("--warmup", type=float, default=DEFAULT_WARMUP_S)
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S)
    p.add_argument("--out", required=True)
    p.add_argument("--cpu", type=int, default=None)
    p.add_argument("--db", default=None)
    p.add_argument("--frame-wait-ms", type=int, default=FRAME_WAIT_MS)
    p.add_argument("--profile", default=None)
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ)
    p.add_argument("--boxes", type=int, default=DEFAULT_BOXES)
    p.add_argument("--spread-ms", type=float, default=DEFAULT_SPREAD_MS)
    a = p.parse_args(argv)
    return station_worker(a) if a.station else load_worker(a)


if __name__ == "__main__":
    sys.exit(worker_main())
