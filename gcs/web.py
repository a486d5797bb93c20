"""The ground station's live view: a local web page updated by server-sent events (SSE).

:class:`LiveServer` serves the page from background daemon threads. The station calls
:meth:`LiveServer.publish` with a snapshot after every aggregated frame (thread-safe, never
blocks on a client); browsers load the page and get every new snapshot pushed over ``/events``.

Routes (GET and HEAD only; anything else 405):

- ``/`` (``/index.html``): the page, ``gcs/static/index.html`` (self-contained, no network).
- ``/state``: the latest snapshot as JSON (an empty snapshot before the first publish).
- ``/events``: ``text/event-stream``; on connect the latest snapshot, then one
  ``id: <seq>\\ndata: <json>\\n\\n`` event per update and a ``: keepalive`` comment every
  ``keepalive_s`` (2 s). Each client has a bounded queue (``queue_size`` snapshots): a slow
  client loses the *oldest* snapshots (each snapshot is the full picture, so it only skips
  frames), a client that stops reading is dropped after ``write_timeout_s``, and a stream
  is closed after ``max_stream_s`` (the browser's EventSource reconnects by itself,
  ``retry: 1000`` ms). At most ``max_streams_per_client`` streams per client address and
  ``max_clients`` in all (503 beyond).
- ``/healthz``: ``{"ok": true, "clients": n, "seq": n, "refused": {...}}``.

Access (every route; checked in this order, before any thread is spent on the request):

1. **Request head within** ``header_timeout_s`` (5 s): one thread reads every connection's
   request head with a selector, so idle or trickling connections cost a file descriptor, not a
   thread, and are closed at the deadline; beyond ``max_pending`` (256) the oldest is closed.
2. **Host** must be one of the bound host, ``localhost``, ``127.0.0.1``, ``[::1]`` or an
   ``allowed_hosts`` name (any port: an SSH tunnel changes it); with a wildcard bind any IP
   literal too. This stops DNS rebinding (a hostile site's name pointed at 127.0.0.1): 403.
3. **Origin**, when sent, must be the same origin as Host (no cross-site page may read
   the state or hold a stream): 403.
4. **Token** (``token``, generated when not given; :attr:`LiveServer.page_url` carries it):
   ``?token=`` (which also sets the cookie ``lif_gcs_<port>``, HttpOnly, SameSite=Strict, so the
   page's own fetch and EventSource carry it), that cookie, or ``Authorization: Bearer``: 401
   without it. Refusals are answered from the reading thread, so requests without the token
   never hold a thread or a stream slot.

The token keeps other local users and web pages off the page; it is not encryption: over plain
HTTP anyone who can see the traffic sees it (expose the page through an SSH tunnel or a TLS
reverse proxy: README, live page, "Who may see it").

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

import hmac
import http.client
import io
import ipaddress
import json
import math
import os
import queue
import re
import secrets
import selectors
import socket
import stat
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from email.message import Message
from http import HTTPStatus
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import numpy as np

from lifcore.errors import LifError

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



# ---- access token ------------------------------------------------------------------------------
_TOKEN_RE = re.compile(r"[A-Za-z0-9._~-]{16,256}")   # URL- and cookie-safe, so it travels unescaped
_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
_WILDCARDS = frozenset({"", "0.0.0.0", "::"})
MAX_HEAD_BYTES = 16384   # request line + headers; a browser's are well under 2 KiB
_HEAD_END = re.compile(rb"\r?\n\r?\n")


class LiveAccessError(LifError, ValueError):
    """A bad access token or token file for the live page."""


def new_token() -> str:
    """A fresh random access token (32 URL-safe characters, 192 bits)."""
    return secrets.token_urlsafe(24)


def check_token(token: str) -> str:
    """``token`` if it is 16..256 characters of ``A-Z a-z 0-9 . _ ~ -``; raises :class:`LiveAccessError`."""
    if not isinstance(token, str) or not _TOKEN_RE.fullmatch(token):
        raise LiveAccessError("the live page's token must be 16 to 256 characters of A-Z a-z 0-9 . _ ~ - "
                              "(make one with: python -c 'import secrets; print(secrets.token_urlsafe(24))')")
    return token


def write_token_file(path: str | os.PathLike[str]) -> str:
    """Write a fresh token to ``path`` (mode 0600 from the start, never replacing a file); returns it."""
    token = new_token()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise LiveAccessError(f"cannot create the token file {path}: {exc.strerror}") from None
    try:
        os.fchmod(fd, 0o600)  # O_CREAT's mode is filtered by the umask; be explicit
        os.write(fd, token.encode() + b"\n")
    finally:
        os.close(fd)
    return token


def read_token_file(path: str | os.PathLike[str]) -> str:
    """The token in ``path`` (one line). Raises :class:`LiveAccessError` if it is missing, not a regular
    file, readable by group or others (like the signing key: ``chmod 600 FILE``), or not a valid token."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise LiveAccessError(f"token file {p} does not exist") from None
    if not stat.S_ISREG(st.st_mode):
        raise LiveAccessError(f"token file {p} is not a regular file")
    if st.st_mode & 0o077:
        raise LiveAccessError(f"token file {p} has mode {stat.S_IMODE(st.st_mode):04o}: group/others may "
                              f"access it; run `chmod 600 {p}`")
    try:
        return check_token(p.read_text(encoding="ascii").strip())
    except (UnicodeDecodeError, LiveAccessError):
        raise LiveAccessError(f"token file {p}: expected one line of 16 to 256 characters of "
                              "A-Z a-z 0-9 . _ ~ -") from None


