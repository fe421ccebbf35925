"""Mission plans (upload state machine, checks), geofence containment, the FTP server's answers, PX4's
takeoff and NaN/inf rules, and the mission executor in simulated time."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.autopilot import dynamics, ftp, geofence
from sim.autopilot import mission as m
from sim.autopilot.commander import Commander, LandedState, Result
from sim.autopilot.modes import FlightMode
from sim.autopilot.params import Params
from sim.autopilot.telemetry import Origin

ORIGIN = Origin()


def item(
    seq: int,
    command: int = m.NAV_WAYPOINT,
    lat: float = 47.3978,
    lon: float = 8.5456,
    alt: float = 10.0,
    p1: float = 0.0,
    p2: float = 0.0,
    frame: int = m.FRAME_GLOBAL_RELATIVE_ALT_INT,
    mtype: int = 0,
) -> m.Item:
    return m.Item(seq, frame, command, 0, 1, p1, p2, 0.0, math.nan, round(lat * 1e7), round(lon * 1e7), alt, mtype)


class TestUpload:
    def test_full_upload_and_download(self) -> None:
        plans = m.Plans()
        assert plans.begin_upload(m.MissionType.MISSION, 2, (255, 190), 0.0)
        assert plans.receive_item(item(0), 0.1) == 1
        assert plans.receive_item(item(1), 0.2) is None
        assert len(plans.plans[m.MissionType.MISSION]) == 2 and plans.get(m.MissionType.MISSION, 1).seq == 1
        assert plans.get(m.MissionType.MISSION, 0).current == 1

    def test_out_of_order_item_asks_again(self) -> None:
        plans = m.Plans()
        plans.begin_upload(m.MissionType.MISSION, 2, (1, 1), 0.0)
        assert plans.receive_item(item(1), 0.1) == 0  # the sender missed our request for 0

    def test_count_zero_clears(self) -> None:
        plans = m.Plans()
        plans.begin_upload(m.MissionType.MISSION, 1, (1, 1), 0.0)
        plans.receive_item(item(0), 0.0)
        assert not plans.begin_upload(m.MissionType.MISSION, 0, (1, 1), 0.0)
        assert plans.plans[m.MissionType.MISSION] == []

    def test_bad_item_aborts_and_keeps_old_plan(self) -> None:
        plans = m.Plans()
        plans.begin_upload(m.MissionType.MISSION, 1, (1, 1), 0.0)
        plans.receive_item(item(0), 0.0)
        plans.begin_upload(m.MissionType.MISSION, 2, (1, 1), 0.0)
        with pytest.raises(m.MissionError) as err:
            plans.receive_item(item(0, command=31999), 0.0)
        assert err.value.result == m.MissionResult.UNSUPPORTED
        assert len(plans.plans[m.MissionType.MISSION]) == 1 and plans.upload is None

    @pytest.mark.parametrize(
        "bad,result",
        [
            (item(0, p1=math.inf), m.MissionResult.INVALID_PARAM1),
            (item(0, alt=math.nan), m.MissionResult.INVALID_PARAM7),
            (item(0, lat=91.0), m.MissionResult.INVALID_PARAM5_X),
            (item(0, frame=1), m.MissionResult.UNSUPPORTED_FRAME),
            (item(0, command=m.NAV_FENCE_POLYGON_VERTEX_INCLUSION, p1=2, mtype=1), m.MissionResult.INVALID_PARAM1),
        ],
    )
    def test_checks(self, bad: m.Item, result: m.MissionResult) -> None:
        with pytest.raises(m.MissionError) as err:
            m.check_item(bad, m.MissionType(bad.mission_type))
        assert err.value.result == result

    def test_fence_item_in_mission_plan_refused(self) -> None:
        with pytest.raises(m.MissionError):
            m.check_item(item(0, command=m.NAV_FENCE_CIRCLE_INCLUSION, p1=5), m.MissionType.MISSION)

    def test_polygon_with_too_few_vertices_refused_at_the_end(self) -> None:
        plans = m.Plans()
        plans.begin_upload(m.MissionType.FENCE, 3, (1, 1), 0.0)
        for seq in range(2):
            plans.receive_item(item(seq, m.NAV_FENCE_POLYGON_VERTEX_INCLUSION, p1=4, mtype=1), 0.0)
        with pytest.raises(m.MissionError):
            plans.receive_item(item(2, m.NAV_FENCE_CIRCLE_INCLUSION, p1=4, mtype=1), 0.0)

    @settings(max_examples=300, deadline=None)
    @given(
        seq=st.integers(0, 70000),
        frame=st.integers(0, 255),
        command=st.integers(0, 65535),
        params=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=5, max_size=5),
        x=st.integers(-(2**31), 2**31 - 1),
        y=st.integers(-(2**31), 2**31 - 1),
        mtype=st.integers(0, 2),
    )
    def test_fuzz_items_never_crash(
        self, seq: int, frame: int, command: int, params: list[float], x: int, y: int, mtype: int
    ) -> None:
        plans = m.Plans()
        plans.begin_upload(m.MissionType(mtype), 1, (1, 1), 0.0)
        it = m.Item(seq, frame, command, 0, 1, *params[:4], x, y, params[4], mtype)
        try:
            plans.receive_item(it, 0.0)
        except m.MissionError as exc:
            assert isinstance(exc.result, m.MissionResult)


class TestGeofence:
    square = geofence.Polygon(np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]]), True)

    def test_inside_any_inclusion_outside_every_exclusion(self) -> None:
        far_circle = geofence.Circle(np.array([1000.0, 0.0]), 0.0, True)  # the MAVSDK example's zero circle
        hole = geofence.Circle(np.array([5.0, 5.0]), 2.0, False)
        fence = geofence.Fence((self.square, far_circle, hole))
        assert not fence.breached(np.array([0.0, 0.0, -2.0]))
        assert fence.breached(np.array([11.0, 0.0, -2.0]))
        assert fence.breached(np.array([5.5, 5.0, -2.0]))  # in the exclusion circle

    def test_empty_and_limits(self) -> None:
        assert not geofence.Fence().breached(np.array([1e4, 0.0, 0.0]))
        assert geofence.breached_limits(np.array([30.0, 0.0, 0.0]), np.zeros(3), 25.0, 0.0)
        assert geofence.breached_limits(np.array([0.0, 0.0, -12.0]), np.zeros(3), 0.0, 10.0)
        assert not geofence.breached_limits(np.array([30.0, 0.0, -50.0]), np.zeros(3), 0.0, 0.0)

    def test_from_items(self) -> None:
        pts = [(47.3976, 8.5454), (47.3979, 8.5454), (47.3979, 8.5458), (47.3976, 8.5458)]
        items = [
            item(i, m.NAV_FENCE_POLYGON_VERTEX_EXCLUSION, lat, lon, p1=4, mtype=1) for i, (lat, lon) in enumerate(pts)
        ]
        fence = geofence.from_items(items, lambda lat, lon: tuple(ORIGIN.to_local(lat, lon, 0.0)[:2]))
        assert len(fence.areas) == 1 and not fence.areas[0].inclusion
        assert fence.breached(ORIGIN.to_local(47.39775, 8.5456, 490.0))


class TestFtp:
    def request(self, opcode: int, seq: int = 7, path: bytes = b"@PARAM/param.pck") -> ftp.Packet:
        return ftp.decode(ftp.encode(ftp.Packet(seq, 0, opcode, len(path), 0, 0, 0, path)))

    def test_open_is_file_not_found_at_once(self) -> None:
        reply = ftp.answer(self.request(ftp.Op.OPEN_FILE_RO))
        assert (reply.opcode, reply.req_opcode, reply.seq_number, reply.data) == (
            ftp.Op.NAK,
            ftp.Op.OPEN_FILE_RO,
            8,
            bytes([ftp.Err.FILE_NOT_FOUND]),
        )

    @pytest.mark.parametrize(
        "opcode,err",
        [
            (ftp.Op.LIST_DIRECTORY, ftp.Err.FILE_NOT_FOUND),
            (ftp.Op.READ_FILE, ftp.Err.INVALID_SESSION),
            (ftp.Op.CREATE_FILE, ftp.Err.FILE_PROTECTED),
            (77, ftp.Err.UNKNOWN_COMMAND),
        ],
    )
    def test_other_requests(self, opcode: int, err: ftp.Err) -> None:
        assert ftp.answer(self.request(opcode)).data == bytes([err])

    def test_reset_is_acked(self) -> None:
        assert ftp.answer(self.request(ftp.Op.RESET_SESSIONS)).opcode == ftp.Op.ACK

    def test_round_trip_and_short_payload(self) -> None:
        p = self.request(ftp.Op.OPEN_FILE_RO, seq=65535)
        assert p.path == "@PARAM/param.pck" and len(ftp.encode(p)) == ftp.PAYLOAD_LEN
        assert ftp.answer(p).seq_number == 0  # wraps at 16 bits
        with pytest.raises(ftp.FtpError):
            ftp.decode(b"\x00" * 5)

    @settings(max_examples=300, deadline=None)
    @given(st.binary(min_size=0, max_size=300))
    def test_fuzz_decode_answer(self, raw: bytes) -> None:
        try:
            p = ftp.decode(raw)
        except ftp.FtpError:
            return
        reply = ftp.answer(p)
        assert len(ftp.encode(reply)) == ftp.PAYLOAD_LEN and reply.opcode in (ftp.Op.ACK, ftp.Op.NAK)


class Sim:
    """Commander + dynamics in simulated time (no sockets)."""

    def __init__(self, **params: float) -> None:
        self.params = Params({"MIS_TAKEOFF_ALT": 2.0, "MPC_TKO_SPEED": 3.0, **params})
        self.state = dynamics.RigidState.at_rest(np.zeros(3), 0.0)
        self.c = Commander(self.params, np.zeros(3), 0.0, ORIGIN)
        self.limits = dynamics.Limits.from_params(self.params)
        self.t = 0.0

    def run(self, seconds: float, dt: float = 0.01) -> None:
        for _ in range(int(seconds / dt)):
            self.state = dynamics.step(self.state, self.c.update(self.t, self.state), self.limits, dt)
            self.t += dt

    def upload(self, items: list[m.Item], mtype: m.MissionType = m.MissionType.MISSION) -> None:
        self.c.plans.begin_upload(mtype, len(items), (1, 1), self.t)
        for it in items:
            self.c.plans.receive_item(it, self.t)
        if mtype == m.MissionType.FENCE:
            self.c.load_fence()


class TestCommanderRules:
    def test_takeoff_below_minimum_is_raised_not_denied(self) -> None:
        s = Sim()
        s.c.arm(0.0, s.state)
        assert (
            s.c.takeoff(0.0, s.state, altitude_amsl_m=3.0, home_amsl_m=488.0) == Result.ACCEPTED
        )  # MAVProxy `takeoff 3`
        s.run(4.0)
        assert -s.state.position_ned_m[2] == pytest.approx(2.0, abs=0.15)
        assert any("minimum takeoff altitude" in e.text for e in s.c.events)

    def test_mission_flies_takeoff_waypoint_land(self) -> None:
        s = Sim(NAV_ACC_RAD=1.0, COM_DISARM_LAND=0.5)
        wp = ORIGIN.to_global(np.array([8.0, 0.0, 0.0]))
        s.upload(
            [
                item(0, m.NAV_TAKEOFF, 0.0, 0.0, 3.0),
                item(1, m.DO_CHANGE_SPEED, 0.0, 0.0, 0.0, p1=1, p2=3.0, frame=m.FRAME_MISSION),
                item(2, lat=wp[0], lon=wp[1], alt=3.0),
                item(3, m.NAV_LAND, 0.0, 0.0, 0.0),
            ]
        )
        s.c.arm(0.0, s.state)
        assert s.c.set_mode(0.0, s.state, FlightMode.MISSION) == Result.ACCEPTED
        s.run(20.0)
        assert s.c.mission_reached[:3] == [0, 1, 2] and s.c.mission_finished
        assert s.c.landed_state == LandedState.ON_GROUND and not s.c.armed
        assert s.state.position_ned_m[0] == pytest.approx(8.0, abs=1.0)

    def test_mission_needs_a_plan(self) -> None:
        s = Sim()
        assert s.c.set_mode(0.0, s.state, FlightMode.MISSION) == Result.DENIED

    def test_geofence_breach_returns(self) -> None:
        s = Sim(GF_ACTION=3)
        s.c.arm(0.0, s.state)
        s.c.takeoff(0.0, s.state)
        s.run(3.0)
        assert s.c.reposition(s.t, s.state, np.array([20.0, 0.0, np.nan]), 3.0, math.nan) == Result.ACCEPTED
        s.params.set("GF_MAX_HOR_DIST", 5.0)  # the fence appears while flying out
        assert s.c.fence_ok
        s.run(4.0)
        assert s.c.mode == FlightMode.RETURN and s.c.failsafe == "geofence" and not s.c.fence_ok

    def test_reposition_outside_fence_denied(self) -> None:
        s = Sim(GF_MAX_HOR_DIST=5.0)
        s.c.arm(0.0, s.state)
        s.c.takeoff(0.0, s.state)
        s.run(3.0)
        assert s.c.reposition(s.t, s.state, np.array([20.0, 0.0, np.nan]), 3.0, math.nan) == Result.DENIED

    def test_orbit_nan_fields_take_defaults(self) -> None:
        s = Sim()
        s.c.arm(0.0, s.state)
        s.c.takeoff(0.0, s.state)
        s.run(3.0)
        nan3 = np.full(3, np.nan)
        assert s.c.orbit(s.t, s.state, nan3, math.nan, math.nan, math.nan) == Result.ACCEPTED
        assert s.c.mode == FlightMode.ORBIT
        assert s.c.orbit(s.t, s.state, nan3, 5.0, math.nan, 9.0) == Result.DENIED  # no yaw behaviour 9

    def test_manual_modes_need_rc_and_rc_loss_fails_safe(self) -> None:
        from sim.autopilot.navigator import Sticks

        s = Sim(NAV_RCL_ACT=3)
        s.c.arm(0.0, s.state)
        s.c.takeoff(0.0, s.state)
        s.run(3.0)
        assert s.c.set_mode(s.t, s.state, FlightMode.POSCTL) == Result.DENIED  # "no RC"
        s.c.manual_control(s.t, Sticks())
        assert s.c.set_mode(s.t, s.state, FlightMode.POSCTL) == Result.ACCEPTED
        s.run(1.0)
        assert s.c.mode == FlightMode.LAND and s.c.failsafe == "rc lost"


class TestAttitudeSetpoint:
    def test_level_hover_thrust_holds_and_roll_accelerates_right(self) -> None:
        from sim.autopilot.offboard import AttitudeSetpoint, SetpointError, attitude_to_target

        level = attitude_to_target(AttitudeSetpoint(0x07, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5), 0.5)
        assert np.allclose(level.accel_ned_m_s2, 0.0, atol=1e-9)
        half = math.radians(15.0)
        rolled = attitude_to_target(
            AttitudeSetpoint(0x07, (math.cos(half), math.sin(half), 0.0, 0.0), (0.0, 0.0, 0.0), 0.5), 0.5
        )
        assert rolled.accel_ned_m_s2[1] > 2.0
        for bad in (
            AttitudeSetpoint(0x07, (math.nan, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5),
            AttitudeSetpoint(0x07, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), math.inf),
            AttitudeSetpoint(0x87, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5),
        ):
            with pytest.raises(SetpointError):
                attitude_to_target(bad, 0.5)
