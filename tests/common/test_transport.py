"""Two real Zenoh peers on 127.0.0.1 (multicast scouting off), as the nodes use them."""

import threading
import time

import numpy as np
import pytest

from common.config import ConfigError, TransportConfig
from common.messages import MAP, STATUS, Header, LocalMap, Status, encode
from common.net import free_port, wait_until
from common.transport import LatestOnly, Transport, loopback_pair_configs, zenoh_config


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


def test_every_topic_has_its_qos_and_publishers_carry_it(pair):
    """Newest-wins (DROP, best effort) for every stream but commands; command > status > proposals > map > depth."""
    import zenoh

    from common.messages import TOPICS
    from common.transport import TOPIC_QOS

    assert set(TOPIC_QOS) == {t.name for t in TOPICS}
    a, _ = pair
    for topic in TOPICS:
        a.publish_raw(topic.key("drone1"), b"x")
    pubs = {key.split("/", 2)[2]: pub for key, pub in a._publishers.items()}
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
