import itertools

import numpy as np
import pytest

from common.config import PilotConfig
from common.messages import Command, Header, LocalMap, Proposals
from onboard.pilot import MAX_VELOCITY_STEP_M_S, MOMENTUM_S, Mode, Pilot, Sequences

S = 1_000_000_000  # ns per second
_SEQ = itertools.count(1)  # the ground station's sequence numbers only increase


def free_map(stamp_ns=0, seq=1) -> LocalMap:
    grid = np.zeros((4, 64, 64), np.uint8)
    grid[1] = 1
    return LocalMap(Header("drone1", seq, stamp_ns), grid, 0.05, 0.0, 0.0, 0.0, -1.0)


def plan(end_ne=(1.5, 0.0), stamp_ns=0, map_stamp_ns=0, chosen=0, seq=None, map_seq=1) -> Proposals:
    line = np.linspace([0.0, 0.0], end_ne, 16).astype(np.float32)
    wp = np.stack([line, line[:, ::-1]])
    return Proposals(
        Header("drone1", next(_SEQ) if seq is None else seq, stamp_ns),
        map_seq,
        wp,
        wp,
        np.array([0.9, 0.1], np.float32),
        chosen,
        5.0,
        -1.0,
        map_stamp_ns,
    )


def pilot(**kw) -> Pilot:
    kw.setdefault("link_hold_s", 100.0)  # these tests script the ground station's messages, not its heartbeat
    p = Pilot(PilotConfig(**kw), -1.0, np.zeros(2), 0.0, now_ns=0)
    p.on_map(free_map(), 0)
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
    p.on_map(m, 0)
    verdict = p.on_proposals(plan(), 0)
    assert not verdict.ok and verdict.code == "unsafe" and "obstacle" in verdict.reason
    assert p.counters["plans_refused"] == 1 and p.counters["refused_unsafe"] == 1
    assert p.mode == Mode.HOLD
    sp = p.setpoint(S // 10)
    assert (sp.north_m, sp.east_m, sp.north_m_s) == (0.0, 0.0, 0.0)


def test_a_drone_within_the_radius_of_a_wall_may_fly_away_from_it_only():
    p = pilot()
    m = free_map()
    m.grid[0, :, 35] = 1  # a wall 0.15 m east of the drone: inside its 0.25 m radius
    m.grid[1, :, 35] = 0
    p.on_map(m, 0)
    assert p.on_proposals(plan(end_ne=(1.5, 0.0)), 0).code == "unsafe"  # along the wall
    assert p.on_proposals(plan(end_ne=(0.0, 0.3)), 0).code == "unsafe"  # towards it
    assert p.on_proposals(plan(end_ne=(0.5, -1.0)), 0).ok  # away
    sps = [p.setpoint(int(t * S)) for t in np.arange(0.05, 0.95, 0.05)]  # within the plan timeout
    assert p.mode == Mode.FOLLOW and sps[-1].east_m < -0.1
    assert all(s.east_m <= 1e-9 for s in sps)  # never closer


def test_a_plan_that_starts_at_a_wall_the_drone_is_not_at_gets_no_escape():
    p = pilot(max_plan_age_s=5.0, plan_timeout_s=5.0)
    m = free_map()
    m.grid[0, :, 44] = 1  # a wall 0.6 m east of the drone
    m.grid[1, :, 44] = 0
    p.on_map(m, 0)
    # a forged plan that starts at the wall, 1 m north, and leads away from it: what the drone would fly is the
    # stitch from where it is over to that start first, and that is judged without the exception
    corner = np.array([[1.0, 0.55], [1.2, 0.375], [1.4, 0.2]])
    line = np.concatenate([corner, np.linspace([1.5, 0.2], [2.5, 0.2], 13)]).astype(np.float32)
    wp = np.stack([line, line])
    forged = Proposals(Header("drone1", next(_SEQ), 0), 1, wp, wp, np.array([0.9, 0.1], np.float32), 0, 5.0, -1.0, 0)
    assert p.on_proposals(forged, 0).ok  # the plan itself leaves the wall it starts at
    assert p.counters["stitch_refused_unsafe"] == 1 and p.mode == Mode.HOLD


def test_refuses_stale_and_unchosen_plans():
    p = pilot(max_plan_age_s=1.0)
    assert p.on_proposals(plan(map_stamp_ns=3 * S), 3 * S).code == "stale"  # published at 0: the stamp is ignored
    assert p.on_proposals(plan(chosen=-1), 0).code == "no_choice"
    q = Pilot(PilotConfig(), -1.0, np.zeros(2), 0.0, 0)
    assert q.on_proposals(plan(), 0).code == "no_map"


def test_no_fresh_plan_holds_but_keeps_streaming():
    p = pilot(plan_timeout_s=1.0, link_lost_s=10.0)
    p.on_proposals(plan(end_ne=(3.0, 0.0)), 0)
    for t in np.arange(0.0, 1.0, 0.05):
        p.setpoint(int(t * S))
    moving = p.setpoint(int(0.99 * S))
    braking = _fly(p, 1.05, 2.5)
    assert p.mode == Mode.HOLD and p.counters["plan_timeout"] == 1
    # it brakes along the plan at max_accel (the vehicle cannot stop dead), then holds still
    speeds = [moving.north_m_s] + [s.north_m_s for s in braking]
    assert all(0.0 <= b <= a and a - b <= 1.5 * 0.06 + 1e-9 for a, b in zip(speeds, speeds[1:], strict=False))
    assert speeds[-1] == 0.0 and all(s.east_m == 0.0 for s in braking)
    held = braking[-1]
    assert held.north_m == pytest.approx(moving.north_m + moving.north_m_s**2 / (2 * 1.5), abs=0.05)
    later = p.setpoint(5 * S)
    assert later.north_m == held.north_m and later.north_m_s == 0.0  # still streaming the same hold setpoint
    p.on_map(free_map(seq=2), 5 * S)
    assert p.on_proposals(plan(end_ne=(3.0, 0.0), map_seq=1), 5 * S).code == "stale"
    assert p.on_proposals(plan(end_ne=(3.0, 0.0), map_seq=2), 5 * S).ok  # a fresh plan resumes the flight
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
    p.on_map(free_map(stamp_ns=S, seq=2), S)
    p.on_proposals(plan(map_seq=2, map_stamp_ns=0), int(1.03 * S))  # the map's own stamp counts, not the copy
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


def test_replayed_plan_is_refused_and_counted():
    p = pilot()
    first = plan(end_ne=(3.0, 0.0))
    assert p.on_proposals(first, 0).ok
    assert p.on_proposals(first, S // 10).code == "replay"
    assert p.on_proposals(plan(seq=first.header.seq - 1), S // 10).code == "replay"
    assert p.counters["refused_replay"] == 2 and p.counters["plans_accepted"] == 1


def test_forged_plan_for_a_map_never_published_is_refused():
    """The attack that beat the old stamp check: a plan naming a map the drone never published, whatever its
    stamps say (map_stamp_ns=0 used to skip the age check)."""
    p = pilot()
    for forged in (plan(map_seq=999, map_stamp_ns=0), plan(map_seq=999, map_stamp_ns=1), plan(map_seq=0)):
        assert p.on_proposals(forged, 0).code == "unknown_map"
    assert p.counters["refused_unknown_map"] == 3 and p.mode == Mode.HOLD
    assert p.on_proposals(plan(map_seq=1), 0).ok  # the real map's plan still flies


def test_published_maps_are_bounded():
    p = pilot()
    for seq in range(2, 1000):
        p.on_map(free_map(seq=seq), 0)
    assert len(p.published) <= 256 and 999 in p.published and 1 not in p.published


def test_sequences_increase_per_sender():
    seqs = Sequences()
    assert seqs.fresh("operator", 5) and seqs.fresh("groundstation", 1)
    assert not seqs.fresh("operator", 5) and not seqs.fresh("operator", 4)
    assert seqs.fresh("operator", 6)


def _fly(p, t0_s, t1_s, dt_s=0.05):
    return [p.setpoint(int(t * S)) for t in np.arange(t0_s, t1_s, dt_s)]


def test_an_older_plan_is_flown_slower_and_always_stops_within_what_was_checked():
    peaks = []
    for age_s in (0.05, 0.6):
        p = pilot(max_speed_m_s=2.0, max_accel_m_s2=1.2, max_plan_age_s=1.0)
        p.on_map(free_map(stamp_ns=S), S)  # the map the plan answers: made and published at 1 s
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
    p.on_map(m, 0)
    assert p.on_proposals(plan(end_ne=(3.0, 0.0)), 0).ok  # no obstacle: the plan is accepted
    sps = _fly(p, 0.0, 5.0)
    assert max(s.north_m for s in sps) < 1.05  # ... but flown only as far as the seen free space
    assert np.hypot(sps[-1].north_m_s, sps[-1].east_m_s) < 1e-6


def test_a_plan_past_an_unseen_cell_stops_before_the_airframe_would_sweep_it():
    # one cell never seen free (a thin pole the camera never faced), 1.0 m on and 0.075 m beside the way: nothing is
    # occupied, so the plan is safe by its clearance; the airframe (0.15 m) would sweep the cell, so the drone
    # stops short of it, and without the airframe's width it flies past
    reached = []
    for airframe_m in (0.15, 0.0):
        p = pilot(max_speed_m_s=2.0, airframe_radius_m=airframe_m, plan_timeout_s=10.0, link_lost_s=10.0)
        m = free_map()
        m.grid[1, 11, 33], m.grid[2, 11, 33] = 0, 1  # centred 1.025 m north, 0.075 m east
        p.on_map(m, 0)
        assert p.on_proposals(plan(end_ne=(1.5, 0.0)), 0).ok
        reached.append(max(s.north_m for s in _fly(p, 0.0, 5.0)))
    assert reached[0] < 1.025 - 0.13 and reached[1] > 1.25  # (the plan's age slows it on: it creeps to the end)


def test_turned_away_from_the_way_the_drone_takes_nothing_beside_it_on_trust():
    # one unseen cell 0.125 m on and 0.125 m beside the way north, in the near field a forward camera cannot see:
    # facing north the drone takes the near field on trust and flies on (its airframe passes the cell 0.2 m off);
    # facing east (the way 90 deg off the camera) it moves only where its airframe's width has been seen free
    reached = []
    for yaw_rad in (0.0, np.pi / 2):
        cfg = PilotConfig(max_speed_m_s=2.0, plan_timeout_s=10.0, link_lost_s=10.0, link_hold_s=100.0)
        p = Pilot(cfg, -1.0, np.zeros(2), yaw_rad, now_ns=0)
        m = free_map()
        m.grid[1, 29, 34], m.grid[2, 29, 34] = 0, 1  # centred 0.125 m north, 0.125 m east
        p.on_map(m, 0)
        assert p.on_proposals(plan(end_ne=(1.5, 0.0)), 0).ok
        reached.append(max(s.north_m for s in _fly(p, 0.0, 5.0)))
    assert reached[0] > 1.25 and reached[1] < 0.06


def _plan_from(start_ne, end_ne, stamp_ns, map_seq=1) -> Proposals:
    line = np.linspace(start_ne, end_ne, 16).astype(np.float32)
    wp = np.stack([line, line])
    return Proposals(
        Header("drone1", next(_SEQ), stamp_ns), map_seq, wp, wp, np.array([0.9, 0.1], np.float32), 0, 5.0, -1.0, 0
    )


def _wide_open(p: Pilot) -> None:
    grid = np.zeros((4, 256, 256), np.uint8)
    grid[1] = 1  # 12.8 m seen free all round
    p.on_map(LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0), 0)


def test_a_sharp_turn_at_speed_is_entered_after_braking_along_the_plan_being_flown():
    p = pilot(max_speed_m_s=1.5, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0)
    _wide_open(p)
    assert p.on_proposals(plan(end_ne=(6.0, 0.0)), 0).ok
    sps = _fly(p, 0.0, 1.5)  # north at speed
    assert sps[-1].north_m_s > 1.0
    here = np.array([sps[-1].north_m, sps[-1].east_m])
    turn = []
    for k, t in enumerate(np.arange(1.5, 4.0, 0.05)):
        if k % 4 == 0:  # the ground station's new plans, each from where the drone is, due east
            at = np.array([turn[-1].north_m, turn[-1].east_m]) if turn else here
            assert p.on_proposals(_plan_from(at, at + [0.0, 2.5], int(t * S)), int(t * S)).ok
        if k == 0:
            assert p.counters["plans_deferred"] == 1
        turn.append(p.setpoint(int(t * S)))
    vel = np.array([[s.north_m_s, s.east_m_s] for s in [sps[-1], *turn]])
    # the setpoint's velocity never jumps: it brakes at max_accel, then turns with a step of at most the limit
    assert np.linalg.norm(np.diff(vel, axis=0), axis=1).max() <= 1.5 * 0.05 + MAX_VELOCITY_STEP_M_S + 1e-6
    assert turn[-1].east_m > here[1] + 0.5  # ... and then flies the turn
    v0 = sps[-1].north_m_s
    assert max(s.north_m for s in turn) < here[0] + v0 * v0 / (2 * 1.5) + 0.1  # braking distance, along the old plan
    assert max(abs(s.east_m) for s in turn if s.north_m < here[0] + 0.5) < 1e-6  # no sideways slide while braking


@pytest.mark.parametrize("turn_deg", [6.0, 20.0])
def test_a_turn_the_vehicle_can_fly_is_followed_at_once(turn_deg):
    p = pilot(max_speed_m_s=1.5, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0)
    _wide_open(p)
    assert p.on_proposals(plan(end_ne=(6.0, 0.0)), 0).ok
    sps = _fly(p, 0.0, 1.5)
    assert sps[-1].north_m_s > 1.4
    here = np.array([sps[-1].north_m, sps[-1].east_m])
    end = here + 2.5 * np.array([np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))])
    assert p.on_proposals(_plan_from(here, end, int(1.5 * S)), int(1.5 * S)).ok  # right, from where the setpoint is
    assert p.counters["plans_deferred"] == 0
    assert p.follower is not None and p.follower.trajectory.points_ne[-1] == pytest.approx(end)
    turn = [p.setpoint(int(t * S)) for t in np.arange(1.5, 2.5, 0.05)]
    heading_deg = np.degrees([np.arctan2(s.east_m_s, s.north_m_s) for s in turn])
    # joined along its velocity: the heading turns over a few ticks (no step to the plan's at once), swings past
    # it by at most half the turn (the 0.3 m curve back onto the plan) and then flies the plan
    assert heading_deg[0] < 0.75 * turn_deg and heading_deg.max() < 1.5 * turn_deg
    assert heading_deg[-1] == pytest.approx(turn_deg, abs=0.5)


