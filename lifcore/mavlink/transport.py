"""MAVLink byte transports opened from a URL: one object per link, no process-wide state.

pymavlink's ``mavutil`` does this too, but it switches the dialect and the protocol
version for the whole process (``os.environ['MAVLINK20']``); here a transport only
moves bytes, and each link owns its own ``MAVLink`` parser.

URL forms (pymavlink's, and MAVSDK's with ``//``, are both accepted):

============================  ==========================================================
``udpin:HOST:PORT``           bind HOST:PORT; replies go to the last peer heard (PX4's
                              onboard link arrives on ``udpin:0.0.0.0:14540``), or with
                              ``recv_batch``, to the last one the receiver vouched for
``udp:HOST:PORT``             the same as udpin (mavutil's meaning)
``udpout:HOST:PORT``          send to HOST:PORT from an ephemeral port; replies come back
``tcp:HOST:PORT``             connect to a TCP server (ArduPilot SITL ``tcp:127.0.0.1:5760``)
``tcpin:HOST:PORT``           listen and serve the first client that connects
``serial:DEVICE[:BAUD]``      a serial port (needs pyserial); also a bare ``/dev/...``
============================  ==========================================================
"""

from __future__ import annotations

import select
import socket
import time
from dataclasses import dataclass
from typing import Protocol

