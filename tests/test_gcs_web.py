"""The GCS live view (gcs/web.py + gcs/static/index.html): routes, SSE, slow clients, access (token, Host and
Origin checks, header timeouts, stream limits) and the page in real headless Chromium during a simulated
replay (3 UAVs moving, 10 tracked objects with trails, GT)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.web import (
    STATIC_DIR,
    LiveAccessError,
    LiveServer,
    empty_snapshot,
    encode_snapshot,
    read_token_file,
    write_token_file,
)
from lifcore.errors import LifError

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


def get(url: str, method: str = "GET", token: str | None = None,
        headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    """(status, headers, body) of one request; ``token`` goes as ``Authorization: Bearer``."""
    hdrs = dict(headers or {})
    if token is not None:
        hdrs["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url, method=method, headers=hdrs)
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def authed(srv: LiveServer, path: str, **headers: str) -> urllib.request.Request:
    """A request for ``path`` carrying the server's token (as a script would: ``Authorization: Bearer``)."""
    return urllib.request.Request(srv.url + path, headers={"Authorization": f"Bearer {srv.token}", **headers})


# ---- HTTP and SSE with urllib ------------------------------------------------------------------
def test_state_and_events_with_urllib(live: LiveServer) -> None:
    status, headers, body = get(live.url + "state", token=live.token)
    assert status == 200 and headers["Content-Type"].startswith("application/json")
    assert json.loads(body) == empty_snapshot()

    snap = replay_snapshot(3)
    assert live.publish(snap) == 1
    status, _, body = get(live.url + "state", token=live.token)
    assert json.loads(body) == json.loads(encode_snapshot(snap))
    assert json.loads(body)["objects"][0]["seen_by"] == [1]

    with urllib.request.urlopen(authed(live, "events"), timeout=5) as resp:
        assert resp.headers["Content-Type"].startswith("text/event-stream")
        first, _ = read_sse(resp, 1)            # on connect: the latest snapshot
        assert first[0]["t_us"] == snap["t_us"] and len(first[0]["objects"]) == 10
        live.publish(replay_snapshot(4))
        nxt, _ = read_sse(resp, 1)               # then every update
        assert nxt[0]["t_us"] == T0_US + 4 * 100_000
        _, comments = read_sse(resp, 1, max_lines=4)   # nothing published: a keep-alive comment within 0.3 s
        assert any(c.startswith(": keepalive") for c in comments)
        assert live.clients == 1
    status, _, body = get(live.url + "healthz", token=live.token)
    assert status == 200 and json.loads(body)["seq"] == 2


def test_routes_and_page_is_self_contained(live: LiveServer) -> None:
    status, headers, page = get(live.url, token=live.token)
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    html = page.decode("utf-8")
    assert "EventSource" in html and "<canvas" in html and 'data-objects="0"' in html
    # no network beyond the station: no absolute URLs in src/href/url()/fetch, no external scripts or styles
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html, re.I)
    assert not re.search(r"""url\(\s*["']?(https?:)?//|@import|fetch\(\s*["']https?:""", html, re.I)
    assert get(live.url + "index.html", token=live.token)[0] == 200
    assert get(live.url, method="HEAD", token=live.token)[2] == b""
    for bad in ("nope", "../web.py", "%2e%2e/web.py", "state/x", ".hidden.html"):
        assert get(live.url + bad, token=live.token)[0] == 404, bad
    assert get(live.url + "state?x=1", token=live.token)[0] == 200


def test_bad_snapshots_are_clear_errors_and_keep_the_state(live: LiveServer) -> None:
    live.publish({"t_us": T0_US, "uavs": [{"sysid": np.int64(2), "x": np.float32(1.5), "y": float("nan"),
                                            "heading_rad": 0.0}],
                  "trails": {"7": np.array([[0.0, 1.0], [2.0, 3.0]])}, "counters": {"accepted": np.int32(5)}})
    state = json.loads(get(live.url + "state", token=live.token)[2])
    assert state["uavs"][0] == {"sysid": 2, "x": 1.5, "y": None, "heading_rad": 0.0}
    assert state["trails"]["7"] == [[0.0, 1.0], [2.0, 3.0]] and state["objects"] == [] and state["gt"] == []
    for bad, msg in (("x", "must be a dict"), ({"uavs": 3}, "uavs must be a list"),
                     ({"trails": []}, "trails must be a dict"), ({"objects": [object()]}, "not JSON"),
                     ({"t_us": "now"}, "t_us")):
        with pytest.raises(TypeError, match=msg):
            live.publish(bad)  # type: ignore[arg-type]
    assert json.loads(get(live.url + "state", token=live.token)[2]) == state and live.seq == 1
    with pytest.raises(ValueError):
        LiveServer(keepalive_s=0)
    with pytest.raises(ValueError):
        LiveServer(port=70000)