def test_plans_arriving_between_ticks_do_not_hold_the_setpoint_back():
    p = pilot(max_speed_m_s=1.0, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0)
    _wide_open(p)
    assert p.on_proposals(plan(end_ne=(6.0, 0.0)), 0).ok
    sps = _fly(p, 0.0, 2.0)  # cruising at 1 m/s
    assert sps[-1].north_m_s == pytest.approx(1.0)
    start, t = sps[-1].north_m, 2.0
    for _ in range(20):  # a new plan 40 ms after each tick (the flight node streams one at once when it arrives)
        here = np.array([p.last_setpoint.north_m, p.last_setpoint.east_m])
        assert p.on_proposals(_plan_from(here, here + [4.0, 0.0], int((t + 0.04) * S)), int((t + 0.04) * S)).ok
        p.setpoint(int((t + 0.04) * S))
        p.setpoint(int((t + 0.05) * S))
        t += 0.05
    assert p.last_setpoint.north_m - start == pytest.approx(1.0 * (t - 1.95), abs=0.02)  # 1 m/s since the last tick


def test_a_path_past_a_wall_is_flown_slower_than_one_in_the_open():
    peaks = []
    for wall in (False, True):
        p = pilot(max_speed_m_s=1.8, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0)
        grid = np.zeros((4, 256, 256), np.uint8)
        if wall:
            grid[0, :, 134:140] = 1  # a wall along the way, 0.3 m east of it (the drone is at column 128)
        grid[1] = 1 - grid[0]
        p.on_map(LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0), 0)
        assert p.on_proposals(plan(end_ne=(5.0, 0.0)), 0).ok
        peaks.append(max(s.north_m_s for s in _fly(p, 0.0, 4.0)))
    assert peaks[0] > 1.7  # in the open: full speed
    assert peaks[1] <= 0.6 + 2.4 * (0.3 - 0.25) + 1e-6  # 0.3 m from the wall: 0.72 m/s


