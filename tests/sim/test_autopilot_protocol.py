"""The running autopilot at the raw MAVLink level (a pymavlink client on 127.0.0.1, free ports):
commands and ACKs, addressing, malformed input, parameters, message requests and rates, offboard
refusal and the offboard-loss failsafe timing."""

import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from common.config import AutopilotConfig
from sim.autopilot import MockAutopilot
from sim.autopilot.client import MavlinkClient
from sim.autopilot.link import mavlink
from sim.autopilot.modes import FlightMode, mode_from_custom
from sim.autopilot.params import encode_value

pytestmark = pytest.mark.timeout(60)
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4


class Fixture:
    def __init__(self, params: dict[str, float] | None = None, **cfg: object) -> None:
        self.client = MavlinkClient()
        self.ap = MockAutopilot(AutopilotConfig(onboard_port=self.client.port, **cfg), params)  # type: ignore[arg-type]

    def start(self) -> "Fixture":
        self.ap.start()
        assert self.client.wait_for("HEARTBEAT", timeout_s=10.0) is not None
        return self

    def stop(self) -> None:
        self.ap.stop()
        self.client.close()


@pytest.fixture
def fx() -> Iterator[Fixture]:
    f = Fixture({"COM_OF_LOSS_T": 0.5}).start()
    yield f
    f.stop()


class Streamer:
    """Sends a position setpoint at 20 Hz from a thread (what MAVSDK's offboard plugin does)."""

    def __init__(self, client: MavlinkClient, down_m: float = -1.0) -> None:
        self.client, self.down_m = client, down_m
        self.last_sent_s = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.client.send_position_setpoint(0.0, 0.0, self.down_m)
            self.last_sent_s = time.monotonic()
            self._stop.wait(0.05)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.last_sent_s


class TestCommands:
    def test_unknown_command_is_unsupported_at_once(self, fx: Fixture) -> None:
        t0 = time.monotonic()
        assert fx.client.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == UNSUPPORTED
        assert time.monotonic() - t0 < 0.5  # MAVSDK's per-try timeout: it must not have to retry
        assert fx.client.command(31999) == UNSUPPORTED
        assert fx.ap.counters["unsupported_commands"] == 2

    def test_other_system_and_component_ignored(self, fx: Fixture) -> None:
        assert fx.client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_system=7, timeout_s=0.5) is None
        assert fx.client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_component=100, timeout_s=0.5) is None
        assert not fx.ap.armed
        assert fx.ap.counters["ignored_other_system"] == 1 and fx.ap.counters["ignored_other_component"] == 1
        fx.client.send_position_setpoint(0, 0, -1)  # target system 1 is fine
        fx.client.send(
            mavlink.MAVLink_set_position_target_local_ned_message(0, 9, 1, 1, 0x09F8, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)
        )
        time.sleep(0.2)
        assert fx.ap.counters["setpoints"] == 1 and fx.ap.counters["ignored_other_system"] == 2

    @pytest.mark.parametrize(
        "command,params",
        [
            (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.5,)),
            (mavlink.MAV_CMD_DO_SET_MODE, (float("nan"), 4, 3)),
            (mavlink.MAV_CMD_DO_SET_MODE, (1, 99, 0)),
            (mavlink.MAV_CMD_DO_SET_MODE, (0, 4, 3)),  # no custom-mode flag
            (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (float("nan"), 1000)),
            (mavlink.MAV_CMD_DO_SET_HOME, (0, 0, 0, 0, 200.0, 0, 0)),
        ],
    )
    def test_malformed_commands_denied(self, fx: Fixture, command: int, params: tuple) -> None:
        assert fx.client.command(command, *params) == DENIED
        assert fx.ap.counters["malformed_commands"] == 1

    def test_garbage_flood_does_not_stop_it(self, fx: Fixture) -> None:
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rng = np.random.default_rng(0)
        for _ in range(300):
            raw.sendto(rng.bytes(int(rng.integers(1, 300))), ("127.0.0.1", fx.ap.local_port))
        raw.sendto(b"\xfd" + b"\xff" * 20, ("127.0.0.1", fx.ap.local_port))
        raw.close()
        assert fx.client.arm() == ACCEPTED
        assert fx.ap.counters["onboard_rx_garbage"] >= 250  # a few random datagrams may hold a valid frame

    def test_request_message_and_capabilities(self, fx: Fixture) -> None:
        assert fx.client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
        ver = fx.client.wait_for("AUTOPILOT_VERSION", timeout_s=1.0)
        assert ver is not None and ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert fx.client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242) == ACCEPTED
        assert fx.client.wait_for("HOME_POSITION", timeout_s=1.0) is not None
        assert fx.client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345) == UNSUPPORTED

    def test_empty_mission_list_for_gcs(self, fx: Fixture) -> None:
        fx.client.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
        count = fx.client.wait_for("MISSION_COUNT", timeout_s=1.0)
        assert count is not None and count.count == 0 and count.target_system == 245

    def test_timesync_answered(self, fx: Fixture) -> None:
        fx.client.send(mavlink.MAVLink_timesync_message(0, 123456789))
        reply = fx.client.wait_for("TIMESYNC", lambda m: m.ts1 == 123456789, timeout_s=1.0)
        assert reply is not None and reply.tc1 > 0