def test_slow_client_drops_old_snapshots_and_never_blocks_the_station() -> None:
    srv = LiveServer(queue_size=4, write_timeout_s=1.0).start()
    try:
        sock = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.sendall(b"GET /events?token=%s HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n" % srv.token.encode())  # never read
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
        with urllib.request.urlopen(authed(srv, "events"), timeout=5) as resp:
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
        resp = urllib.request.urlopen(authed(srv, "events"), timeout=5)
        read_sse(resp, 1)
        assert get(srv.url + "events", token=srv.token)[0] == 503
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
        with urllib.request.urlopen(authed(srv, "events"), timeout=5) as resp:
            body = resp.read()  # the server ends the stream after max_stream_s
        assert time.monotonic() - t < 4.0
        assert b"retry: 1000" in body and body.count(b"\ndata: ") == 1


# ---- access: token, Host and Origin, header timeouts, stream limits ------------------------------
def raw(port: int, head: str, src: str = "127.0.0.1") -> socket.socket:
    """A loopback connection from ``src`` that has sent ``head`` (CRLFs added) and reads nothing yet."""
    sock = socket.socket()
    sock.settimeout(5)
    sock.bind((src, 0))
    sock.connect(("127.0.0.1", port))
    sock.sendall(head.replace("\n", "\r\n").encode("latin-1"))
    return sock


def status_line(sock: socket.socket) -> int:
    """The status code of the response on ``sock`` (reads its first line only)."""
    line = sock.makefile("rb").readline(200).decode("latin-1")
    m = re.match(r"HTTP/1\.[01] (\d{3}) ", line)
    assert m, f"no status line: {line!r}"
    return int(m.group(1))


def raw_status(port: int, head: str) -> int:
    with raw(port, head) as sock:
        return status_line(sock)


def test_without_the_token_everything_is_refused_with_it_page_api_and_stream_work(live: LiveServer) -> None:
    live.publish(replay_snapshot(2))
    for path in ("", "index.html", "state", "events", "healthz", "state?token=not-the-token-1234567"):
        status, headers, body = get(live.url + path)
        assert status == 401 and "Bearer" in headers["WWW-Authenticate"] and b"?token=" in body, path
        assert "Set-Cookie" not in headers
    assert get(live.url + "state", headers={"Cookie": f"{live.cookie_name}=not-the-token-1234567"})[0] == 401
    assert get(live.url + "state", token="not-the-token-1234567")[0] == 401
    assert get(live.url + "state", headers={"Cookie": f"lif_gcs_1={live.token}"})[0] == 401  # another port's cookie
    # the printed URL: the page, and the token as a cookie that the page's own requests carry from then on
    status, headers, page = get(live.page_url)
    assert status == 200 and b"EventSource" in page
    cookie = headers["Set-Cookie"]
    assert cookie.startswith(f"{live.cookie_name}={live.token};"), cookie
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and "Path=/" in cookie
    assert "frame-ancestors 'none'" in headers["Content-Security-Policy"]
    jar = {"Cookie": "other=1; " + cookie.split(";")[0]}
    status, headers, body = get(live.url + "state", headers=jar)
    assert status == 200 and json.loads(body)["t_us"] == T0_US + 200_000 and "Set-Cookie" not in headers
    with urllib.request.urlopen(urllib.request.Request(live.url + "events", headers=jar), timeout=5) as resp:
        assert resp.status == 200
        ev, _ = read_sse(resp, 1)
    assert ev[0]["t_us"] == T0_US + 200_000
    # a stale cookie from an earlier run beside the new URL: the URL wins and replaces the cookie
    status, headers, _ = get(live.page_url, headers={"Cookie": f"{live.cookie_name}=stale-token-of-a-past-run"})
    assert status == 200 and live.token in headers["Set-Cookie"]
    assert get(live.url + "healthz", token=live.token)[0] == 200     # scripts: Authorization: Bearer
    assert live.refused["token"] >= 8