def test_a_plan_whose_stitch_to_the_flown_on_setpoint_would_cut_a_corner_is_not_followed():
    p = pilot(max_speed_m_s=1.0, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0)
    grid = np.zeros((4, 256, 256), np.uint8)
    grid[0, 68:122, 134:152] = 1  # a block north 0.3-3 m, east 0.3-1.2 m (row 128 / column 128 is the origin)
    grid[1] = 1 - grid[0]
    p.on_map(LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0), 0)
    assert p.on_proposals(plan(end_ne=(1.5, 0.0)), 0).ok  # north along the block's west face, 0.3 m off it
    sps = _fly(p, 0.0, 1.0)
    here = np.array([sps[-1].north_m, sps[-1].east_m])
    assert here[0] > 0.4
    # a plan made back at the origin, east along the block's south face (0.3 m off it), then north past it;
    # from the setpoint, 0.4 m or more further north, its stitch runs back along the face at less than 0.25 m
    east = np.concatenate([np.linspace([0.0, 0.0], [0.0, 1.6], 12), np.linspace([0.2, 1.6], [1.5, 1.6], 4)])
    wp = np.stack([east, east]).astype(np.float32)
    late = Proposals(Header("drone1", next(_SEQ), S), 1, wp, wp, np.array([0.9, 0.1], np.float32), 0, 5.0, -1.0, 0)
    assert p.on_proposals(late, S).ok  # safe as planned
    _fly(p, 1.0, 3.0)
    assert p.counters["stitch_refused_unsafe"] >= 1
    assert p.follower is None or p.follower.trajectory.points_ne[-1][1] == pytest.approx(0.0)  # not switched to it


