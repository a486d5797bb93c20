"""The GCS live view (gcs/web.py + gcs/static/index.html): routes, SSE, slow clients, and the page in real
headless Chromium during a simulated replay (3 UAVs moving, 10 tracked objects with trails, GT)."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.web import STATIC_DIR, LiveServer, empty_snapshot, encode_snapshot

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--window-size=1280,800",
]
REPO = Path(__file__).resolve().parents[1]
T0_US = 1_700_000_000_000_000


# ---- a simulated replay ------------------------------------------------------------------------
def replay_snapshot(k: int, n_uavs: int = 3, n_objects: int = 10, trail_len: int = 15) -> dict[str, Any]:
    """Frame k (10 Hz) of a replay: UAVs on circles at ~60 m spacing, cars driving along two roads (world ENU m)."""
    t = 0.1 * k
    uavs = []
    for i in range(n_uavs):
        a = 0.15 * t + 2 * math.pi * i / n_uavs
        uavs.append({
            "sysid": i + 1, "x": 60.0 * math.cos(a), "y": 60.0 * math.sin(a), "heading_rad": a + math.pi / 2,
            "link": ("ok", "ok", "stale")[i % 3], "msg_rate_hz": 10.0 - i, "bytes_per_s": 2400.0 + 350 * i,
            "loss_pct": 1.5 * i, "latency_ms": 42.0 + 7 * i, "frames": k, "peers": n_uavs - 1,
        })

    def car(j: int, tt: float) -> tuple[float, float, float]:
        v = 6.0 + 0.5 * j
        if j % 2 == 0:   # eastbound road at y = 10 + 4 j
            return -80.0 + 14.0 * j + v * tt, 10.0 + 4.0 * j, 0.0
        return 12.0 * j - 60.0, 70.0 - v * tt, -math.pi / 2   # southbound

    objects, gt, trails = [], [], {}
    for j in range(n_objects):
        x, y, yaw = car(j, t)
        seen = list(range(1, 1 + (j % n_uavs) + 1))
        objects.append({"id": 100 + j, "x": x + 0.3, "y": y - 0.2, "l": 4.6, "w": 1.9, "yaw": yaw + 0.02,
                        "score": 0.55 + 0.04 * j, "seen_by": seen})
        gt.append({"x": x, "y": y, "l": 4.5, "w": 1.85, "yaw": yaw})
        trails[str(100 + j)] = [list(car(j, max(0.0, t - 0.2 * s))[:2]) for s in range(trail_len, -1, -1)]
    return {
        "t_us": T0_US + k * 100_000, "origin": {"lat": 47.397742, "lon": 8.545594}, "uavs": uavs,
        "objects": objects, "trails": trails, "gt": gt,
        "counters": {"accepted": 30 * k, "rejected": k // 7, "bad_signature": 0, "frames": k},
    }


class Replayer:
    """Publishes replay frames at ~20 Hz from a background thread until stopped (bounded: at most 60 s)."""

    def __init__(self, live: LiveServer, period_s: float = 0.05, max_s: float = 60.0) -> None:
        self.live, self.period_s, self.max_s = live, period_s, max_s
        self.stop = threading.Event()
        self.published = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t_end = time.monotonic() + self.max_s
        while not self.stop.is_set() and time.monotonic() < t_end:
            self.live.publish(replay_snapshot(self.published))
            self.published += 1
            self.stop.wait(self.period_s)

    def __enter__(self) -> Replayer:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5.0)


@pytest.fixture
def live() -> Iterator[LiveServer]:
    srv = LiveServer(keepalive_s=0.3).start()
    try:
        yield srv
    finally:
        srv.close()


def run_chromium(args: list[str], profile: Path, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    """Run headless Chromium in its own process group (killed whole on timeout) with a private profile."""
    cmd = [str(CHROMIUM), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--no-first-run", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=10)
        pytest.fail(f"chromium did not finish within {timeout_s} s: {err[-2000:]}")
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def read_sse(resp: Any, n_events: int, max_lines: int = 200) -> tuple[list[dict[str, Any]], list[str]]:
    """Read n_events data events (and the comments seen on the way) from an SSE response, bounded in lines."""
    events: list[dict[str, Any]] = []
    comments: list[str] = []
    data: list[str] = []
    for _ in range(max_lines):
        line = resp.readline().decode("utf-8")
        if not line:
            break
        line = line.rstrip("\n")
        if line.startswith(":"):
            comments.append(line)
        elif line.startswith("data: "):
            data.append(line[len("data: "):])
        elif line == "" and data:
            events.append(json.loads("\n".join(data)))
            data = []
            if len(events) >= n_events:
                break
    return events, comments


def get(url: str, method: str = "GET") -> tuple[int, dict[str, str], bytes]:
    req = urllib.request.Request(url, method=method)
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


# ---- HTTP and SSE with urllib ------------------------------------------------------------------
def test_state_and_events_with_urllib(live: LiveServer) -> None:
    status, headers, body = get(live.url + "state")
    assert status == 200 and headers["Content-Type"].startswith("application/json")
    assert json.loads(body) == empty_snapshot()

    snap = replay_snapshot(3)
    assert live.publish(snap) == 1
    status, _, body = get(live.url + "state")
    assert json.loads(body) == json.loads(encode_snapshot(snap))
    assert json.loads(body)["objects"][0]["seen_by"] == [1]

    with urllib.request.urlopen(live.url + "events", timeout=5) as resp:
        assert resp.headers["Content-Type"].startswith("text/event-stream")
        first, _ = read_sse(resp, 1)            # on connect: the latest snapshot
        assert first[0]["t_us"] == snap["t_us"] and len(first[0]["objects"]) == 10
        live.publish(replay_snapshot(4))
        nxt, _ = read_sse(resp, 1)               # then every update
        assert nxt[0]["t_us"] == T0_US + 4 * 100_000
        _, comments = read_sse(resp, 1, max_lines=4)   # nothing published: a keep-alive comment within 0.3 s
        assert any(c.startswith(": keepalive") for c in comments)
        assert live.clients == 1
    status, _, body = get(live.url + "healthz")
    assert status == 200 and json.loads(body)["seq"] == 2


def test_routes_and_page_is_self_contained(live: LiveServer) -> None:
    status, headers, page = get(live.url)
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    html = page.decode("utf-8")
    assert "EventSource" in html and "<canvas" in html and 'data-objects="0"' in html
    # no network beyond the station: no absolute URLs in src/href/url()/fetch, no external scripts or styles
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html, re.I)
    assert not re.search(r"""url\(\s*["']?(https?:)?//|@import|fetch\(\s*["']https?:""", html, re.I)
    assert get(live.url + "index.html")[0] == 200
    assert get(live.url, method="HEAD")[2] == b""
    for bad in ("nope", "../web.py", "%2e%2e/web.py", "state/x", ".hidden.html"):
        assert get(live.url + bad)[0] == 404, bad
    assert get(live.url + "state?x=1")[0] == 200


def test_bad_snapshots_are_clear_errors_and_keep_the_state(live: LiveServer) -> None:
    live.publish({"t_us": T0_US, "uavs": [{"sysid": np.int64(2), "x": np.float32(1.5), "y": float("nan"),
                                            "heading_rad": 0.0}],
                  "trails": {"7": np.array([[0.0, 1.0], [2.0, 3.0]])}, "counters": {"accepted": np.int32(5)}})
    state = json.loads(get(live.url + "state")[2])
    assert state["uavs"][0] == {"sysid": 2, "x": 1.5, "y": None, "heading_rad": 0.0}
    assert state["trails"]["7"] == [[0.0, 1.0], [2.0, 3.0]] and state["objects"] == [] and state["gt"] == []
    for bad, msg in (("x", "must be a dict"), ({"uavs": 3}, "uavs must be a list"),
                     ({"trails": []}, "trails must be a dict"), ({"objects": [object()]}, "not JSON"),
                     ({"t_us": "now"}, "t_us")):
        with pytest.raises(TypeError, match=msg):
            live.publish(bad)  # type: ignore[arg-type]
    assert json.loads(get(live.url + "state")[2]) == state and live.seq == 1
    with pytest.raises(ValueError):
        LiveServer(keepalive_s=0)
    with pytest.raises(ValueError):
        LiveServer(port=70000)


def test_slow_client_drops_old_snapshots_and_never_blocks_the_station() -> None:
    srv = LiveServer(queue_size=4, write_timeout_s=1.0).start()
    try:
        sock = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")   # ... and never read
        t_end = time.monotonic() + 5
        while srv.clients < 1 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert srv.clients == 1
        big = replay_snapshot(1, n_objects=10, trail_len=2000)    # ~0.4 MB of JSON each
        assert len(encode_snapshot(big)) > 200_000
        t = time.monotonic()
        for _ in range(30):
            encode_snapshot(big)
        encode_s = time.monotonic() - t  # what the publishes cost even with no client at all
        t = time.monotonic()
        for _ in range(30):
            srv.publish(big)
        dt = time.monotonic() - t
        assert dt < 3 * encode_s + 2.0, f"publishing took {dt:.1f} s (encoding alone {encode_s:.1f} s)"
        assert srv.dropped > 0
        # the stalled client is dropped after write_timeout_s; a fresh client still gets the latest state
        t_end = time.monotonic() + 20
        while srv.clients and time.monotonic() < t_end:
            time.sleep(0.05)
        assert srv.clients == 0
        srv.publish(replay_snapshot(9))
        with urllib.request.urlopen(srv.url + "events", timeout=5) as resp:
            ev, _ = read_sse(resp, 1)
        assert ev[0]["t_us"] == T0_US + 9 * 100_000
        sock.close()
    finally:
        t = time.monotonic()
        srv.close()
        assert time.monotonic() - t < 6.0


def test_max_clients_and_close_ends_streams() -> None:
    srv = LiveServer(max_clients=1, keepalive_s=0.2).start()
    try:
        resp = urllib.request.urlopen(srv.url + "events", timeout=5)
        read_sse(resp, 1)
        assert get(srv.url + "events")[0] == 503
        t = time.monotonic()
        srv.close()
        assert time.monotonic() - t < 6.0
        # the open stream ends (EOF) instead of hanging
        for _ in range(100):
            if not resp.readline():
                break
        else:
            pytest.fail("stream did not end after close()")
        resp.close()
    finally:
        srv.close()
    with pytest.raises(OSError):
        urllib.request.urlopen(srv.url + "state", timeout=2)


def test_stream_lifetime_ends_and_reconnect_gets_latest() -> None:
    with LiveServer(max_stream_s=0.3) as srv:
        srv.publish(replay_snapshot(1))
        t = time.monotonic()
        with urllib.request.urlopen(srv.url + "events", timeout=5) as resp:
            body = resp.read()  # the server ends the stream after max_stream_s
        assert time.monotonic() - t < 4.0
        assert b"retry: 1000" in body and body.count(b"\ndata: ") == 1


# ---- the page in real headless Chromium --------------------------------------------------------
needs_chromium = pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} is not installed")


@needs_chromium
def test_page_in_headless_chromium_during_replay(tmp_path: Path) -> None:
    # Chromium's virtual time stands still while a fetch is pending, and an SSE stream is a fetch that never
    # ends: the server ends each stream after 0.5 s so virtual time runs (EventSource reconnects by itself,
    # which this also exercises). A real browser gets the default 300 s stream lifetime.
    with LiveServer(max_stream_s=0.5) as srv, Replayer(srv) as rep:
        t_end = time.monotonic() + 5
        while rep.published < 3 and time.monotonic() < t_end:
            time.sleep(0.02)
        r = run_chromium(["--virtual-time-budget=4000", "--dump-dom", srv.url], tmp_path / "p1")
        assert r.returncode == 0, r.stderr[-2000:]
        m = re.search(r'<body data-objects="[^>]*>', r.stdout)
        assert m, r.stdout[:2000]
        attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', m.group(0)))
        assert attrs["objects"] == "10" and attrs["uavs"] == "3" and attrs["gt"] == "10", attrs
        assert attrs["trails"] == "10", attrs
        # /state gave the first draw; more draws mean the SSE updates arrived and were drawn
        assert int(attrs["updates"]) >= 2, attrs
        assert int(attrs["t-us"]) > T0_US, attrs
        # the panel: one card per UAV with its link state, and the counters
        assert r.stdout.count('class="card ') == 3 and "stale" in r.stdout and "accepted" in r.stdout
        assert 'data-error' not in m.group(0)

        shot = tmp_path / "live.png"
        r = run_chromium(["--virtual-time-budget=4000", f"--screenshot={shot}", srv.url], tmp_path / "p2")
        assert r.returncode == 0, r.stderr[-2000:]
    import cv2

    assert shot.is_file() and shot.stat().st_size > 10_000
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (800, 1280), None if img is None else img.shape
    assert float(img.std()) > 5.0
    # the objects were drawn on the map: pixels of the "seen by 1/2/3+" colours (BGR) left of the panel
    mapped = img[:, :900].astype(np.int32)
    for name, rgb in (("seen by 1", (0x4A, 0xA3, 0xFF)), ("seen by 2", (0xB5, 0x7C, 0xFF)),
                      ("seen by 3", (0xFF, 0x7A, 0xB8))):
        bgr = np.array(rgb[::-1])
        n = int((np.abs(mapped - bgr).max(axis=2) < 30).sum())
        assert n > 30, f"{name}: {n} pixels"
    if os.environ.get("LIF_WRITE_DOCS") == "1":
        (REPO / "docs").mkdir(exist_ok=True)
        shutil.copyfile(shot, REPO / "docs" / "gcs_live.png")



@needs_chromium
def test_page_skips_malformed_items_without_breaking(tmp_path: Path) -> None:
    good = replay_snapshot(5, n_objects=2)
    snap = dict(good)
    snap["objects"] = [*good["objects"], {"id": 1, "x": "east", "y": 0, "l": 4, "w": 2}, {"id": 2}, 7]
    snap["uavs"] = [*good["uavs"], {"sysid": 9, "x": None, "y": 1.0}, {"sysid": 10, "x": 3.0, "y": 4.0, "link": "??"}]
    snap["gt"] = [{"x": 1.0}]
    snap["trails"] = {"100": [[0, 0], "bad", [1, 1]], "x": 5}
    snap["counters"] = {"accepted": 1, "weird": "n/a"}
    with LiveServer(max_stream_s=0.5) as srv:
        srv.publish(snap)
        r = run_chromium(["--virtual-time-budget=2000", "--dump-dom", srv.url], tmp_path / "p")
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r'<body data-objects="[^>]*>', r.stdout)
    assert m, r.stdout[:2000]
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', m.group(0)))
    assert (attrs["objects"], attrs["uavs"], attrs["gt"], attrs["trails"]) == ("2", "4", "0", "1"), attrs
    assert int(attrs["updates"]) >= 1 and "error" not in attrs, attrs


def test_static_dir_has_the_page() -> None:
    assert (STATIC_DIR / "index.html").is_file()
    with pytest.raises(RuntimeError, match="closed"):
        srv = LiveServer()
        srv.close()
        srv.start()
