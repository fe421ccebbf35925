"""Two real Zenoh peers on 127.0.0.1 (multicast scouting off), as the nodes use them."""

import json
import socket
import threading
import time
from typing import NamedTuple

import numpy as np
import psutil
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from common import keys
from common.cli import main
from common.config import ConfigError, TransportConfig
from common.messages import COMMAND, MAP, PROPOSALS, STATUS, Command, Header, LocalMap, Proposals, Status, encode
from common.net import free_port, wait_until
from common.transport import (
    FIXED_ROLES,
    QUIC_METADATA,
    LatestOnly,
    Transport,
    _endpoints,
    access_control,
    endpoint_host,
    is_loopback,
    loopback_pair_configs,
    resolve_security,
    zenoh_config,
)


@pytest.fixture
def pair():
    a_cfg, b_cfg = loopback_pair_configs(free_port())
    a, b = Transport(a_cfg), Transport(b_cfg)
    yield a, b
    a.close()
    b.close()


def status(seq: int, drone: str = "drone1") -> Status:
    return Status(Header(drone, seq, time.time_ns()), "test", "ok")


def publish_until(a: Transport, got: list, msg_fn, n: int = 1) -> None:
    """Zenoh routes appear asynchronously: publish until the first message arrives."""
    assert wait_until(lambda: (a.publish(STATUS, msg_fn()), len(got) >= n)[1], 10.0)


def test_a_subscriber_gets_only_its_topics_type(pair):
    # a valid message of another type, sent on the status key, never reaches a status subscriber
    a, b = pair
    got: list = []
    b.subscribe(STATUS, got.append)
    publish_until(a, got, lambda: status(1))
    grid = np.zeros((4, 8, 8), np.uint8)
    grid[2] = 1
    other = LocalMap(Header("drone1", 2, time.time_ns()), grid, 0.05, 0.0, 0.0, 0.0, -1.0)
    before = b.rejected["status"]
    a.publish_raw(STATUS.key("drone1"), encode(other))
    assert wait_until(lambda: b.rejected["status"] > before, 5.0)
    assert all(isinstance(m, Status) for m in got)


def test_publish_subscribe(pair):
    a, b = pair
    got = []
    b.subscribe(STATUS, got.append)
    publish_until(a, got, lambda: status(0))
    a.publish(STATUS, status(42))
    assert wait_until(lambda: any(m.header.seq == 42 for m in got))


def test_bad_payload_counted_and_subscriber_survives(pair):
    a, b = pair
    got = []
    b.subscribe(STATUS, got.append)
    publish_until(a, got, lambda: status(0))
    a.publish_raw("forkpath/drone1/status", b"\x93garbage")
    a.publish_raw("forkpath/drone1/status", encode(status(1))[:-3])  # truncated
    a.publish_raw("forkpath/drone1/status", encode(status(2, "impostor")))  # id does not match key
    a.publish(STATUS, status(7))
    assert wait_until(lambda: any(m.header.seq == 7 for m in got))
    assert b.rejected["status"] == 3
    assert all(m.header.drone_id == "drone1" for m in got)


def test_wrong_message_type_for_topic(pair):
    a, _ = pair
    with pytest.raises(ValueError, match="carries"):
        a.publish(MAP, status(1))