def test_the_vehicle_lagging_along_its_path_is_on_it_and_one_beside_it_is_off_it():
    p = pilot(max_speed_m_s=1.0, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0)
    _wide_open(p)
    assert p.on_proposals(plan(end_ne=(6.0, 0.0)), 0).ok
    sps = _fly(p, 0.0, 2.0)
    behind = np.array([sps[-8].north_m, sps[-8].east_m])  # where the setpoint was 0.35 s ago
    p.on_vehicle(behind, 2 * S)
    assert p.tracking_m == pytest.approx(0.0, abs=1e-9)
    p.on_vehicle(behind + [0.0, 0.2], 2 * S)
    assert p.tracking_m == pytest.approx(0.2)
    p.on_vehicle(np.array([np.nan, 0.0]), 2 * S)  # a broken estimate is not a position
    assert p.tracking_m == pytest.approx(0.2)
    assert p.max_tracking_m == pytest.approx(0.2)


def test_a_vehicle_blown_off_its_path_past_a_wall_is_slowed_until_it_is_back():
    p = pilot(max_speed_m_s=1.8, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0, link_lost_s=100.0)
    grid = np.zeros((4, 256, 256), np.uint8)
    grid[0, :, 137:143] = 1  # a wall along the way, 0.45 m east of it
    grid[1] = 1 - grid[0]
    p.on_map(LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0), 0)
    assert p.on_proposals(plan(end_ne=(6.0, 0.0)), 0).ok
    sps = _fly(p, 0.0, 1.5)
    cruise = sps[-1].north_m_s
    assert cruise == pytest.approx(0.6 + 2.4 * (0.45 - 0.25), abs=0.02)
    for t in np.arange(1.5, 2.0, 0.05):  # the vehicle 0.15 m east of its setpoints, towards the wall
        p.on_vehicle(np.array([p.last_setpoint.north_m, 0.15]), int(t * S))
        slowed = p.setpoint(int(t * S))
    assert slowed.north_m_s == pytest.approx(0.6 + 2.4 * (0.30 - 0.25), abs=0.02)
    for t in np.arange(2.0, 2.5, 0.05):  # back on the path
        p.on_vehicle(np.array([p.last_setpoint.north_m, 0.0]), int(t * S))
        again = p.setpoint(int(t * S))
    assert again.north_m_s == pytest.approx(cruise, abs=0.02)


