"""MockAutopilot as an object: its links (onboard + GCS), initial pose and true state, config and
port errors, and the true state published on Zenoh sim/state."""

import socket
import time

import numpy as np
import pytest

from common.config import AutopilotConfig
from common.messages import SIM_STATE, VehicleState
from common.transport import Transport, loopback_pair_configs
from sim.autopilot import AutopilotError, MockAutopilot
from sim.autopilot.client import MavlinkClient

pytestmark = pytest.mark.timeout(60)
ACCEPTED = 0


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Fixture:
    def __init__(self, **cfg: object) -> None:
        self.client = MavlinkClient()
        self.ap = MockAutopilot(AutopilotConfig(onboard_port=self.client.port, **cfg))  # type: ignore[arg-type]

    def start(self) -> "Fixture":
        self.ap.start()
        assert self.client.wait_for("HEARTBEAT", timeout_s=10.0) is not None
        return self

    def stop(self) -> None:
        self.ap.stop()
        self.client.close()


class TestLinksAndState:
    def test_gcs_link_gets_telemetry_and_commands(self) -> None:
        gcs = MavlinkClient()
        f = Fixture(gcs_port=gcs.port).start()
        try:
            assert gcs.wait_for("HEARTBEAT", timeout_s=3.0) is not None
            assert gcs.arm() == ACCEPTED and f.ap.armed
            rates = gcs.message_rates_hz(2.0)
            assert rates.get("ATTITUDE", 0) == pytest.approx(15, rel=0.15)
            assert "ATTITUDE_QUATERNION" not in rates
            assert f.ap.gcs_local_port > 0
        finally:
            f.stop()
            gcs.close()

    def test_initial_pose_and_true_state(self) -> None:
        f = Fixture()
        f.ap.set_initial_pose([3.0, 4.0, -0.5], np.pi / 2)
        f.start()
        try:
            lp = f.client.wait_for("LOCAL_POSITION_NED", timeout_s=2.0)
            assert lp is not None and (lp.x, lp.y, lp.z) == pytest.approx((3.0, 4.0, -0.5))
            pos, vel, q, stamp_ns = f.ap.true_state()
            assert np.allclose(pos, [3, 4, -0.5]) and np.allclose(vel, 0)
            assert 2 * np.arctan2(q[3], q[0]) == pytest.approx(np.pi / 2)
            assert abs(stamp_ns - time.time_ns()) < 1e9
            with pytest.raises(AutopilotError):
                f.ap.set_initial_pose([0, 0, 0])
        finally:
            f.stop()

    def test_bad_config_and_busy_port(self) -> None:
        with pytest.raises(AutopilotError):
            MockAutopilot(AutopilotConfig(sim_rate_hz=5.0))
        f = Fixture().start()
        try:
            clash = MockAutopilot(AutopilotConfig(onboard_port=f.client.port, local_port=f.ap.local_port))
            with pytest.raises(AutopilotError, match="cannot bind"):
                clash.start()
        finally:
            f.stop()

    def test_true_state_on_zenoh(self) -> None:
        pub_cfg, sub_cfg = loopback_pair_configs(free_tcp_port())
        with Transport(pub_cfg) as pub, Transport(sub_cfg) as sub:
            got: list[VehicleState] = []
            sub.subscribe(SIM_STATE, got.append)
            client = MavlinkClient()
            ap = MockAutopilot(AutopilotConfig(onboard_port=client.port, state_hz=50.0), transport=pub)
            ap.set_initial_pose([1.0, 2.0, 0.0], 0.0)
            ap.start()
            try:
                deadline = time.monotonic() + 10.0
                while not got and time.monotonic() < deadline:
                    time.sleep(0.05)
                n0, t0 = len(got), time.monotonic()
                time.sleep(2.0)
                rate = (len(got) - n0) / (time.monotonic() - t0)
            finally:
                ap.stop()
                client.close()
        assert got, "no sim/state received"
        assert rate == pytest.approx(50.0, rel=0.10)
        assert np.allclose(got[-1].position_ned_m, [1.0, 2.0, 0.0]) and got[-1].header.seq > got[0].header.seq