def _split_host(value: str) -> tuple[str, int | None] | None:
    """``name[:port]`` / ``[v6][:port]`` -> (lower-case name, no brackets or trailing dot; port); None if malformed."""
    value = value.strip().lower()
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        name, rest = value[1:end], value[end + 1:]
    else:
        name, sep, port = value.partition(":")
        rest = sep + port
    port_n = None
    if rest:
        if not (rest.startswith(":") and rest[1:].isdigit() and len(rest) <= 6):
            return None
        port_n = int(rest[1:])
    name = name.rstrip(".")
    return (name, port_n) if name else None


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


# ---- requests ----------------------------------------------------------------------------------
class _RefusedError(Exception):
    """A request answered with an error status before any route runs."""

    def __init__(self, status: HTTPStatus, reason: str, message: str, headers: tuple[tuple[str, str], ...] = ()):
        super().__init__(message)
        self.status, self.reason, self.message, self.headers = status, reason, message, headers


@dataclass
class _Request:
    method: str
    path: str
    query: dict[str, list[str]]
    headers: Message
    addr: str
    set_cookie: bool = False  # the token came in the URL: hand it to the browser as a cookie


def _parse_head(head: bytes, addr: str) -> _Request:
    """The request line and headers of ``head`` (everything up to and including the blank line)."""
    first, _, rest = head.partition(b"\n")
    words = first.decode("iso-8859-1").rstrip("\r").split()
    if len(words) != 3 or not re.fullmatch(r"HTTP/1\.[01]", words[2]) or not words[1].startswith("/"):
        raise _RefusedError(HTTPStatus.BAD_REQUEST, "bad_request", "malformed request line")
    try:
        headers = http.client.parse_headers(io.BytesIO(rest))
    except (http.client.HTTPException, ValueError) as exc:
        raise _RefusedError(HTTPStatus.BAD_REQUEST, "bad_request", f"malformed headers ({exc})") from None
    # origin-form only; partition, not urlsplit, so "//x/state" is a path, not a host
    target = words[1].partition("#")[0]
    path, _, query = target.partition("?")
    return _Request(words[0], path, parse_qs(query, keep_blank_values=True), headers, addr)


def _response(status: HTTPStatus, body: bytes, ctype: str, head_only: bool = False,
              extra: Iterable[tuple[str, str]] = ()) -> bytes:
    lines = [f"HTTP/1.0 {status.value} {status.phrase}", "Server: LIF-GCS", f"Content-Type: {ctype}",
             f"Content-Length: {len(body)}", "Cache-Control: no-store", "Connection: close",
             "X-Content-Type-Options: nosniff", "Referrer-Policy: no-referrer", *(f"{k}: {v}" for k, v in extra)]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + (b"" if head_only else body)


# The page is inline script and style and talks only to its own origin; nobody may frame it (clickjacking).
_PAGE_HEADERS = (("Content-Security-Policy", "default-src 'none'; script-src 'unsafe-inline'; "
                  "style-src 'unsafe-inline'; connect-src 'self'; img-src 'self' data:; base-uri 'none'; "
                  "form-action 'none'; frame-ancestors 'none'"), ("X-Frame-Options", "DENY"))