class TestParams:
    def test_set_get_round_trip(self, fx: Fixture) -> None:
        c = fx.client
        c.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 1.7, mavlink.MAV_PARAM_TYPE_REAL32))
        echo = c.wait_for("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", 2.0)
        assert echo is not None and echo.param_value == pytest.approx(1.7)
        assert fx.ap.params["MIS_TAKEOFF_ALT"] == pytest.approx(1.7)
        back = c.param("MIS_TAKEOFF_ALT")
        assert back is not None and back.param_value == pytest.approx(1.7)

    def test_int_params_are_bytewise(self, fx: Fixture) -> None:
        c = fx.client
        c.send(
            mavlink.MAVLink_param_set_message(
                1, 1, b"COM_OBL_RC_ACT", encode_value(4, "i"), mavlink.MAV_PARAM_TYPE_INT32
            )
        )
        echo = c.wait_for("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT", 2.0)
        assert echo is not None and echo.param_type == mavlink.MAV_PARAM_TYPE_INT32
        assert echo.param_value == encode_value(4, "i") and fx.ap.params["COM_OBL_RC_ACT"] == 4

    def test_refused_value_echoes_the_old_one(self, fx: Fixture) -> None:
        c = fx.client
        c.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", -5.0, mavlink.MAV_PARAM_TYPE_REAL32))
        echo = c.wait_for("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", 2.0)
        assert echo is not None and echo.param_value == pytest.approx(2.5)
        assert fx.ap.counters["params_rejected"] == 1

    def test_unknown_name_gets_no_answer(self, fx: Fixture) -> None:
        assert fx.client.param("NO_SUCH_PARAM", timeout_s=0.5) is None
        assert fx.ap.counters["unknown_params"] == 1

    def test_list(self, fx: Fixture) -> None:
        fx.client.send(mavlink.MAVLink_param_request_list_message(1, 1))
        names: set[str] = set()
        count = 1
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and (not names or len(names) < count):
            for m in fx.client.poll():
                if m.get_type() == "PARAM_VALUE":
                    names.add(m.param_id)
                    count = m.param_count
        assert len(names) == count and {"COM_OF_LOSS_T", "MPC_XY_VEL_MAX", "RTL_RETURN_ALT"} <= names


