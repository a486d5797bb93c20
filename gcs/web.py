"""The ground station's live view: a local web page updated by server-sent events (SSE).

:class:`LiveServer` is a stdlib :class:`~http.server.ThreadingHTTPServer` running in a
daemon thread. The station calls :meth:`LiveServer.publish` with a snapshot after every
aggregated frame (thread-safe, never blocks on a client); browsers load the page and get
every new snapshot pushed over ``/events``.

Routes (GET and HEAD only):

- ``/`` (``/index.html``): the page, ``gcs/static/index.html`` (self-contained, no network).
- ``/state``: the latest snapshot as JSON (an empty snapshot before the first publish).
- ``/events``: ``text/event-stream``; on connect the latest snapshot, then one
  ``id: <seq>\\ndata: <json>\\n\\n`` event per update and a ``: keepalive`` comment every
  ``keepalive_s`` (2 s). Each client has a bounded queue (``queue_size`` snapshots): a slow
  client loses the *oldest* snapshots (each snapshot is the full picture, so it only skips
  frames), a client that stops reading is dropped after ``write_timeout_s``, and a stream
  is closed after ``max_stream_s`` (the browser's EventSource reconnects by itself,
  ``retry: 1000`` ms). At most ``max_clients`` streams at once (503 beyond).
- ``/healthz``: ``{"ok": true, "clients": n, "seq": n}``.

Snapshot schema (what the station fills; world frame = local ENU metres around ``origin``,
x east, y north, yaw/heading counter-clockwise from +x in radians)::

    {
      "t_us": int,                          # capture time of the frame, Unix microseconds
      "origin": {"lat": deg, "lon": deg},   # geodetic origin of the world frame
      "uavs": [{"sysid": int, "x": m, "y": m, "heading_rad": rad,
                "link": "ok" | "stale" | "lost",
                "msg_rate_hz": float, "bytes_per_s": float, "loss_pct": float,
                "latency_ms": float,        # node latency (capture -> message sent)
                "frames": int, "peers": int}],
      "objects": [{"id": int, "x": m, "y": m, "l": m, "w": m, "yaw": rad, "score": 0..1,
                   "seen_by": [sysid, ...]}],          # aggregated (merged) boxes
      "trails": {"<id>": [[x, y], ...]},    # recent centres of each track, oldest first
      "gt": [{"x": m, "y": m, "l": m, "w": m, "yaw": rad}],   # ground truth (replays), may be []
      "counters": {"accepted": n, "rejected": n, ...}         # any name -> number
    }

Missing top-level keys are filled with empty defaults; numpy scalars and arrays are
accepted; non-finite floats (NaN, inf) become ``null``. The page skips malformed items.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
from collections import deque
from collections.abc import Mapping
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

STATIC_DIR = Path(__file__).resolve().parent / "static"

_LIST_KEYS = ("uavs", "objects", "gt")
_DICT_KEYS = ("origin", "trails", "counters")
_CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".svg": "image/svg+xml",
}


def empty_snapshot() -> dict[str, Any]:
    """A snapshot with nothing in it (``t_us`` is ``None``): what ``/state`` serves before the first publish."""
    return {"t_us": None, "origin": {}, "uavs": [], "objects": [], "trails": {}, "gt": [], "counters": {}}


def _plain(value: Any, path: str) -> Any:
    """``value`` as plain JSON types: numpy -> Python, tuples -> lists, non-finite floats -> None."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), path)
    if isinstance(value, np.generic):
        return _plain(value.item(), path)
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _plain(v, f"{path}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{path}[{i}]") for i, v in enumerate(value)]
    raise TypeError(f"snapshot{path}: {type(value).__name__} is not JSON-serialisable")


