"""The ground-station node over real Zenoh on 127.0.0.1, with a scripted model standing in for the networks
(the networks themselves are tested in test_inference.py)."""

import threading
import time

import numpy as np
import pytest

from common.config import Config
from common.messages import COMMAND, MAP, PROPOSALS, Command, Header, LocalMap, Proposals
from common.net import free_port, wait_until
from common.transport import Transport, loopback_pair_configs
from groundstation.flight.node import GroundStation, waypoints_to_ned

ENDS = np.array([[64.0, 8.0], [8.0, 64.0], [64.0, 120.0], [120.0, 64.0]])  # left, straight, right, back


class ScriptedModel:
    """Four straight proposals from the drone to the window's left, front, right and back edges."""

    def __init__(self):
        self.batches = []

    def propose(self, grids):
        self.batches.append(len(grids))
        n = len(grids)
        line = np.linspace([64.0, 64.0], ENDS, 16, axis=1).astype(np.float32)  # (4, 16, 2)
        wp = np.broadcast_to(line, (n, 4, 16, 2)).copy()
        return wp, np.full((n, 4), 0.7, np.float32), np.zeros((n, 4, 128, 128), np.float16)


def free_map(drone="drone1", seq=1, stamp_ns=None, yaw=0.0) -> LocalMap:
    grid = np.zeros((4, 128, 128), np.uint8)
    grid[1] = 1
    return LocalMap(
        Header(drone, seq, time.time_ns() if stamp_ns is None else stamp_ns), grid, 0.05, 10.0, 5.0, yaw, -1.0
    )


@pytest.fixture
def nodes():
    a, b = loopback_pair_configs(free_port())
    gs_t, drone_t = Transport(a), Transport(b)
    model = ScriptedModel()
    gs = GroundStation(Config(), model, gs_t)
    stop = threading.Event()
    thread = threading.Thread(target=gs.run, args=(stop,), daemon=True)
    thread.start()
    yield gs, drone_t, model
    stop.set()
    thread.join(5)
    gs_t.close()
    drone_t.close()


def collect(drone_t, drone="drone1"):
    got = []
    drone_t.subscribe(PROPOSALS, got.append, drone_id=drone)
    return got


def test_waypoints_to_ned_uses_window_pose():
    m = free_map(yaw=np.pi / 2)
    ne = waypoints_to_ned(np.array([[[64.0, 64.0], [8.0, 64.0]]], np.float32), m)
    np.testing.assert_allclose(ne[0], [[10.0, 5.0], [10.0, 5.0 + 56 * 0.05]], atol=1e-5)


def test_plans_each_map_and_follows_route(nodes):
    gs, drone_t, _ = nodes
    got = collect(drone_t)
    for _ in range(3):
        drone_t.publish(COMMAND, Command(Header("drone1", 1, time.time_ns()), "route", ["right"]))
        time.sleep(0.1)
    assert wait_until(lambda: (drone_t.publish(MAP, free_map()), len(got) > 0)[1])
    p: Proposals = got[-1]
    assert p.waypoints_rc.shape == (4, 16, 2)
    assert p.chosen == 2  # right
    assert gs.policies["drone1"].decisions[0].choice == "right"
    np.testing.assert_allclose(p.waypoints_ne[1, -1], [10.0 + 56 * 0.05, 5.0], atol=1e-4)
    assert p.map_stamp_ns > 0 and p.inference_ms >= 0


def test_stale_maps_dropped_and_counted(nodes):
    gs, drone_t, model = nodes
    got = collect(drone_t)
    assert wait_until(lambda: (drone_t.publish(MAP, free_map()), len(got) > 0)[1])
    time.sleep(0.5)  # let the maps still in flight be planned
    before = len(model.batches)
    for seq in range(5):
        drone_t.publish(MAP, free_map(seq=seq, stamp_ns=time.time_ns() - 5_000_000_000))
    assert wait_until(lambda: gs.counters["stale_maps"] >= 1)
    time.sleep(0.3)
    assert len(model.batches) == before  # nothing planned for stale maps