def test_wrong_host_and_cross_origin_requests_are_refused(live: LiveServer) -> None:
    t, port = live.token, live.port
    # DNS rebinding: a hostile name resolved to 127.0.0.1 sends its own name as Host, even with the right port
    for host in ("evil.example", f"evil.example:{port}", "127.0.0.1.evil.example", "localhost.evil.example",
                 "10.0.0.1", "[::2]", "127.0.0.1:x", ""):
        assert raw_status(port, f"GET /state?token={t} HTTP/1.1\nHost: {host}\n\n") in (400, 403), host
    assert raw_status(port, f"GET /state?token={t} HTTP/1.0\n\n") == 400                     # no Host
    assert raw_status(port, f"GET /state?token={t} HTTP/1.1\nHost: 127.0.0.1\nHost: evil\n\n") == 400
    # loopback names on any port (an SSH tunnel's local port differs), any case, a trailing dot
    for host in (f"127.0.0.1:{port}", "localhost:9000", "LOCALHOST", "localhost.", "[::1]:8080", "127.0.0.1"):
        assert raw_status(port, f"GET /state?token={t} HTTP/1.1\nHost: {host}\n\n") == 200, host
    # Origin: another site's page may neither read the state nor hold a stream, token or not
    host = f"127.0.0.1:{port}"
    for origin in ("http://evil.example", f"http://localhost:{port}", "null", f"http://{host}/x", "file://"):
        for path in ("/events", "/state"):
            head = f"GET {path}?token={t} HTTP/1.1\nHost: {host}\nOrigin: {origin}\n\n"
            assert raw_status(port, head) == 403, (origin, path)
    with raw(port, f"GET /events?token={t} HTTP/1.1\nHost: {host}\nOrigin: http://{host}\n\n") as sock:
        assert status_line(sock) == 200                                                    # same origin
    assert raw_status(port, f"POST /state?token={t} HTTP/1.1\nHost: {host}\nContent-Length: 0\n\n") == 405
    assert live.refused["host"] >= 6 and live.refused["origin"] == 10
    # behind a reverse proxy: its public name is allowed explicitly, nothing else is
    with LiveServer(allowed_hosts=["gcs.example.org"]) as srv:
        for host, want in (("gcs.example.org", 200), ("gcs.example.org:443", 200), ("other.example.org", 403)):
            assert raw_status(srv.port, f"GET /state?token={srv.token} HTTP/1.1\nHost: {host}\n\n") == want, host
        head = (f"GET /events?token={srv.token} HTTP/1.1\nHost: gcs.example.org\n"
                "Origin: https://gcs.example.org\n\n")
        with raw(srv.port, head) as sock:
            assert status_line(sock) == 200


def test_untokened_stream_attempts_never_block_the_operator_stream() -> None:
    with LiveServer(keepalive_s=0.3) as srv:            # the default limits: 16 streams, 8 per address
        srv.publish(replay_snapshot(1))
        junk = [raw(srv.port, "GET /events HTTP/1.1\nHost: 127.0.0.1\n\n") for _ in range(20)]  # kept open
        try:
            statuses = [status_line(s) for s in junk]
            with urllib.request.urlopen(authed(srv, "events"), timeout=5) as resp:      # the operator
                assert resp.status == 200
                ev, _ = read_sse(resp, 1)
                assert ev[0]["t_us"] == T0_US + 100_000 and srv.clients == 1
            assert statuses == [401] * 20 and srv.refused["token"] == 20      # junk got no slot, no thread
        finally:
            for s in junk:
                s.close()


def test_streams_are_capped_per_client_address_and_in_all() -> None:
    with LiveServer(max_clients=3, max_streams_per_client=2, keepalive_s=0.2) as srv:
        head = f"GET /events?token={srv.token} HTTP/1.1\nHost: 127.0.0.1\n\n"
        a = [raw(srv.port, head) for _ in range(3)]
        assert [status_line(s) for s in a] == [200, 200, 503]       # 2 per address
        b = [raw(srv.port, head, src="127.0.0.2") for _ in range(2)]
        assert [status_line(s) for s in b] == [200, 503]            # 3 in all
        a[0].close()                                                 # a stream ends: its slot is free again
        t_end = time.monotonic() + 5
        while srv.clients > 2 and time.monotonic() < t_end:
            time.sleep(0.05)
        with raw(srv.port, head, src="127.0.0.2") as s:
            assert status_line(s) == 200
        for s in a + b:
            s.close()
        assert srv.refused["busy"] == 2


def test_idle_connections_cost_no_threads_and_are_closed_after_the_header_timeout() -> None:
    with LiveServer(header_timeout_s=1.0) as srv:
        base = threading.active_count()
        t0 = time.monotonic()
        idle = [socket.create_connection(("127.0.0.1", srv.port), timeout=5) for _ in range(200)]
        slow = socket.create_connection(("127.0.0.1", srv.port), timeout=5)   # sends a byte at a time, never done
        slow.sendall(b"GET / HTTP/1.1\r\n")
        try:
            time.sleep(0.3)
            assert threading.active_count() <= base + 1, threading.active_count() - base
            assert get(srv.url + "state", token=srv.token)[0] == 200      # the operator is served meanwhile
            sel = selectors.DefaultSelector()
            for s in [*idle, slow]:
                sel.register(s, selectors.EVENT_READ)
            still_open = {*idle, slow}
            closed_at: dict[socket.socket, float] = {}
            t_end = time.monotonic() + 6.0
            while still_open and time.monotonic() < t_end:
                if slow in still_open:
                    with contextlib.suppress(OSError):
                        slow.sendall(b"X")
                for key, _ in sel.select(0.1):
                    s = key.fileobj
                    try:
                        data = s.recv(1)  # type: ignore[union-attr]
                    except OSError:
                        data = b""
                    if not data:
                        closed_at[s] = time.monotonic() - t0  # type: ignore[index]
                        still_open.discard(s)  # type: ignore[arg-type]
                        sel.unregister(s)
            sel.close()
            assert not still_open, f"{len(still_open)} connections still open after 6 s"
            assert 0.8 < min(closed_at.values()) and max(closed_at.values()) < 4.0, (min(closed_at.values()),
                                                                                     max(closed_at.values()))
            assert srv.refused["timeout"] == 201 and srv.refused["evicted"] == 0
            assert threading.active_count() <= base + 1
        finally:
            for s in [*idle, slow]:
                s.close()