MAX_DATAGRAM = 65535
RECV_BATCH = 512  # datagrams one wake-up of recv_batch takes at most (then the caller's other work runs)


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL: kind is one of udpin, udpout, tcp, tcpin, serial."""

    kind: str
    host: str
    port: int  # the baud rate for serial

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


_KIND_ALIASES = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpout": "tcp",
                 "tcpin": "tcpin", "serial": "serial"}


def parse_link_url(url: str) -> LinkUrl:
    """Parse ``udpin:0.0.0.0:14540``, ``udpout://127.0.0.1:14540``, ``tcp:127.0.0.1:5760``, ``/dev/ttyACM0:57600``.

    Raises ValueError naming the URL and the accepted forms.
    """
    forms = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, serial:DEVICE[:BAUD]"
    text = url.strip()
    if text.startswith("/dev/") or text.upper().startswith("COM"):
        text = "serial:" + text
    kind, sep, rest = text.partition(":")
    if not sep or kind.lower() not in _KIND_ALIASES:
        raise ValueError(f"link URL {url!r}: unknown form (use {forms})")
    kind = _KIND_ALIASES[kind.lower()]
    rest = rest.removeprefix("//")
    if kind == "serial":
        device, _, baud = rest.partition(":") if not rest.startswith("/") else _split_serial(rest)
        try:
            baud_i = int(baud) if baud else 57600
        except ValueError:
            raise ValueError(f"link URL {url!r}: baud rate {baud!r} is not an integer") from None
        if not device:
            raise ValueError(f"link URL {url!r}: no serial device")
        return LinkUrl("serial", device, baud_i)
    host, _, port = rest.rpartition(":")
    try:
        port_i = int(port)
    except ValueError:
        raise ValueError(f"link URL {url!r}: port {port!r} is not an integer (use {forms})") from None
    if not 0 <= port_i <= 65535 or not host:
        raise ValueError(f"link URL {url!r}: needs a host and a port in 0..65535")
    return LinkUrl(kind, host, port_i)


def _split_serial(rest: str) -> tuple[str, str, str]:
    """``/dev/ttyACM0:57600`` -> device, ':', baud (a device path may itself hold no ':')."""
    device, sep, baud = rest.rpartition(":")
    if not sep:
        return rest, "", ""
    return device, sep, baud


class Transport(Protocol):
    """Moves whole chunks of bytes; ``recv`` returns b"" when nothing came within the timeout."""

    def send(self, data: bytes) -> bool: ...

    def recv(self, timeout_s: float) -> bytes: ...

    def close(self) -> None: ...

    @property
    def is_datagram(self) -> bool: ...


class CaptureTransport:
    """A datagram transport in memory that never receives: it counts what is sent (``bytes_sent``) and, with
    ``keep``, keeps it in ``sent`` (tests, the pose-accuracy measurement, a lockstep node's ground-station side)."""

    is_datagram = True

    def __init__(self, keep: bool = True) -> None:
        self.keep = keep
        self.sent: list[bytes] = []
        self.bytes_sent = 0

    def send(self, data: bytes) -> bool:
        self.bytes_sent += len(data)
        if self.keep:
            self.sent.append(bytes(data))
        return True

    def recv(self, timeout_s: float) -> bytes:
        return b""

    def recv_batch(self, timeout_s: float, max_n: int = RECV_BATCH) -> list[tuple[bytes, tuple[str, int]]]:
        return []

    def close(self) -> None:
        pass


class UdpTransport:
    """A UDP socket: fixed peer (udpout) or the last peer heard (udpin).

    ``last_source`` is the address the latest datagram came from, so a receiver can tell senders
    apart; :meth:`pin_peer` fixes the peer of a udpin socket (replies no longer follow whoever
    spoke last: a pose source pins it to its autopilot). :meth:`recv_batch` drains what is queued in
    one wake-up and never moves the peer: a receiver that checks what it got names the genuine
    sender with :meth:`reply_to` (a forged or junk datagram must not redirect the replies).
    """

    is_datagram = True

    def __init__(self, bind: tuple[str, int] | None, peer: tuple[str, int] | None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if bind is not None:
            self.sock.bind(bind)
        self.peer = peer
        self._udpout = peer is not None
        self._fixed_peer = peer is not None
        self.dropped_no_peer = 0  # sends before any peer was heard (udpin)
        self.last_source: tuple[str, int] | None = None

    def pin_peer(self, addr: tuple[str, int]) -> None:
        """udpin: send to ``addr`` from now on, whoever else is heard. udpout keeps the peer it was given."""
        if not self._udpout:
            self.peer = (addr[0], addr[1])
            self._fixed_peer = True

    def reply_to(self, addr: tuple[str, int]) -> None:
        """udpin: send to ``addr`` from now on, until another call names another (a pinned peer stays)."""
        if not self._fixed_peer:
            self.peer = (addr[0], addr[1])

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send(self, data: bytes) -> bool:
        if self.peer is None:
            self.dropped_no_peer += 1
            return False
        try:
            self.sock.sendto(data, self.peer)
        except OSError:  # e.g. ICMP port unreachable reported on a later send: the link lives on
            return False
        return True

    def recv(self, timeout_s: float) -> bytes:
        ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        if not ready:
            return b""
        try:
            data, addr = self.sock.recvfrom(MAX_DATAGRAM)
        except (ConnectionRefusedError, ConnectionResetError):
            return b""
        self.last_source = addr
        if not self._fixed_peer:
            self.peer = addr
        return data

    def recv_batch(self, timeout_s: float, max_n: int = RECV_BATCH) -> list[tuple[bytes, tuple[str, int]]]:
        """Up to ``max_n`` (datagram, source) pairs: waits up to ``timeout_s`` for the first, then takes what is
        already queued without waiting (one select per burst, not per datagram: a flood is drained at the cost of
        its ``recvfrom`` calls). The reply peer is not moved (see :meth:`reply_to`)."""
        ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        if not ready:
            return []
        out = []
        recvfrom = self.sock.recvfrom
        for _ in range(max_n):
            try:
                out.append(recvfrom(MAX_DATAGRAM, socket.MSG_DONTWAIT))
            except BlockingIOError:  # the queue is empty
                break
            except (ConnectionRefusedError, ConnectionResetError):  # an ICMP error for an earlier send
                continue
        if out:
            self.last_source = out[-1][1]
        return out

    def close(self) -> None:
        self.sock.close()


class TcpTransport:
    """A TCP byte stream, as a client (``tcp:``) or serving one client (``tcpin:``)."""

    is_datagram = False

    def __init__(self, host: str, port: int, listen: bool, connect_timeout_s: float = 5.0) -> None:
        self._listener: socket.socket | None = None
        self.sock: socket.socket | None = None
        if listen:
            self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(1)
        else:
            try:
                self.sock = socket.create_connection((host, port), timeout=connect_timeout_s)
            except OSError as exc:
                raise ConnectionError(f"tcp:{host}:{port}: cannot connect ({exc}); is the autopilot running?") from exc
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def _accept(self, timeout_s: float) -> bool:
        if self.sock is not None:
            return True
        assert self._listener is not None
        ready, _, _ = select.select([self._listener], [], [], max(0.0, timeout_s))
        if ready:
            self.sock, _ = self._listener.accept()
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return self.sock is not None

    def send(self, data: bytes) -> bool:
        if self.sock is None:
            return False
        try:
            self.sock.sendall(data)
        except OSError:
            self._drop()
            return False
        return True

    def recv(self, timeout_s: float) -> bytes:
        t_end = time.monotonic() + max(0.0, timeout_s)
        if not self._accept(timeout_s):
            return b""
        assert self.sock is not None
        ready, _, _ = select.select([self.sock], [], [], max(0.0, t_end - time.monotonic()))
        if not ready:
            return b""
        try:
            data = self.sock.recv(MAX_DATAGRAM)
        except OSError:
            data = b""
        if not data:  # peer closed: a tcpin server waits for the next client
            self._drop()
        return data

    def _drop(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self.sock = None
        if self._listener is None:
            raise ConnectionError("tcp link closed by the peer")

    def close(self) -> None:
        for s in (self.sock, self._listener):
            if s is not None:
                s.close()


class SerialTransport:
    """A serial port through pyserial (imported only when a serial link is opened)."""

    is_datagram = False

    def __init__(self, device: str, baud: int) -> None:
        try:
            import serial  # type: ignore[import-not-found]
        except ModuleNotFoundError:
            raise ModuleNotFoundError(f"serial link {device}: needs pyserial (pip install pyserial)") from None
        self.port = serial.Serial(device, baud, timeout=0)

    def send(self, data: bytes) -> bool:
        self.port.write(data)
        return True

    def recv(self, timeout_s: float) -> bytes:
        t_end = time.monotonic() + max(0.0, timeout_s)
        while True:  # bounded by t_end
            data = self.port.read(4096)
            if data or time.monotonic() >= t_end:
                return data
            time.sleep(0.002)

    def close(self) -> None:
        self.port.close()


def open_transport(url: str | LinkUrl) -> UdpTransport | TcpTransport | SerialTransport:
    """Open the transport a URL names (see the module docstring for the forms)."""
    u = url if isinstance(url, LinkUrl) else parse_link_url(url)
    if u.kind == "udpin":
        return UdpTransport(bind=(u.host, u.port), peer=None)
    if u.kind == "udpout":
        return UdpTransport(bind=None, peer=(u.host, u.port))
    if u.kind in ("tcp", "tcpin"):
        return TcpTransport(u.host, u.port, listen=u.kind == "tcpin")
    return SerialTransport(u.host, u.port)


def free_udp_base_port(n: int, host: str = "127.0.0.1", start: int | None = None) -> int:
    """A base port with ``n`` consecutive UDP ports free on ``host`` a moment ago (for loopback swarms)."""
    first = start if start is not None else int(time.time() * 1000) % 20000 + 30000
    for base in range(first, 65535 - n, 17):
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free UDP ports on {host}")