def encode_snapshot(snapshot: Mapping[str, Any]) -> bytes:
    """Check and normalise a snapshot (schema in the module docstring) and encode it as compact UTF-8 JSON.

    Raises ``TypeError`` for a non-mapping, a wrongly typed top-level field or a value JSON cannot hold.
    """
    if not isinstance(snapshot, Mapping):
        raise TypeError(f"snapshot must be a dict, got {type(snapshot).__name__}")
    snap = _plain(snapshot, "")
    full = empty_snapshot()
    full.update(snap)
    for key in _LIST_KEYS:
        if not isinstance(full[key], list):
            raise TypeError(f"snapshot.{key} must be a list, got {type(full[key]).__name__}")
    for key in _DICT_KEYS:
        if not isinstance(full[key], dict):
            raise TypeError(f"snapshot.{key} must be a dict, got {type(full[key]).__name__}")
    t_us = full["t_us"]
    if t_us is not None and (isinstance(t_us, bool) or not isinstance(t_us, (int, float))):
        raise TypeError(f"snapshot.t_us must be an int (Unix us), got {type(t_us).__name__}")
    return json.dumps(full, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")


class _Client:
    """One SSE stream: a bounded queue of (seq, encoded snapshot), oldest dropped when full."""

    def __init__(self, queue_size: int) -> None:
        self.queue: deque[tuple[int, bytes]] = deque(maxlen=queue_size)
        self.dropped = 0


class LiveServer:
    """The live-view HTTP server (page, ``/state``, ``/events``) in a background daemon thread.

    ``LiveServer(port=0).start()`` binds a free port; ``.url`` is then ``http://host:port/``.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        keepalive_s: float = 2.0,
        queue_size: int = 8,
        max_clients: int = 16,
        write_timeout_s: float = 10.0,
        max_stream_s: float = 300.0,
        static_dir: Path | str | None = None,
    ) -> None:
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port {port} is outside 0..65535")
        for name, v in (("keepalive_s", keepalive_s), ("write_timeout_s", write_timeout_s),
                        ("max_stream_s", max_stream_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v}")
        if queue_size < 1 or max_clients < 1:
            raise ValueError(f"queue_size ({queue_size}) and max_clients ({max_clients}) must be >= 1")
        self.host = host
        self.port = int(port)
        self.keepalive_s = float(keepalive_s)
        self.queue_size = int(queue_size)
        self.max_clients = int(max_clients)
        self.write_timeout_s = float(write_timeout_s)
        self.max_stream_s = float(max_stream_s)
        self.static_dir = Path(static_dir) if static_dir is not None else STATIC_DIR
        if not (self.static_dir / "index.html").is_file():
            raise FileNotFoundError(f"live page {self.static_dir / 'index.html'} is missing")
        self._cond = threading.Condition()
        self._clients: set[_Client] = set()
        self._latest: bytes = encode_snapshot(empty_snapshot())
        self._seq = 0
        self._closing = threading.Event()
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self.dropped = 0  # snapshots dropped from slow clients' queues, all clients together

    # ---- lifecycle -------------------------------------------------------------------------
    def start(self) -> LiveServer:
        """Bind and serve in a daemon thread; returns self. Raises ``OSError`` if the port cannot be bound."""
        if self._httpd is not None:
            raise RuntimeError("LiveServer already started")
        if self._closing.is_set():
            raise RuntimeError("LiveServer was closed; make a new one")
        handler = type("_BoundHandler", (_Handler,), {"live": self})
        httpd = ThreadingHTTPServer((self.host, self.port), handler)
        httpd.daemon_threads = True
        self._httpd = httpd
        self.port = int(httpd.server_address[1])
        self._thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name=f"gcs-live:{self.port}", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop serving: end every stream, shut the server down and join its thread (bounded by timeout_s)."""
        self._closing.set()
        with self._cond:
            self._cond.notify_all()
        httpd, self._httpd = self._httpd, None
        if httpd is None:
            return
        httpd.shutdown()
        httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout_s)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._clients and time.monotonic() < deadline:
                self._cond.wait(0.05)

    def __enter__(self) -> LiveServer:
        return self.start() if self._httpd is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def url(self) -> str:
        """``http://host:port/`` (after :meth:`start`; with ``port=0`` the bound port)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    @property
    def clients(self) -> int:
        """Number of open ``/events`` streams."""
        with self._cond:
            return len(self._clients)

    @property
    def seq(self) -> int:
        """Number of snapshots published so far."""
        return self._seq

    # ---- station side ----------------------------------------------------------------------
    def publish(self, snapshot: Mapping[str, Any]) -> int:
        """Make ``snapshot`` the latest state and queue it for every stream; returns its sequence number.

        Thread-safe and non-blocking (encoding happens in the caller's thread, clients' sockets are
        written by their own threads). Raises ``TypeError`` for a malformed snapshot, leaving the
        previous state in place.
        """
        data = encode_snapshot(snapshot)
        with self._cond:
            self._seq += 1
            self._latest = data
            for c in self._clients:
                if len(c.queue) == c.queue.maxlen:
                    c.dropped += 1
                    self.dropped += 1
                c.queue.append((self._seq, data))
            self._cond.notify_all()
            return self._seq

    def latest_json(self) -> bytes:
        """The latest snapshot as encoded JSON."""
        with self._cond:
            return self._latest

    # ---- handler side ----------------------------------------------------------------------
    def _register(self) -> _Client | None:
        with self._cond:
            if self._closing.is_set() or len(self._clients) >= self.max_clients:
                return None
            c = _Client(self.queue_size)
            c.queue.append((self._seq, self._latest))
            self._clients.add(c)
            return c

    def _unregister(self, c: _Client) -> None:
        with self._cond:
            self._clients.discard(c)
            self._cond.notify_all()

    def _next(self, c: _Client, wait_s: float) -> list[tuple[int, bytes]]:
        """Everything queued for ``c``, waiting at most ``wait_s`` for something to arrive."""
        with self._cond:
            if not c.queue and not self._closing.is_set():
                self._cond.wait(max(0.0, wait_s))
            items = list(c.queue)
            c.queue.clear()
            return items


class _Handler(BaseHTTPRequestHandler):
    """Routes of the live view; ``live`` is bound to the owning :class:`LiveServer`."""

    live: LiveServer
    server_version = "LIF-GCS"
    protocol_version = "HTTP/1.0"

    def log_message(self, format: str, *args: Any) -> None:
        """Quiet: the station's console is not an access log."""

    def do_HEAD(self) -> None:
        self._route(head=True)

    def do_GET(self) -> None:
        self._route(head=False)

    def _route(self, head: bool) -> None:
        try:
            path = urlsplit(self.path).path
            if path == "/events":
                if head:
                    self._send(HTTPStatus.OK, b"", "text/event-stream")
                else:
                    self._stream()
            elif path == "/state":
                self._send(HTTPStatus.OK, self.live.latest_json(), "application/json", head=head)
            elif path == "/healthz":
                body = json.dumps({"ok": True, "clients": self.live.clients, "seq": self.live.seq}).encode()
                self._send(HTTPStatus.OK, body, "application/json", head=head)
            else:
                name = "index.html" if path in ("/", "") else path.lstrip("/")
                f = self.live.static_dir / name
                ok = ("/" not in name and "\\" not in name and not name.startswith(".")
                      and f.suffix in _CONTENT_TYPES and f.is_file())
                if not ok:
                    self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8", head=head)
                    return
                self._send(HTTPStatus.OK, f.read_bytes(), _CONTENT_TYPES[f.suffix], head=head)
        except OSError:  # broken pipe, connection reset, socket timeout
            pass  # the client went away: nothing to tell it

    def _send(self, status: HTTPStatus, body: bytes, ctype: str, head: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _stream(self) -> None:
        live = self.live
        client = live._register()
        if client is None:
            self._send(HTTPStatus.SERVICE_UNAVAILABLE, b"too many live clients\n", "text/plain; charset=utf-8")
            return
        try:
            self.connection.settimeout(live.write_timeout_s)
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream; charset=utf-8")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Accel-Buffering", "no")
            self.end_headers()
            self.wfile.write(b"retry: 1000\n\n")
            self.wfile.flush()
            t_end = time.monotonic() + live.max_stream_s
            next_ka = time.monotonic() + live.keepalive_s
            while not live._closing.is_set():
                now = time.monotonic()
                if now >= t_end:
                    break
                items = live._next(client, min(next_ka, t_end) - now)
                if items:
                    out = b"".join(b"id: %d\ndata: %s\n\n" % (seq, data) for seq, data in items)
                    self.wfile.write(out)
                    self.wfile.flush()
                    next_ka = time.monotonic() + live.keepalive_s
                elif time.monotonic() >= next_ka:
                    self.wfile.write(b": keepalive %d\n\n" % int(time.time()))
                    self.wfile.flush()
                    next_ka = time.monotonic() + live.keepalive_s
        except OSError:  # broken pipe, connection reset, socket timeout
            pass  # a client that left or stopped reading: drop it, never bother the station
        finally:
            live._unregister(client)
            with contextlib.suppress(OSError):
                self.connection.settimeout(1.0)


CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--window-size=1280,800", "--no-first-run")


def chromium_capture(url: str, profile_dir: Path, screenshot: Path | None = None, budget_ms: int = 4000,
                     timeout_s: float = 60.0) -> dict[str, Any]:
    """Load the live page in headless Chromium: what it drew (the body's data-* counts) and a screenshot.

    Returns {"objects", "uavs", "gt", "updates"} (ints; missing ones absent) and "screenshot" when
    written. Raises RuntimeError if Chromium is missing or does not finish within ``timeout_s``.
    """
    import re
    import signal
    import subprocess

    if not CHROMIUM.exists():
        raise RuntimeError(f"{CHROMIUM} is not installed (Debian: apt-get install chromium)")
    out: dict[str, Any] = {}
    runs = [["--dump-dom"]] + ([[f"--screenshot={screenshot}"]] if screenshot is not None else [])
    for k, extra in enumerate(runs):
        cmd = [str(CHROMIUM), *CHROMIUM_FLAGS, f"--user-data-dir={profile_dir / str(k)}",
               f"--virtual-time-budget={budget_ms}", *extra, url]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        try:
            dom, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise RuntimeError(f"chromium did not finish within {timeout_s:g} s on {url}") from None
        if k == 0:
            body = re.search(r"<body([^>]*)>", dom or "")
            for name in ("objects", "uavs", "gt", "updates"):
                m = re.search(rf'data-{name}="(\d+)"', body.group(1)) if body else None
                if m:
                    out[name] = int(m.group(1))
    if screenshot is not None and screenshot.is_file():
        out["screenshot"] = str(screenshot)
    return out
