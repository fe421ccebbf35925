"""UDP + MAVLink 2 link: round trip, garbage and truncated datagrams counted, never raised."""

import socket
import time

import pytest

from sim.autopilot.link import LinkError, UdpLink, mavlink


@pytest.fixture
def pair():
    a = UdpLink("a", ("127.0.0.1", 0), None, 1, 1)
    b = UdpLink("b", ("127.0.0.1", 0), ("127.0.0.1", a.local_port), 245, 190)
    yield a, b
    a.close()
    b.close()


def receive(link: UdpLink, timeout_s: float = 2.0) -> list:
    deadline = time.monotonic() + timeout_s
    out: list = []
    while time.monotonic() < deadline and not out:
        out = link.receive(0.05)
    return out


class TestUdpLink:
    def test_round_trip_and_follow_sender(self, pair) -> None:
        a, b = pair
        assert not a.send(mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))  # no peer yet
        assert b.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        (msg,) = receive(a)
        assert msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 245
        assert a.remote == ("127.0.0.1", b.local_port)
        assert a.send(mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))
        (reply,) = receive(b)
        assert reply.get_srcSystem() == 1 and reply.get_srcComponent() == 1

    @pytest.mark.parametrize("payload", [b"garbage", b"\xfd\x09\x00\x00", b"\xfe" * 300, bytes(range(256)), b""])
    def test_garbage_is_counted(self, pair, payload: bytes) -> None:
        a, b = pair
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.sendto(payload, ("127.0.0.1", a.local_port))
        good = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mavlink.MAVLink(None, 245, 190))
        raw.sendto(good[:-3], ("127.0.0.1", a.local_port))  # truncated: bad CRC/short
        raw.sendto(good, ("127.0.0.1", a.local_port))
        raw.close()
        msgs = receive(a)
        time.sleep(0.05)
        msgs += a.drain()
        assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
        assert a.counters["rx_garbage"] == 2

    def test_bind_conflict_is_a_link_error(self, pair) -> None:
        a, _ = pair
        with pytest.raises(LinkError, match="cannot bind"):
            UdpLink("c", ("127.0.0.1", a.local_port), None)
