"""The flight's trust checks over a real mutual-TLS link on 127.0.0.1: the drone listens (access control on),
the ground station and the operator connect with their certificates. The MAVSDK part is not started: these
tests drive the inputs the flight subscribes to at construction."""

import threading
import time

import numpy as np
import pytest

from common import keys
from common.config import Config, TransportConfig
from common.messages import COMMAND, PROPOSALS, STATUS, Command, Header, LocalMap, Proposals, Status, encode
from common.net import free_port, wait_until
from common.transport import Transport
from groundstation.flight.node import send_command
from onboard.flight import Flight
from onboard.pilot import Mode, Pilot


@pytest.fixture(scope="module")
def keys_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    keys.init(d)
    return str(d)


@pytest.fixture
def link(keys_dir):
    port = free_port()
    cfg = Config()
    cfg.transport = TransportConfig(listen=[f"tls/127.0.0.1:{port}"], keys_dir=keys_dir)
    drone = Transport(cfg.transport)
    flight = Flight(cfg, drone)
    others = {
        role: Transport(TransportConfig(connect=[f"tls/127.0.0.1:{port}"], keys_dir=keys_dir), role=role)
        for role in ("groundstation", "operator")
    }
    yield flight, others["groundstation"], others["operator"]
    for t in (*others.values(), drone):
        t.close()


def with_pilot(flight: Flight) -> Pilot:
    flight.pilot = Pilot(flight.cfg.pilot, -1.0, np.zeros(2), 0.0, time.time_ns())
    return flight.pilot


def command(kind: str, seq: int) -> Command:
    return Command(Header("drone1", seq, time.time_ns()), kind)  # type: ignore[arg-type]


def deliver(sender: Transport, flight: Flight, kind: str, seq: int) -> None:
    """Publish until the flight has acknowledged this seq (routes appear asynchronously)."""
    key = f"command_ack_seq_{sender.identity}"
    assert wait_until(lambda: (sender.publish(COMMAND, command(kind, seq)), flight.counters.get(key) == seq)[1], 10.0)


def test_a_replayed_command_is_refused_and_counted(link):
    flight, _, operator = link
    pilot = with_pilot(flight)
    deliver(operator, flight, "hold", 100)
    assert pilot.mode == Mode.PAUSED
    deliver(operator, flight, "resume", 101)
    assert pilot.mode == Mode.HOLD
    time.sleep(0.2)  # deliver() repeats seq 101 until acknowledged: those repeats are refused as replays too
    before = flight.counters.get("commands_refused_replay", 0)
    replay = encode(command("hold", 100))  # a valid command, captured and sent again
    for _ in range(3):
        operator.publish_raw(COMMAND.key("drone1", "operator"), replay)
    assert wait_until(lambda: flight.counters.get("commands_refused_replay", 0) >= before + 3, 10.0)
    assert pilot.mode == Mode.HOLD and pilot.counters["command_hold"] == 1


def test_senders_count_separately(link):
    flight, gs, operator = link
    deliver(operator, flight, "takeoff", 500)
    deliver(gs, flight, "route", 10)  # the ground station's own, lower numbers are not replays of the operator's
    assert flight.counters["command_ack_seq_operator"] == 500 and flight.counters["command_ack_seq_groundstation"] == 10


def test_forged_plans_for_a_map_the_drone_never_published_are_refused(link):
    flight, gs, _ = link
    pilot = with_pilot(flight)
    grid = np.zeros((4, 64, 64), np.uint8)
    grid[1] = 1
    flight.on_map(LocalMap(Header("drone1", 7, time.time_ns()), grid, 0.05, 0.0, 0.0, 0.0, -1.0))
    line = np.linspace([0.0, 0.0], [1.0, 0.0], 8).astype(np.float32)[None]

    def plan(seq: int, map_seq: int) -> Proposals:
        return Proposals(
            Header("drone1", seq, time.time_ns()), map_seq, line, line, np.ones(1, np.float32), 0, 1.0, -1.0
        )

    seq = iter(range(1, 10_000))
    assert wait_until(
        lambda: (gs.publish(PROPOSALS, plan(next(seq), 8)), pilot.counters["refused_unknown_map"] >= 5)[1], 10.0
    )
    assert pilot.counters["plans_accepted"] == 0 and pilot.mode == Mode.HOLD
    assert wait_until(
        lambda: (gs.publish(PROPOSALS, plan(next(seq), 7)), pilot.counters["plans_accepted"] > 0)[1], 10.0
    )


def test_the_heartbeat_must_be_the_ground_stations_and_fresh(link):
    flight, gs, _ = link
    pilot = with_pilot(flight)
    pilot.last_link_ns = 0

    def beat(node: str, seq: int) -> Status:
        return Status(Header("groundstation", seq, time.time_ns()), node, "planning")

    assert wait_until(lambda: (gs.publish(STATUS, beat("groundstation", 5)), pilot.last_link_ns > 0)[1], 10.0)
    time.sleep(0.2)  # the loop above repeats seq 5 until it lands: those repeats are refused as replays too
    replays = flight.counters.get("heartbeats_refused_replay", 0)
    pilot.last_link_ns = 0
    gs.publish_raw(STATUS.key("groundstation"), encode(beat("groundstation", 5)))  # replayed
    gs.publish(STATUS, beat("pilot", 6))  # a fresh seq, but not the ground station node
    assert wait_until(lambda: flight.counters.get("heartbeats_refused_node", 0) == 1, 10.0)
    assert wait_until(lambda: flight.counters.get("heartbeats_refused_replay", 0) > replays, 10.0)
    assert pilot.last_link_ns == 0


def test_send_reports_delivery_only_when_the_pilot_acknowledges(link):
    flight, _, operator = link
    assert not send_command(operator, "drone1", "hold", [], 0.0, timeout_s=1.5)  # nobody acknowledges
    stop = threading.Event()

    def pilot_status() -> None:  # what Flight.fly publishes while it waits for takeoff
        while not stop.wait(0.1):
            flight.transport.publish(STATUS, flight._status(None, 0.0))

    threading.Thread(target=pilot_status, daemon=True).start()
    try:
        assert send_command(operator, "drone1", "takeoff", [], 0.0, timeout_s=10.0)
        assert flight.takeoff_requested.is_set()
    finally:
        stop.set()