class TestRates:
    def test_default_onboard_rates_within_10_percent(self, fx: Fixture) -> None:
        rates = fx.client.message_rates_hz(4.0)
        expected = {
            "ATTITUDE": 100,
            "ATTITUDE_QUATERNION": 50,
            "LOCAL_POSITION_NED": 30,
            "GLOBAL_POSITION_INT": 50,
            "ODOMETRY": 30,
            "ALTITUDE": 10,
            "EXTENDED_SYS_STATE": 5,
            "SYS_STATUS": 5,
        }
        for name, hz in expected.items():
            assert rates.get(name, 0) == pytest.approx(hz, rel=0.10), (name, rates)

    def test_set_message_interval(self, fx: Fixture) -> None:
        assert fx.client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 1e6 / 10) == ACCEPTED
        assert fx.client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1) == ACCEPTED
        assert fx.client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == FAILED  # PX4: FAILED
        rates = fx.client.message_rates_hz(3.0)
        assert rates["LOCAL_POSITION_NED"] == pytest.approx(10, rel=0.10)
        assert rates.get("ATTITUDE", 0) == 0
        assert fx.client.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 32) == ACCEPTED
        reply = fx.client.wait_for("MESSAGE_INTERVAL", timeout_s=1.0)
        assert reply is not None and reply.interval_us == 100_000


class TestOffboard:
    def test_refused_without_a_fresh_stream(self, fx: Fixture) -> None:
        c = fx.client
        assert c.arm() == ACCEPTED
        assert c.set_mode(FlightMode.OFFBOARD) == TEMPORARILY_REJECTED
        c.send_position_setpoint(0, 0, -1)
        time.sleep(0.8)  # older than COM_OF_LOSS_T = 0.5 s
        assert c.set_mode(FlightMode.OFFBOARD) == TEMPORARILY_REJECTED
        streamer = Streamer(c)
        time.sleep(0.2)
        assert c.set_mode(FlightMode.OFFBOARD) == ACCEPTED
        assert c.wait_mode(lambda m: m == FlightMode.OFFBOARD, 2.0) == FlightMode.OFFBOARD
        streamer.stop()

    def test_bad_setpoints_counted_and_not_flown(self, fx: Fixture) -> None:
        fx.client.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0x09F8, float("nan"), 0, -1, 0, 0, 0, 0, 0, 0, 0, 0
            )
        )
        fx.client.send(
            mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 3, 0x09F8, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)
        )
        time.sleep(0.2)
        assert fx.ap.counters["bad_setpoints"] == 2
        assert fx.client.set_mode(FlightMode.OFFBOARD) == TEMPORARILY_REJECTED

    # action -> (mode after loss, armed after loss)
    LOSS = {
        0: (FlightMode.POSCTL, True),
        1: (FlightMode.ALTCTL, True),
        2: (FlightMode.MANUAL, True),
        3: (FlightMode.RETURN, True),
        4: (FlightMode.LAND, True),
        5: (FlightMode.HOLD, True),
        6: (FlightMode.OFFBOARD, False),
        7: (FlightMode.OFFBOARD, False),
    }

    @pytest.mark.parametrize("action", sorted(LOSS))
    def test_loss_triggers_action_in_time(self, action: int) -> None:
        loss_s = 1.0 if action == 5 else 0.5  # the default COM_OF_LOSS_T once, shorter for the rest
        f = Fixture({"COM_OBL_RC_ACT": action, "COM_OF_LOSS_T": loss_s}).start()
        try:
            c = f.client
            streamer = Streamer(c)
            time.sleep(0.2)
            assert c.arm() == ACCEPTED
            assert c.set_mode(FlightMode.OFFBOARD) == ACCEPTED
            time.sleep(1.5)  # climbing towards 1 m
            assert f.ap.true_state()[0][2] < -0.3
            last_sent = streamer.stop()
            mode, armed = self.LOSS[action]
            hb = c.wait_for(
                "HEARTBEAT",
                lambda m: (
                    m.get_srcComponent() == 1
                    and (mode_from_custom(m.custom_mode) != FlightMode.OFFBOARD or not m.base_mode & 128)
                ),
                timeout_s=5.0,
            )
            assert hb is not None
            delay = time.monotonic() - last_sent
            assert loss_s - 0.05 < delay <= loss_s + 0.2
            assert mode_from_custom(hb.custom_mode) == mode
            assert bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) == armed
            assert c.wait_for("STATUSTEXT", lambda m: "Failsafe" in m.text, timeout_s=1.0) is not None
        finally:
            f.stop()
