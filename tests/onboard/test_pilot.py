import numpy as np
import pytest

from common.config import PilotConfig
from common.messages import Command, Header, LocalMap, Proposals
from onboard.pilot import Mode, Pilot

S = 1_000_000_000  # ns per second


def free_map(stamp_ns=0) -> LocalMap:
    grid = np.zeros((4, 64, 64), np.uint8)
    grid[1] = 1
    return LocalMap(Header("drone1", 1, stamp_ns), grid, 0.05, 0.0, 0.0, 0.0, -1.0)


def plan(end_ne=(1.5, 0.0), stamp_ns=0, map_stamp_ns=0, chosen=0) -> Proposals:
    line = np.linspace([0.0, 0.0], end_ne, 16).astype(np.float32)
    wp = np.stack([line, line[:, ::-1]])
    return Proposals(
        Header("drone1", 1, stamp_ns), 1, wp, wp, np.array([0.9, 0.1], np.float32), chosen, 5.0, -1.0, map_stamp_ns
    )


def pilot(**kw) -> Pilot:
    kw.setdefault("link_hold_s", 100.0)  # these tests script the ground station's messages, not its heartbeat
    p = Pilot(PilotConfig(**kw), -1.0, np.zeros(2), 0.0, now_ns=0)
    p.on_map(free_map())
    return p


def test_follows_accepted_plan_at_limited_speed():
    p = pilot(max_speed_m_s=0.8)
    assert p.on_proposals(plan(), 0).ok
    sps = [p.setpoint(int(t * S)) for t in np.arange(0.0, 0.9, 0.05)]
    assert p.mode == Mode.FOLLOW
    assert sps[-1].north_m > 0.2
    assert max(np.hypot(s.north_m_s, s.east_m_s) for s in sps) <= 0.8 + 1e-9
    assert all(s.down_m == -1.0 for s in sps)