def test_over_max_pending_the_oldest_idle_connection_goes_first() -> None:
    with LiveServer(max_pending=8, header_timeout_s=30.0) as srv:
        idle = [socket.create_connection(("127.0.0.1", srv.port), timeout=5) for _ in range(12)]
        try:
            assert get(srv.url + "state", token=srv.token)[0] == 200      # a fresh request still gets through
            for s in idle[:5]:  # 12 idle + 1 request over 8 places: the 5 oldest were closed
                assert s.recv(1) == b""
            t_end = time.monotonic() + 5
            while srv.refused["evicted"] < 5 and time.monotonic() < t_end:
                time.sleep(0.02)
            assert srv.refused["evicted"] == 5
        finally:
            for s in idle:
                s.close()


def test_token_files_and_bad_tokens(tmp_path: Path) -> None:
    f = tmp_path / "live.token"
    token = write_token_file(f)
    assert read_token_file(f) == token and (f.stat().st_mode & 0o777) == 0o600
    with pytest.raises(LiveAccessError, match="cannot create"):
        write_token_file(f)                               # never replaces a file
    assert LiveServer(token=token).token == token
    f.chmod(0o644)
    with pytest.raises(LiveAccessError, match="chmod 600"):
        read_token_file(f)
    f.write_text("short\n")
    f.chmod(0o600)
    with pytest.raises(LiveAccessError, match="16 to 256"):
        read_token_file(f)
    with pytest.raises(LiveAccessError, match="does not exist"):
        read_token_file(tmp_path / "nope")
    for bad in ("short", "x" * 15, "has space in it 123", "semi;colon-in-it-1234"):
        with pytest.raises(LiveAccessError):
            LiveServer(token=bad)
    assert issubclass(LiveAccessError, LifError) and issubclass(LiveAccessError, ValueError)
    assert LiveServer().token != LiveServer().token
    with pytest.raises(ValueError, match="allowed_hosts"):
        LiveServer(allowed_hosts=["bad host:x"])


def test_lif_gcs_run_serves_the_page_only_with_its_token(tmp_path: Path) -> None:
    from lifcore.mavlink.secure_link import generate_key_file

    key = tmp_path / "swarm.key"
    generate_key_file(key)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        http_port = s.getsockname()[1]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        udp_port = s.getsockname()[1]
    token_file = tmp_path / "live.token"
    cmd = [sys.executable, "-m", "lif", "gcs", "run", "--listen", f"udpin:127.0.0.1:{udp_port}", "--key", str(key),
           "--db", str(tmp_path / "gcs.sqlite"), "--http-port", str(http_port), "--duration", "60",
           "--http-token-file", str(token_file)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        line = ""
        t_end = time.monotonic() + 60
        while "live page at" not in line and time.monotonic() < t_end and proc.poll() is None:
            line = proc.stderr.readline()  # type: ignore[union-attr]
        assert "live page at" in line, line
        token = read_token_file(token_file)              # created (0600) because it did not exist
        assert token not in line and str(token_file) in line
        base = f"http://127.0.0.1:{http_port}/"
        assert get(base + "state")[0] == 401
        assert get(f"{base}?token={token}")[0] == 200 and get(base + "state", token=token)[0] == 200
    finally:
        proc.terminate()
        try:
            proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()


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
        r = run_chromium(["--virtual-time-budget=4000", "--dump-dom", srv.page_url], tmp_path / "p1")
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
        r = run_chromium(["--virtual-time-budget=4000", f"--screenshot={shot}", srv.page_url], tmp_path / "p2")
        assert r.returncode == 0, r.stderr[-2000:]
        # without the token (the bare URL, a fresh profile: no cookie) the browser gets the 401 text, no page
        r = run_chromium(["--virtual-time-budget=1000", "--dump-dom", srv.url], tmp_path / "p3")
        assert r.returncode == 0 and "data-objects" not in r.stdout and "401 Unauthorized" in r.stdout, r.stdout[:500]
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
        r = run_chromium(["--virtual-time-budget=2000", "--dump-dom", srv.page_url], tmp_path / "p")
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