def test_latest_only_keeps_newest_per_drone(pair):
    a, b = pair
    box = b.latest(MAP, drone_id="*")
    grid = np.zeros((4, 8, 8), np.uint8)
    grid[2] = 1

    def a_map(seq: int, drone: str) -> LocalMap:
        return LocalMap(Header(drone, seq, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0)

    assert wait_until(lambda: (a.publish(MAP, a_map(0, "d1")), box.peek("d1") is not None)[1], 10.0)
    box.take()
    for seq in range(1, 6):
        a.publish(MAP, a_map(seq, "d1"))
        a.publish(MAP, a_map(seq, "d2"))
    assert wait_until(lambda: (p := box.peek("d1")) is not None and p.header.seq == 5)
    assert wait_until(lambda: (p := box.peek("d2")) is not None and p.header.seq == 5)
    newest = {m.header.drone_id: m.header.seq for m in box.take()}
    assert newest == {"d1": 5, "d2": 5}
    assert box.superseded >= 1


def test_latest_only_take_waits():
    box = LatestOnly()
    threading.Timer(0.1, lambda: box.put(status(3))).start()
    assert [m.header.seq for m in box.take(timeout_s=2.0)] == [3]
    assert box.take(timeout_s=0.01) == []


def test_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="mode"):
        zenoh_config(TransportConfig(mode="router-ish"))
    with pytest.raises(ConfigError, match="not found"):
        zenoh_config(TransportConfig(config_file=str(tmp_path / "none.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 12, ")
    with pytest.raises(ConfigError):
        zenoh_config(TransportConfig(config_file=str(bad)))


def test_json5_config_file(tmp_path):
    port = free_port()
    path = tmp_path / "z.json5"
    path.write_text(
        f'{{ mode: "peer", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }}, scouting: {{ multicast: {{ '
        f"enabled: false }} }} }}"
    )
    a = Transport(TransportConfig(config_file=str(path)))
    b = Transport(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        got = []
        b.subscribe(STATUS, got.append)
        publish_until(a, got, lambda: status(0))
    finally:
        a.close()
        b.close()


# --------------------------------------------------------------------------- the secure link
# The drone listens with mutual TLS and access control; the ground station connects. Hostile peers are stock
# zenoh sessions (nothing of forkpath's), as an attacker would write them.


@pytest.fixture(scope="module")
def key_dirs(tmp_path_factory):
    ours, theirs = tmp_path_factory.mktemp("keys"), tmp_path_factory.mktemp("other-ca")
    keys.init(ours)
    keys.init(theirs)  # a CA of its own, with the same role names
    return ours, theirs


def stock_session(endpoint: str, tls: dict | None = None) -> zenoh.Session:
    """A plain zenoh peer (no forkpath code) that keeps trying to connect and never blocks the test."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "1000")
    conf.insert_json5("connect/exit_on_failure", "false")
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


def tls_files(d, name: str) -> dict:
    return {
        "root_ca_certificate": str(d / "ca.pem"),
        "connect_certificate": str(d / f"{name}.pem"),
        "connect_private_key": str(d / f"{name}.key"),
        "enable_mtls": True,
        "verify_name_on_connect": False,
    }


class SecureDrone(NamedTuple):
    proto: str
    port: int
    drone: Transport
    gs: Transport
    accepted: list

    def stock_endpoint(self) -> str:
        """The drone's endpoint as a stock peer writes it (QUIC: with the datagram option both ends must share)."""
        return f"{self.proto}/127.0.0.1:{self.port}" + (f"?{QUIC_METADATA}" if self.proto == "quic" else "")


def forged(kind: str = "land") -> Command:
    return Command(Header("drone1", 2**40, time.time_ns()), kind)


def forged_proposals() -> Proposals:
    wp = np.zeros((1, 4, 2), np.float32)
    return Proposals(Header("drone1", 2**40, time.time_ns()), 999, wp, wp, np.ones(1, np.float32), 0, 1.0, -1.0, 0)


@pytest.fixture(params=["tls", "quic"])
def secure_drone(request, key_dirs):
    """The drone's side: listens with mTLS (TLS over TCP, or QUIC) on 127.0.0.1, counts every command and plan it
    accepts; and the real ground station connected to it."""
    proto = request.param
    port = free_port(socket.SOCK_DGRAM if proto == "quic" else socket.SOCK_STREAM)
    drone = Transport(TransportConfig(listen=[f"{proto}/127.0.0.1:{port}"], keys_dir=str(key_dirs[0])))
    accepted: list = []
    drone.subscribe_from(COMMAND, lambda m, sender: accepted.append((m.kind, sender)))
    drone.subscribe(PROPOSALS, lambda m: accepted.append(("proposals", m.map_seq)))
    gs = Transport(
        TransportConfig(connect=[f"{proto}/127.0.0.1:{port}"], keys_dir=str(key_dirs[0])), role="groundstation"
    )
    yield SecureDrone(proto, port, drone, gs, accepted)
    gs.close()
    drone.close()


def attack(session: zenoh.Session, drone: Transport, seconds: float = 1.5) -> list[str]:
    """Subscribe to everything and publish forged commands and plans on every key a sender could use, while
    the drone publishes its status; returns the keys the attacker read."""
    read: list[str] = []
    own = [COMMAND.key("drone1", sender) for sender in ("operator", "groundstation", "viewer")]
    own += [PROPOSALS.key("drone1"), STATUS.key("groundstation")]
    for pattern in ("**", "forkpath/**"):  # its own puts come back too
        session.declare_subscriber(pattern, lambda s: read.append(str(s.key_expr)))
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for key in own[:3]:
            session.put(key, encode(forged()))
        session.put(PROPOSALS.key("drone1"), encode(forged_proposals()))
        session.put(
            STATUS.key("groundstation"), encode(Status(Header("groundstation", 2**40, 1), "groundstation", "x"))
        )
        drone.publish(STATUS, status(1))
        time.sleep(0.05)
    return [k for k in read if k not in own]


def test_the_ground_station_commands_the_drone_over_mtls(secure_drone):
    """The control for the attacks below: a real certificate with the right role gets through."""
    _, _, drone, gs, accepted = secure_drone
    seen: list = []
    gs.subscribe(STATUS, seen.append)
    assert wait_until(lambda: (gs.publish(COMMAND, forged("hold")), ("hold", "groundstation") in accepted)[1], 10.0)
    assert wait_until(lambda: (drone.publish(STATUS, status(1)), len(seen) > 0)[1], 10.0)


@pytest.mark.parametrize("who", ["no certificate (plain TCP)", "no certificate (TLS)", "another CA's certificate"])
def test_a_peer_without_our_certificate_reads_nothing_and_is_obeyed_in_nothing(secure_drone, key_dirs, who):
    proto, port, drone, _, accepted = secure_drone
    ours, theirs = key_dirs
    if who == "no certificate (plain TCP)":  # over QUIC: plain UDP to the QUIC port
        session = stock_session(f"{'udp' if proto == 'quic' else 'tcp'}/127.0.0.1:{port}")
    elif who == "no certificate (TLS)":
        session = stock_session(secure_drone.stock_endpoint(), {"root_ca_certificate": str(ours / "ca.pem")})
    else:
        session = stock_session(secure_drone.stock_endpoint(), tls_files(theirs, "operator"))
    try:
        read = attack(session, drone)
    finally:
        session.close()
    assert read == [] and accepted == []


def test_a_viewer_reads_but_its_commands_and_plans_are_dropped(secure_drone, key_dirs):
    proto, port, drone, _, accepted = secure_drone
    session = stock_session(secure_drone.stock_endpoint(), tls_files(key_dirs[0], "viewer"))
    try:
        read = attack(session, drone, 2.0)
    finally:
        session.close()
    assert accepted == []  # not a single forged command or plan reached the drone's subscribers
    assert STATUS.key("drone1") in read  # the viewer is a certificate holder: it may watch


def test_access_control_is_deny_by_default_and_per_role():
    assert FIXED_ROLES == keys.ROLES  # transport reads the roles without importing cryptography
    acl = access_control(["drone1", "drone2"])
    assert acl["enabled"] and acl["default_permission"] == "deny"
    puts = {
        p["subjects"][0]: r
        for p in acl["policies"]
        for r in acl["rules"]
        if r["id"] in p["rules"] and r["flows"] == ["ingress"] and r["messages"] == ["put"]
    }
    assert "cn-viewer" not in puts
    assert puts["cn-operator"]["key_exprs"] == ["forkpath/*/command/operator"]
    assert all(k.startswith("forkpath/drone2/") for k in puts["cn-drone2"]["key_exprs"])
    assert not any("proposals" in k or "command" in k for k in puts["cn-drone1"]["key_exprs"])


def test_security_follows_the_endpoints(tmp_path):
    assert resolve_security(TransportConfig(listen=["tcp/127.0.0.1:1"], connect=["tcp/[::1]:2"])) == "none"
    assert resolve_security(TransportConfig(connect=["tcp/localhost:2"], keys_dir=str(tmp_path))) == "mtls"
    assert resolve_security(TransportConfig(connect=["tcp/192.168.1.10:7447"])) == "mtls"
    with pytest.raises(ConfigError, match="loopback only"):
        resolve_security(TransportConfig(listen=["tcp/0.0.0.0:7447"], security="none"))
    with pytest.raises(ConfigError, match="forkpath keys init"):
        zenoh_config(TransportConfig(listen=["tcp/0.0.0.0:7447"]))
    with pytest.raises(ConfigError, match="forkpath keys add viewer"):
        zenoh_config(TransportConfig(connect=["tls/10.0.0.1:7447"], keys_dir=str(tmp_path)), role="viewer")
    with pytest.raises(ConfigError, match="only tcp/ "):
        zenoh_config(TransportConfig(connect=["udp/127.0.0.1:7447"]))  # plain UDP cannot be authenticated
    assert resolve_security(TransportConfig(connect=["quic/127.0.0.1:7447"])) == "mtls"
    with pytest.raises(ConfigError, match="QUIC but transport.security is 'none'"):
        zenoh_config(TransportConfig(connect=["quic/127.0.0.1:7447"], security="none"))


def test_quic_endpoints_carry_best_effort_streams_in_datagrams():
    assert _endpoints(["quic/10.0.0.1:7447", "quic/10.0.0.1:7447#iface=wlan0"], "mtls") == [
        f"quic/10.0.0.1:7447?{QUIC_METADATA}",
        f"quic/10.0.0.1:7447?{QUIC_METADATA}#iface=wlan0",
    ]
    assert _endpoints(["quic/[::1]:7447?rel=0", "tcp/10.0.0.1:7447"], "mtls") == [
        "quic/[::1]:7447?rel=0",
        "tls/10.0.0.1:7447",
    ]


def test_a_wide_listener_without_certificates_refuses_to_start_in_one_line(capsys):
    code = main(["groundstation", "--set", f'transport.listen=["tcp/0.0.0.0:{free_port()}"]'])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert err.startswith("forkpath groundstation: error:") and "forkpath keys init" in err


def listening_ports() -> set[int]:
    return {c.laddr.port for c in psutil.Process().net_connections("inet") if c.status == psutil.CONN_LISTEN}


def test_nodes_listen_only_where_configured(key_dirs):
    """No implicit tcp/[::]:0: a node that only connects (or is alone) opens no listening socket at all."""
    port = free_port()
    before = listening_ports()
    hub = Transport(TransportConfig(listen=[f"tls/127.0.0.1:{port}"], keys_dir=str(key_dirs[0])))
    client = Transport(TransportConfig(connect=[f"tls/127.0.0.1:{port}"], keys_dir=str(key_dirs[0])), "operator")
    alone = Transport(TransportConfig())
    try:
        assert listening_ports() - before == {port}
        listeners = [
            c
            for c in psutil.Process().net_connections("inet")
            if c.laddr.port == port and c.status == psutil.CONN_LISTEN
        ]
        assert [c.laddr.ip for c in listeners] == ["127.0.0.1"]
    finally:
        for t in (alone, client, hub):
            t.close()


@settings(max_examples=200, deadline=None)
@given(endpoint=st.text(max_size=80))
def test_endpoint_parsing_never_crashes(endpoint):
    """Endpoints come from the user's config: anything is a ConfigError or a verdict, never a traceback."""
    try:
        assert isinstance(is_loopback(endpoint), bool)
    except ConfigError:
        pass


def test_endpoint_hosts():
    assert endpoint_host("tls/192.168.1.10:7447#iface=wlan0") == "192.168.1.10"
    assert endpoint_host("tcp/[::1]:7447") == "::1"
    assert is_loopback("tcp/[::1]:7447") and is_loopback("tls/localhost:1") and is_loopback("tcp/127.0.0.2:1")
    assert not is_loopback("tcp/[::]:0") and not is_loopback("tcp/0.0.0.0:7447") and not is_loopback("tls/drone:1")


def test_every_topic_has_its_qos_and_publishers_carry_it(pair):
    """Newest-wins (DROP, best effort) for every stream but commands; command > status > proposals > map > depth."""
    import zenoh

    from common.messages import TOPICS
    from common.transport import TOPIC_QOS

    assert set(TOPIC_QOS) == {t.name for t in TOPICS}
    a, _ = pair
    for topic in TOPICS:
        a.publish_raw(topic.key("drone1"), b"x")
    pubs = {topic.name: a._publishers[topic.key("drone1")] for topic in TOPICS}
    assert pubs["command"].congestion_control == zenoh.CongestionControl.BLOCK
    assert pubs["command"].reliability == zenoh.Reliability.RELIABLE
    for name in ("map", "proposals", "status", "pose", "sim/depth"):
        assert pubs[name].congestion_control == zenoh.CongestionControl.DROP, name
        assert pubs[name].reliability == zenoh.Reliability.BEST_EFFORT, name
    # zenoh priorities: a lower value goes first
    order = [int(pubs[n].priority) for n in ("command", "status", "proposals", "map", "sim/depth")]
    assert order == sorted(order) and len(set(order)) == len(order), order


def test_shared_memory_switch():
    off = zenoh_config(TransportConfig(shared_memory=False))
    assert "false" in off.get_json("transport/shared_memory/enabled")
    assert "true" in zenoh_config(TransportConfig()).get_json("transport/shared_memory/enabled")