def test_refuses_plan_through_obstacle_in_latest_map():
    p = pilot()
    m = free_map()
    m.grid[0, 10:14, :] = 1  # a wall 1 m ahead, across the window
    m.grid[1, 10:14, :] = 0
    p.on_map(m)
    verdict = p.on_proposals(plan(), 0)
    assert not verdict.ok and verdict.code == "unsafe" and "obstacle" in verdict.reason
    assert p.counters["plans_refused"] == 1 and p.counters["refused_unsafe"] == 1
    assert p.mode == Mode.HOLD
    sp = p.setpoint(S // 10)
    assert (sp.north_m, sp.east_m, sp.north_m_s) == (0.0, 0.0, 0.0)


def test_refuses_stale_and_unchosen_plans():
    p = pilot(max_plan_age_s=1.0)
    assert p.on_proposals(plan(map_stamp_ns=1), 3 * S).code == "stale"
    assert p.on_proposals(plan(chosen=-1), 0).code == "no_choice"
    q = Pilot(PilotConfig(), -1.0, np.zeros(2), 0.0, 0)
    assert q.on_proposals(plan(), 0).code == "no_map"


def test_no_fresh_plan_holds_but_keeps_streaming():
    p = pilot(plan_timeout_s=1.0, link_lost_s=10.0)
    p.on_proposals(plan(end_ne=(3.0, 0.0)), 0)
    for t in np.arange(0.0, 1.0, 0.05):
        p.setpoint(int(t * S))
    moving = p.setpoint(int(0.99 * S))
    held = p.setpoint(int(1.05 * S))
    assert p.mode == Mode.HOLD and p.counters["plan_timeout"] == 1
    assert held.north_m == pytest.approx(moving.north_m, abs=0.05)
    assert held.north_m_s == 0.0
    later = p.setpoint(5 * S)
    assert later.north_m == held.north_m  # still streaming the same hold setpoint
    assert p.on_proposals(plan(end_ne=(3.0, 0.0)), 5 * S).ok  # a fresh plan resumes the flight
    assert p.mode == Mode.FOLLOW


@pytest.mark.parametrize("action, mode", [("hold", Mode.HOLD), ("land", Mode.LAND)])
def test_link_lost_action(action, mode):
    p = pilot(link_lost_s=2.0, plan_timeout_s=10.0, link_lost_action=action)
    p.on_proposals(plan(end_ne=(9.0, 0.0)), 0)
    p.setpoint(int(1.9 * S))
    assert p.mode == Mode.FOLLOW
    p.setpoint(int(2.1 * S))
    assert p.mode == mode and p.counters["link_lost"] == 1


def test_operator_hold_resume_land():
    p = pilot()
    p.on_proposals(plan(), 0)
    p.on_command(Command(Header("drone1", 1, 0), "hold"))
    assert p.mode == Mode.PAUSED
    assert p.on_proposals(plan(), 0).code == "paused"
    p.on_command(Command(Header("drone1", 2, 0), "resume"))
    assert p.on_proposals(plan(), 0).ok
    p.on_command(Command(Header("drone1", 3, 0), "land"))
    assert p.mode == Mode.LAND


def test_latency_recorded_once_per_plan():
    p = pilot(max_plan_age_s=1.0)
    p.on_proposals(plan(map_stamp_ns=S), int(1.03 * S))
    p.setpoint(int(1.05 * S))
    p.setpoint(int(1.10 * S))
    assert p.latencies_ms == [pytest.approx(50.0)]


def test_new_plan_is_stitched_to_current_setpoint():
    p = pilot()
    p.on_proposals(plan(end_ne=(3.0, 0.0)), 0)
    for t in np.arange(0.0, 1.0, 0.05):
        last = p.setpoint(int(t * S))
    p.on_proposals(plan(end_ne=(0.0, 3.0)), S)  # a plan from the origin to the east
    first = p.setpoint(S)
    assert first.north_m == pytest.approx(last.north_m, abs=0.05)


def test_silent_ground_station_holds_at_once():
    p = pilot(link_hold_s=0.3, plan_timeout_s=1.0, link_lost_s=3.0)
    p.on_proposals(plan(end_ne=(3.0, 0.0)), 0)
    p.on_link(int(0.2 * S))
    p.setpoint(int(0.45 * S))
    assert p.mode == Mode.FOLLOW
    p.setpoint(int(0.55 * S))
    assert p.mode == Mode.HOLD and p.counters["link_hold"] == 1


def _fly(p, t0_s, t1_s, dt_s=0.05):
    return [p.setpoint(int(t * S)) for t in np.arange(t0_s, t1_s, dt_s)]


def test_an_older_plan_is_flown_slower_and_always_stops_within_what_was_checked():
    peaks = []
    for age_s in (0.05, 0.6):
        p = pilot(max_speed_m_s=2.0, max_accel_m_s2=1.2, max_plan_age_s=1.0)
        assert p.on_proposals(plan(end_ne=(3.0, 0.0), map_stamp_ns=S, stamp_ns=S), int((1.0 + age_s) * S)).ok
        sps = _fly(p, 1.0 + age_s, 6.0)
        speeds = [np.hypot(s.north_m_s, s.east_m_s) for s in sps]
        peaks.append(max(speeds))
        assert max(s.north_m for s in sps) <= 3.0 + 1e-6  # never past the checked plan
        assert speeds[-1] == pytest.approx(0.0, abs=1e-6)
        # at every moment: it could still stop in the checked space after flying on for the plan's age
        for t, s, v in zip(np.arange(1.0 + age_s, 6.0, 0.05), sps, speeds, strict=True):
            reaction = t - 1.0
            assert v * reaction + v * v / (2 * 1.2) <= 3.0 - s.north_m + 0.13
    assert peaks[1] < peaks[0] - 0.03


def test_the_camera_turns_at_a_limited_rate_and_the_drone_waits_for_it():
    p = pilot(max_speed_m_s=2.0, max_yaw_rate_deg_s=40.0, blind_speed_m_s=0.3)
    assert p.on_proposals(plan(end_ne=(0.0, 3.0)), 0).ok  # due east; the drone faces north
    sps = _fly(p, 0.0, 1.0)
    yaws = [s.yaw_rad for s in sps]
    assert max(np.diff(yaws)) <= np.radians(40.0) * 0.05 + 1e-9
    assert max(np.hypot(s.north_m_s, s.east_m_s) for s in sps[:10]) <= 0.3 + 1e-9  # camera 70+ deg off the way


def test_a_plan_into_unseen_space_stops_before_it():
    p = pilot(max_speed_m_s=2.0)
    m = free_map()
    m.grid[1, 0:12, :] = 0  # the map has not seen beyond 1.0 m north of the drone (row 32 is the drone)
    m.grid[2, 0:12, :] = 1
    p.on_map(m)
    assert p.on_proposals(plan(end_ne=(3.0, 0.0)), 0).ok  # no obstacle: the plan is accepted
    sps = _fly(p, 0.0, 5.0)
    assert max(s.north_m for s in sps) < 1.05  # ... but flown only as far as the seen free space
    assert np.hypot(sps[-1].north_m_s, sps[-1].east_m_s) < 1e-6