@dataclass
class _Pending:
    """A connection whose request head is not complete yet."""

    addr: str
    deadline: float
    buf: bytearray = field(default_factory=bytearray)


class _Client:
    """One SSE stream: a bounded queue of (seq, encoded snapshot), oldest dropped when full."""

    def __init__(self, queue_size: int, addr: str) -> None:
        self.queue: deque[tuple[int, bytes]] = deque(maxlen=queue_size)
        self.addr = addr
        self.dropped = 0


class LiveServer:
    """The live-view HTTP server (page, ``/state``, ``/events``) in background daemon threads.

    ``LiveServer(port=0).start()`` binds a free port; ``.url`` is then ``http://host:port/`` and
    ``.page_url`` the same with ``?token=...`` (what to open). Threads: one reads every connection's
    request head, ``workers`` answer page and API requests, one per open stream (at most ``max_clients``).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        token: str | None = None,
        allowed_hosts: Iterable[str] = (),
        keepalive_s: float = 2.0,
        queue_size: int = 8,
        max_clients: int = 16,
        max_streams_per_client: int = 8,
        write_timeout_s: float = 10.0,
        max_stream_s: float = 300.0,
        header_timeout_s: float = 5.0,
        max_pending: int = 256,
        workers: int = 4,
        static_dir: Path | str | None = None,
    ) -> None:
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port {port} is outside 0..65535")
        for name, v in (("keepalive_s", keepalive_s), ("write_timeout_s", write_timeout_s),
                        ("max_stream_s", max_stream_s), ("header_timeout_s", header_timeout_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v}")
        for name, n in (("queue_size", queue_size), ("max_clients", max_clients),
                        ("max_streams_per_client", max_streams_per_client), ("max_pending", max_pending),
                        ("workers", workers)):
            if n < 1:
                raise ValueError(f"{name} must be >= 1, got {n}")
        self.host = host
        self.port = int(port)
        self.token = check_token(token) if token is not None else new_token()
        hosts = list(allowed_hosts)
        names = [_split_host(a) for a in hosts]
        if None in names:
            raise ValueError(f"allowed_hosts {hosts!r}: each must be a host name or address")
        self.allowed_hosts = frozenset(n[0] for n in names if n is not None)  # names; any port
        self.keepalive_s = float(keepalive_s)
        self.queue_size = int(queue_size)
        self.max_clients = int(max_clients)
        self.max_streams_per_client = int(max_streams_per_client)
        self.write_timeout_s = float(write_timeout_s)
        self.max_stream_s = float(max_stream_s)
        self.header_timeout_s = float(header_timeout_s)
        self.max_pending = int(max_pending)
        self.workers = int(workers)
        self.static_dir = Path(static_dir) if static_dir is not None else STATIC_DIR
        if not (self.static_dir / "index.html").is_file():
            raise FileNotFoundError(f"live page {self.static_dir / 'index.html'} is missing")
        self._token_b = self.token.encode()
        self._cond = threading.Condition()
        self._clients: set[_Client] = set()
        self._latest: bytes = encode_snapshot(empty_snapshot())
        self._seq = 0
        self._closing = threading.Event()
        self._lsock: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        # complete, admitted page/API requests waiting for a worker; bounded so a flood costs memory only so far
        self._jobs: queue.Queue[tuple[socket.socket, _Request]] = queue.Queue(maxsize=4 * self.workers + 16)
        self.dropped = 0  # snapshots dropped from slow clients' queues, all clients together
        # requests refused, by reason (written by the reading thread only)
        self.refused = dict.fromkeys(("bad_request", "host", "origin", "method", "token", "busy", "timeout",
                                      "evicted", "too_large"), 0)

    # ---- lifecycle -------------------------------------------------------------------------
    def start(self) -> LiveServer:
        """Bind and serve in daemon threads; returns self. Raises ``OSError`` if the port cannot be bound."""
        if self._closing.is_set():
            raise RuntimeError("LiveServer was closed; make a new one")
        if self._lsock is not None:
            raise RuntimeError("LiveServer already started")
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        lsock = socket.create_server((self.host, self.port), family=family, backlog=128)
        lsock.setblocking(False)
        self._lsock = lsock
        self.port = int(lsock.getsockname()[1])
        self._threads = [threading.Thread(target=self._serve, args=(lsock,), name=f"gcs-live:{self.port}",
                                          daemon=True)]
        self._threads += [threading.Thread(target=self._work, name=f"gcs-live:{self.port}:w{i}", daemon=True)
                          for i in range(self.workers)]
        for t in self._threads:
            t.start()
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop serving: end every stream, close every connection and join the threads (bounded by timeout_s)."""
        self._closing.set()
        with self._cond:
            self._cond.notify_all()
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        self._threads = []
        if self._lsock is not None:
            self._lsock.close()  # the reading thread closed it already unless it failed to stop in time
        while True:  # requests no worker took: close them
            try:
                conn, _ = self._jobs.get_nowait()
            except queue.Empty:
                break
            conn.close()
        with self._cond:
            while self._clients and time.monotonic() < deadline:
                self._cond.wait(0.05)

    def __enter__(self) -> LiveServer:
        return self.start() if self._lsock is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def url(self) -> str:
        """``http://host:port/`` (after :meth:`start`; with ``port=0`` the bound port). Needs the token."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    @property
    def page_url(self) -> str:
        """:attr:`url` with ``?token=...``: what the operator opens (the page keeps the token as a cookie)."""
        return f"{self.url}?token={self.token}"

    @property
    def cookie_name(self) -> str:
        """The token cookie's name; per port, as cookies are not port-scoped (two stations on one host)."""
        return f"lif_gcs_{self.port}"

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

    # ---- reading thread: accept, read request heads, admit ------------------------------------
    def _serve(self, lsock: socket.socket) -> None:
        """Accept and read every request head with one selector; hand admitted requests on."""
        sel = selectors.DefaultSelector()
        sel.register(lsock, selectors.EVENT_READ)
        pending: dict[socket.socket, _Pending] = {}  # insertion order = deadline order (one timeout for all)
        try:
            while not self._closing.is_set():
                wait_s = 0.2
                if pending:
                    wait_s = min(wait_s, max(0.0, next(iter(pending.values())).deadline - time.monotonic()))
                for key, _ in sel.select(wait_s):
                    if key.fileobj is lsock:
                        self._accept(lsock, sel, pending)
                    else:
                        self._read(key.fileobj, sel, pending)  # type: ignore[arg-type]
                now = time.monotonic()
                while pending:
                    sock, p = next(iter(pending.items()))
                    if p.deadline > now:
                        break
                    self.refused["timeout"] += 1
                    self._forget(sock, sel, pending)
        finally:
            for sock in list(pending):
                self._forget(sock, sel, pending)
            sel.close()
            lsock.close()

    def _accept(self, lsock: socket.socket, sel: selectors.BaseSelector,
                pending: dict[socket.socket, _Pending]) -> None:
        for _ in range(64):  # a burst per wake-up, then look at the other sockets again
            try:
                conn, addr = lsock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # out of file descriptors: make room, and don't spin on the readable socket
                if pending:
                    self.refused["evicted"] += 1
                    self._forget(next(iter(pending)), sel, pending)
                time.sleep(0.01)
                return
            conn.setblocking(False)
            if len(pending) >= self.max_pending:
                # the oldest has had the longest to send its head; a browser sends its own at once
                self.refused["evicted"] += 1
                self._forget(next(iter(pending)), sel, pending)
            pending[conn] = _Pending(str(addr[0]), time.monotonic() + self.header_timeout_s)
            sel.register(conn, selectors.EVENT_READ)

    def _read(self, sock: socket.socket, sel: selectors.BaseSelector, pending: dict[socket.socket, _Pending]) -> None:
        p = pending[sock]
        try:
            data = sock.recv(8192)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._forget(sock, sel, pending)
            return
        p.buf += data
        m = _HEAD_END.search(p.buf, 0, MAX_HEAD_BYTES + 4)
        if m is None:
            if len(p.buf) > MAX_HEAD_BYTES:
                self.refused["too_large"] += 1
                self._forget(sock, sel, pending, close=False)
                self._reply_now(sock, _RefusedError(HTTPStatus.REQUEST_HEADER_FIELDS_TOO_LARGE, "too_large",
                                                    "request head too large"))
            return
        self._forget(sock, sel, pending, close=False)
        self._dispatch(sock, p.addr, bytes(p.buf[:m.end()]))

    @staticmethod
    def _forget(sock: socket.socket, sel: selectors.BaseSelector, pending: dict[socket.socket, _Pending],
                close: bool = True) -> None:
        pending.pop(sock, None)
        try:
            sel.unregister(sock)
        except (KeyError, ValueError):
            pass
        if close:
            sock.close()

    def _dispatch(self, conn: socket.socket, addr: str, head: bytes) -> None:
        """Admit a complete request head: refusals answered here; streams get a thread, the rest a worker."""
        try:
            req = _parse_head(head, addr)
            self._admit(req)
            if req.path == "/events" and req.method == "GET":
                client = self._register(req.addr)
                if client is None:
                    raise _RefusedError(HTTPStatus.SERVICE_UNAVAILABLE, "busy", "too many live streams")
                try:
                    threading.Thread(target=self._stream, args=(conn, client, req), daemon=True,
                                     name=f"gcs-live:{self.port}:sse").start()
                except RuntimeError:  # no thread to be had
                    self._unregister(client)
                    raise _RefusedError(HTTPStatus.SERVICE_UNAVAILABLE, "busy", "no thread for the stream") from None
                return
            try:
                self._jobs.put_nowait((conn, req))
            except queue.Full:
                raise _RefusedError(HTTPStatus.SERVICE_UNAVAILABLE, "busy", "the live page is busy") from None
        except _RefusedError as r:
            self.refused[r.reason] += 1
            self._reply_now(conn, r)

    @staticmethod
    def _reply_now(conn: socket.socket, r: _RefusedError) -> None:
        """A short error answer without blocking: one send (it fits an empty socket buffer), then close."""
        body = f"{r.status.value} {r.status.phrase}: {r.message}\n".encode()
        try:
            conn.send(_response(r.status, body, "text/plain; charset=utf-8", extra=r.headers))
        except OSError:
            pass  # the client went away: nothing to tell it
        finally:
            conn.close()

    def _host_ok(self, name: str) -> bool:
        if name in _LOOPBACK_NAMES or name in self.allowed_hosts:
            return True
        bound = self.host.strip("[]").lower()
        # a wildcard bind answers on every address; an IP literal cannot be DNS-rebound, a name can
        return name == bound or (bound in _WILDCARDS and _is_ip(name))

    def _admit(self, req: _Request) -> None:
        """Host, Origin, method, token, in that order; raises :class:`_RefusedError`."""
        hosts = req.headers.get_all("Host") or []
        host = _split_host(hosts[0]) if len(hosts) == 1 else None
        if host is None:
            raise _RefusedError(HTTPStatus.BAD_REQUEST, "bad_request", "exactly one well-formed Host header is needed")
        if not self._host_ok(host[0]):
            raise _RefusedError(HTTPStatus.FORBIDDEN, "host", "this Host is not the ground station's (behind a reverse "
                           "proxy, allow its name: lif gcs run --http-allow-host NAME)")
        origins = req.headers.get_all("Origin") or []
        if origins and not (len(origins) == 1 and self._same_origin(origins[0], host)):
            raise _RefusedError(HTTPStatus.FORBIDDEN, "origin", "cross-origin requests are refused")
        if req.method not in ("GET", "HEAD"):
            raise _RefusedError(HTTPStatus.METHOD_NOT_ALLOWED, "method", "only GET and HEAD",
                           (("Allow", "GET, HEAD"),))
        if any(self._token_is(t) for t in req.query.get("token", ())):
            req.set_cookie = True
            return
        if any(self._token_is(t) for t in self._header_tokens(req.headers)):
            return
        raise _RefusedError(HTTPStatus.UNAUTHORIZED, "token", "the live page needs its access token: open the URL "
                       "`lif gcs run` printed (.../?token=...), or send 'Authorization: Bearer TOKEN'",
                       (("WWW-Authenticate", 'Bearer realm="lif-gcs"'),))

    def _same_origin(self, origin: str, host: tuple[str, int | None]) -> bool:
        scheme, sep, rest = origin.strip().lower().partition("://")
        if not sep or scheme not in ("http", "https") or "/" in rest:
            return False
        o = _split_host(rest)
        default = 443 if scheme == "https" else 80
        return o is not None and o[0] == host[0] and (o[1] or default) == (host[1] or default)

    def _header_tokens(self, headers: Message) -> Iterable[str]:
        for value in headers.get_all("Authorization") or []:
            kind, _, cred = value.strip().partition(" ")
            if kind.lower() == "bearer":
                yield cred.strip()
        for value in headers.get_all("Cookie") or []:
            for part in value.split(";"):
                name, _, cookie = part.strip().partition("=")
                if name == self.cookie_name:
                    yield cookie.strip().strip('"')

    def _token_is(self, candidate: str) -> bool:
        return hmac.compare_digest(candidate.encode("utf-8", "replace"), self._token_b)

    # ---- streams ---------------------------------------------------------------------------
    def _register(self, addr: str) -> _Client | None:
        with self._cond:
            mine = sum(c.addr == addr for c in self._clients)
            if (self._closing.is_set() or len(self._clients) >= self.max_clients
                    or mine >= self.max_streams_per_client):
                return None
            c = _Client(self.queue_size, addr)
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

    def _cookie_headers(self, req: _Request) -> tuple[tuple[str, str], ...]:
        if not req.set_cookie:
            return ()
        return (("Set-Cookie", f"{self.cookie_name}={self.token}; Path=/; HttpOnly; SameSite=Strict"),)

    def _stream(self, conn: socket.socket, client: _Client, req: _Request) -> None:
        try:
            conn.setblocking(True)
            conn.settimeout(self.write_timeout_s)  # a client that stops reading is dropped after this
            head = ["HTTP/1.0 200 OK", "Server: LIF-GCS", "Content-Type: text/event-stream; charset=utf-8",
                    "Cache-Control: no-store", "X-Accel-Buffering: no", "X-Content-Type-Options: nosniff",
                    *(f"{k}: {v}" for k, v in self._cookie_headers(req))]
            conn.sendall(("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + b"retry: 1000\n\n")
            t_end = time.monotonic() + self.max_stream_s
            next_ka = time.monotonic() + self.keepalive_s
            while not self._closing.is_set():
                now = time.monotonic()
                if now >= t_end:
                    break
                items = self._next(client, min(next_ka, t_end) - now)
                if items:
                    conn.sendall(b"".join(b"id: %d\ndata: %s\n\n" % (seq, data) for seq, data in items))
                    next_ka = time.monotonic() + self.keepalive_s
                elif time.monotonic() >= next_ka:
                    conn.sendall(b": keepalive %d\n\n" % int(time.time()))
                    next_ka = time.monotonic() + self.keepalive_s
        except OSError:  # broken pipe, connection reset, socket timeout
            pass  # a client that left or stopped reading: drop it, never bother the station
        finally:
            self._unregister(client)
            conn.close()

    # ---- workers: page and API ---------------------------------------------------------------
    def _work(self) -> None:
        while not self._closing.is_set():
            try:
                conn, req = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                conn.setblocking(True)
                conn.settimeout(self.write_timeout_s)
                conn.sendall(self._answer(req))
            except OSError:  # broken pipe, connection reset, socket timeout
                pass  # the client went away: nothing to tell it
            finally:
                conn.close()

    def _answer(self, req: _Request) -> bytes:
        """The whole response to an admitted GET or HEAD that is not a stream."""
        head_only = req.method == "HEAD"
        extra = self._cookie_headers(req)
        if req.path == "/events":  # HEAD: what a stream would be, without one
            return _response(HTTPStatus.OK, b"", "text/event-stream", True, extra)
        if req.path == "/state":
            return _response(HTTPStatus.OK, self.latest_json(), "application/json", head_only, extra)
        if req.path == "/healthz":
            body = json.dumps({"ok": True, "clients": self.clients, "seq": self.seq,
                               "refused": dict(self.refused)}).encode()
            return _response(HTTPStatus.OK, body, "application/json", head_only, extra)
        name = "index.html" if req.path in ("/", "") else req.path.lstrip("/")
        f = self.static_dir / name
        ok = ("/" not in name and "\\" not in name and not name.startswith(".")
              and f.suffix in _CONTENT_TYPES and f.is_file())
        if not ok:
            return _response(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8", head_only)
        page = _PAGE_HEADERS if f.suffix == ".html" else ()
        return _response(HTTPStatus.OK, f.read_bytes(), _CONTENT_TYPES[f.suffix], head_only, (*extra, *page))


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
