"""Telemetry builders (every message packs and carries the state) and the stream scheduler."""

import math

import numpy as np
import pytest

from sim.autopilot.dynamics import RigidState
from sim.autopilot.link import mavlink
from sim.autopilot.modes import FlightMode
from sim.autopilot.telemetry import BUILDERS, ID, ONBOARD_RATES_HZ, Origin, Snapshot, Streams, build


def snapshot(armed: bool = True, mode: FlightMode = FlightMode.OFFBOARD) -> Snapshot:
    state = RigidState(
        np.array([10.0, -5.0, -2.0]), np.array([1.0, 0.5, -0.2]), np.zeros(3), 0.05, -0.1, 1.2, np.zeros(3), 0.0, False
    )
    return Snapshot(1234, 1_700_000_000_000_000, state, armed, mode, 2, np.zeros(3), Origin(), True, 16.2, 100)


class TestBuilders:
    @pytest.mark.parametrize("msg_id", sorted(BUILDERS))
    def test_every_message_packs_and_decodes(self, msg_id: int) -> None:
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        data = build(msg_id, snapshot()).pack(enc)
        (msg,) = mavlink.MAVLink(None).parse_buffer(data)
        assert msg.get_msgId() == msg_id and data[0] == 0xFD  # MAVLink 2

    def test_heartbeat_px4_quadrotor_armed_offboard(self) -> None:
        hb = build(ID["HEARTBEAT"], snapshot())
        assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.base_mode & 1
        assert hb.custom_mode == 6 << 16
        disarmed = build(ID["HEARTBEAT"], snapshot(armed=False))
        assert not disarmed.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED

    def test_local_and_global_position(self) -> None:
        lp = build(ID["LOCAL_POSITION_NED"], snapshot())
        assert (lp.x, lp.y, lp.z, lp.vx) == pytest.approx((10.0, -5.0, -2.0, 1.0))
        gp = build(ID["GLOBAL_POSITION_INT"], snapshot())
        assert gp.relative_alt == 2000 and gp.lat > Origin().lat_deg * 1e7 and gp.lon < Origin().lon_deg * 1e7
        back = Origin().to_local(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt * 1e-3)
        assert np.allclose(back, [10.0, -5.0, -2.0], atol=0.02)

    def test_attitude_quaternion_matches_euler(self) -> None:
        q = build(ID["ATTITUDE_QUATERNION"], snapshot())
        yaw = math.atan2(2 * (q.q1 * q.q4 + q.q2 * q.q3), 1 - 2 * (q.q3**2 + q.q4**2))
        assert yaw == pytest.approx(1.2, abs=1e-6)

    def test_sys_status_health_and_prearm(self) -> None:
        s = build(ID["SYS_STATUS"], snapshot())
        assert s.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
        assert s.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_GPS


class TestStreams:
    def test_rates_exact_over_time(self) -> None:
        streams = Streams(ONBOARD_RATES_HZ, 250.0)
        counts: dict[int, int] = {}
        for i in range(250 * 10):  # 10 s at 250 Hz
            for msg_id in streams.due(i / 250.0):
                counts[msg_id] = counts.get(msg_id, 0) + 1
        for msg_id, hz in ONBOARD_RATES_HZ.items():
            assert counts.get(msg_id, 0) == pytest.approx(10 * hz, abs=1), msg_id

    def test_set_interval(self) -> None:
        streams = Streams(ONBOARD_RATES_HZ, 250.0)
        assert streams.set_interval_us(ID["ATTITUDE"], 200_000)
        assert streams.interval_s(ID["ATTITUDE"]) == pytest.approx(0.2)
        assert streams.set_interval_us(ID["ATTITUDE"], 100)  # faster than the loop: capped
        assert streams.interval_s(ID["ATTITUDE"]) == pytest.approx(1 / 250)
        assert streams.set_interval_us(ID["ATTITUDE"], -1) and streams.interval_s(ID["ATTITUDE"]) == 0
        assert streams.set_interval_us(ID["ATTITUDE"], 0)
        assert streams.interval_s(ID["ATTITUDE"]) == pytest.approx(0.01)
        assert not streams.set_interval_us(99999, 1000)

    def test_stall_does_not_burst(self) -> None:
        streams = Streams({ID["ATTITUDE"]: 100.0}, 250.0)
        streams.due(0.0)
        assert len(streams.due(5.0)) == 1 and streams.due(5.001) == []