def test_the_newest_maps_clearance_is_computed_once_for_all_the_plans_judged_on_it(monkeypatch):
    import onboard.pilot as pilot_module

    calls = []
    real = pilot_module.clearance_map_m
    monkeypatch.setattr(pilot_module, "clearance_map_m", lambda m: calls.append(m.header.seq) or real(m))
    p = pilot(max_speed_m_s=1.0, max_plan_age_s=5.0, plan_timeout_s=5.0)
    for k in range(3):  # judged, stitched, followed: three plans on one map
        assert p.on_proposals(plan(end_ne=(1.5 + 0.1 * k, 0.0)), k * 10_000_000).ok
    assert calls == [1]
    p.on_map(free_map(seq=2), 50_000_000)
    assert p.on_proposals(plan(end_ne=(1.5, 0.0), map_seq=2), 60_000_000).ok
    assert calls == [1, 2]


def test_land_at_speed_brakes_along_the_plan_before_the_autopilot_is_told_to_land():
    """The autopilot's own landing brakes straight on from where it starts: round a bend that is off the plan."""
    p = pilot(max_speed_m_s=1.5, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0, link_lost_s=100.0)
    _wide_open(p)
    bend = np.concatenate([np.linspace([0.0, 0.0], [2.0, 0.0], 9)[:-1], np.linspace([2.0, 0.0], [2.0, 3.0], 9)])
    wp = np.stack([bend, bend]).astype(np.float32)
    props = Proposals(Header("drone1", next(_SEQ), 0), 1, wp, wp, np.array([0.9, 0.1], np.float32), 0, 5.0, -1.0, 0)
    assert p.on_proposals(props, 0).ok
    _fly(p, 0.0, 1.6)
    moving = p.last_setpoint
    assert np.hypot(moving.north_m_s, moving.east_m_s) > 1.0 and not p.stopped
    p.on_command(Command(Header("drone1", 9, 0), "land"))
    assert p.mode == Mode.LAND and not p.stopped  # still braking: not yet the autopilot's to land
    sps = _fly(p, 1.6, 4.0)
    assert p.stopped and np.hypot(sps[-1].north_m_s, sps[-1].east_m_s) == 0.0
    for s in sps:  # every setpoint on the plan (within the stitch's curve), none past the bend straight on
        d = min(
            np.hypot(*(np.array([s.north_m, s.east_m]) - q))
            for q in np.linspace(bend[:-1], bend[1:], 20).reshape(-1, 2)
        )
        assert d < 0.12
    assert max(s.north_m for s in sps) < 2.0 + 0.12