def test_several_drones(nodes):
    gs, drone_t, _ = nodes
    got_a, got_b = collect(drone_t, "alpha"), collect(drone_t, "bravo")
    assert wait_until(
        lambda: (
            drone_t.publish(MAP, free_map("alpha")),
            drone_t.publish(MAP, free_map("bravo")),
            len(got_a) > 0 and len(got_b) > 0,
        )[2]
    )
    assert all(p.header.drone_id == "alpha" for p in got_a)
    assert all(p.header.drone_id == "bravo" for p in got_b)


def test_send_exits_1_when_no_pilot_acknowledges(tmp_path, capsys):
    """`--send` to a drone that is up but not flying (no pilot): nothing acknowledges, so not delivered."""
    from common import keys
    from common.cli import main
    from common.config import TransportConfig

    keys.init(tmp_path / "keys")
    port = free_port()
    drone = Transport(TransportConfig(listen=[f"tls/127.0.0.1:{port}"], keys_dir=str(tmp_path / "keys")))
    try:
        code = main(
            ["groundstation", "--send", "land", "--timeout-s", "1"]
            + [
                "--set",
                f'transport.connect=["tls/127.0.0.1:{port}"]',
                "--set",
                f"transport.keys_dir={tmp_path / 'keys'}",
            ]
        )
    finally:
        drone.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and any("was not acknowledged by drone1's pilot" in line for line in err)


def test_send_heading_carries_the_goals_distance(tmp_path):
    """`--send heading --goal-distance-m` as a drone receives it over mutual TLS (no pilot: not acknowledged)."""
    from common import keys
    from common.cli import main
    from common.config import TransportConfig

    keys.init(tmp_path / "keys")
    port = free_port()
    drone = Transport(TransportConfig(listen=[f"tls/127.0.0.1:{port}"], keys_dir=str(tmp_path / "keys")))
    got: list[Command] = []
    drone.subscribe(COMMAND, got.append)
    try:
        argv = ["groundstation", "--send", "heading", "--heading-deg", "90", "--goal-distance-m", "7.5"]
        argv += ["--timeout-s", "1", "--set", f'transport.connect=["tls/127.0.0.1:{port}"]']
        assert main([*argv, "--set", f"transport.keys_dir={tmp_path / 'keys'}"]) == 1
    finally:
        drone.close()
    assert got and got[-1].kind == "heading"
    assert got[-1].goal_heading_rad == pytest.approx(np.pi / 2) and got[-1].goal_distance_m == 7.5


def test_a_new_route_is_not_handed_a_choice_of_the_old_one(nodes):
    # a 'straight' still to be looked at again (policy._recheck_phantom) would go back into the new route
    gs, _, _ = nodes
    state = gs.policies["drone1"]
    state.unconfirmed = ((0.0, 0.0), 0.0, [])
    gs.on_command(Command(Header("drone1", 1, time.time_ns()), "route", ["left"]))
    assert state.route == ["left"] and state.unconfirmed is None


def test_a_heading_command_points_the_policy_and_forgets_the_old_goal(nodes):
    gs, _, _ = nodes
    state = gs.policies["drone1"]
    state.goal_ne = (4.0, 0.0)  # placed from an earlier pointing
    gs.on_command(Command(Header("drone1", 1, time.time_ns()), "heading", [], 1.0, 6.5))
    assert state.goal_heading_rad == state.desired_yaw_rad == 1.0
    assert state.goal_distance_m == 6.5 and state.goal_ne is None  # placed again at the next map


def test_an_out_of_range_goal_distance_is_one_line(capsys):
    from common.cli import main

    for bad in ("-1", "nan", "2e4"):
        assert main(["groundstation", "--send", "heading", "--heading-deg", "90", "--goal-distance-m", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--goal-distance-m" in err[0]
