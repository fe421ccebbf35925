"""MAVLink 2 over UDP: the only module in forkpath that imports pymavlink.

`UdpLink` owns one UDP socket and a pymavlink codec. It sends to a fixed remote (like PX4's
`mavlink start -o 14540`) or, with `follow_sender`, to whoever spoke last (what a GCS or a test
client listening on a port does). Each datagram is decoded on its own, so a truncated or garbage datagram
never corrupts the next one; what cannot be decoded is counted, never raised.

Other modules build messages through `mavlink` (the pymavlink dialect module re-exported here).
"""

from __future__ import annotations

import ipaddress
import os
import select
import socket
import threading
from collections import Counter
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # must be set before mavutil is imported, or pymavlink speaks MAVLink 1
from pymavlink import mavutil  # noqa: E402

mavlink: Any = mavutil.mavlink
if mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    raise ImportError("pymavlink was loaded as MAVLink 1 before sim.autopilot.link; set MAVLINK20=1 in the environment")

MAX_DATAGRAM = 65535
Address = tuple[str, int]


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


class LinkError(OSError):
    """The UDP socket could not be opened (port in use, bad host)."""


class UdpLink:
    """One MAVLink 2 endpoint on UDP."""

    def __init__(
        self,
        name: str,
        bind: Address,
        remote: Address | None,
        system_id: int = 1,
        component_id: int = 1,
        follow_sender: bool = False,
    ) -> None:
        self.name = name
        self.remote = remote
        self.follow_sender = follow_sender or remote is None
        self.system_id = system_id
        self.component_id = component_id
        self.counters: Counter[str] = Counter()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(bind)
        except OSError as exc:
            self._sock.close()
            raise LinkError(f"{name} link: cannot bind UDP {bind[0]}:{bind[1]}: {exc.strerror or exc}") from None
        self._sock.setblocking(False)
        self._encoder = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._send_lock = threading.Lock()

    @property
    def local_port(self) -> int:
        return int(self._sock.getsockname()[1])

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: Any) -> bool:
        """Encode and send one message; False (and counted) if nobody can be reached yet."""
        if self.remote is None:
            self.counters["tx_no_peer"] += 1
            return False
        with self._send_lock:
            data = msg.pack(self._encoder)
        try:
            self._sock.sendto(data, self.remote)
        except OSError:  # e.g. ECONNREFUSED from a loopback port nobody listens on yet
            self.counters["tx_errors"] += 1
            return False
        self.counters["tx"] += 1
        return True

    def receive(self, timeout_s: float) -> list[Any]:
        """Decode every datagram that arrives within timeout_s (at least waits once)."""
        ready, _, _ = select.select([self._sock], [], [], timeout_s)
        return self.drain() if ready else []

    def drain(self) -> list[Any]:
        """Decode every datagram already waiting, without blocking."""
        out: list[Any] = []
        while True:
            try:
                data, sender = self._sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # ICMP errors surface here on Linux; the link stays up
                self.counters["rx_errors"] += 1
                return out
            out.extend(self._decode(data))
            if self.follow_sender:
                self.remote = sender

    def _decode(self, data: bytes) -> list[Any]:
        self.counters["rx_datagrams"] += 1
        decoder = mavlink.MAVLink(None)
        decoder.robust_parsing = True
        try:
            messages = decoder.parse_buffer(data) or []
            # BAD_DATA: bad CRC or framing; UNKNOWN_<id>: an id outside the dialect (no CRC check possible)
            good = [m for m in messages if m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN_")]
            leftover = decoder.buf_len() > 0
        except Exception:  # pymavlink raises assorted types on hostile input
            self.counters["rx_garbage"] += 1
            return []
        if len(good) != len(messages) or leftover or not messages:
            self.counters["rx_garbage"] += 1
        self.counters["rx"] += len(good)
        return good

    def close(self) -> None:
        self._sock.close()