def _past_a_wall(p: Pilot) -> None:
    grid = np.zeros((4, 256, 256), np.uint8)
    grid[0, :, 136:142] = 1  # a wall along the way, 0.4-0.7 m east of it (the drone is at column 128)
    grid[1] = 1 - grid[0]
    p.on_map(LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0), 0)


@pytest.mark.parametrize("wall", [False, True])
def test_a_vehicle_sliding_towards_a_wall_is_braked_back_towards_its_setpoint(wall):
    p = pilot(max_speed_m_s=1.0, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0)
    _past_a_wall(p) if wall else _wide_open(p)
    assert p.on_proposals(plan(end_ne=(5.0, 0.0)), 0).ok  # north, 0.4 m from the wall
    sps = _fly(p, 0.0, 2.0)
    t = 2.0
    for k in range(5):  # the vehicle 0.1 m east of its setpoint and sliding east at 0.6 m/s, towards the wall
        here = np.array([sps[-1].north_m, sps[-1].east_m + 0.1 + 0.03 * k])
        p.on_vehicle(here, int(t * S))
        sps.append(p.setpoint(int(t * S)))
        t += 0.05
    east_accel = sps[-1].east_m_s2
    if wall:  # braked west, against the slide: 0.6 m/s / MOMENTUM_S
        assert east_accel == pytest.approx(-0.6 / MOMENTUM_S, rel=0.05) and p.counters["momentum_brakes"] >= 1
    else:  # in the open the autopilot takes it back at its own pace
        assert abs(east_accel) < 1e-6 and p.counters["momentum_brakes"] == 0


def test_a_vehicle_near_a_wall_moving_away_from_it_is_not_braked():
    p = pilot(max_speed_m_s=1.0, max_accel_m_s2=1.5, max_plan_age_s=5.0, plan_timeout_s=5.0)
    _past_a_wall(p)
    assert p.on_proposals(plan(end_ne=(5.0, 0.0)), 0).ok
    sps = _fly(p, 0.0, 2.0)
    t = 2.0
    for k in range(5):  # 0.2 m from the wall, nearer than the plans pass, but going back west at 0.6 m/s
        p.on_vehicle(np.array([sps[-1].north_m, 0.2 - 0.03 * k]), int(t * S))
        sps.append(p.setpoint(int(t * S)))
        t += 0.05
    assert p.counters["momentum_brakes"] == 0 and abs(sps[-1].east_m_s2) < 1e-6
