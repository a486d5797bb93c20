"""Helpers the network tests share: free loopback ports, feeding messages to a pose source."""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterable
from typing import Any

from lifcore.mavlink.bindings import mavlink_module
from lifcore.mavlink.transport import free_udp_base_port


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def free_base_port(n: int) -> int:
    """A base port with n consecutive free UDP ports on 127.0.0.1."""
    return free_udp_base_port(n)


def feed(src: Any, msgs: Callable[[Any], Iterable[Any]], sysid: int = 1) -> None:
    """Pack the messages ``msgs(mav)`` builds as system ``sysid`` and hand them to ``src.handle``."""
    d = mavlink_module()
    mav = d.MAVLink(None, sysid, 1)
    parser = d.MAVLink(None, 0, 0)
    for m in msgs(mav):
        for parsed in parser.parse_buffer(m.pack(mav)) or []:
            src.handle(parsed, 0)
