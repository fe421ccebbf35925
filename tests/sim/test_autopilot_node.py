"""`forkpath autopilot`: --help documents ports, parameters and failsafes; it runs and stops; user errors."""

import threading

import pytest

from common.cli import main
from sim.autopilot.client import MavlinkClient

pytestmark = pytest.mark.timeout(60)


def test_help_documents_ports_params_failsafes(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["autopilot", "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for needle in (
        "14540",
        "14550",
        "udpin://127.0.0.1:14540",
        "MIS_TAKEOFF_ALT",
        "MPC_XY_VEL_MAX",
        "COM_OF_LOSS_T",
        "COM_OBL_RC_ACT",
        "COM_DISARM_LAND",
        "4 land",
        "sim/state",
    ):
        assert needle in text, needle


def test_runs_and_speaks_mavlink() -> None:
    client = MavlinkClient()
    rc: list[int] = []
    node = threading.Thread(
        target=lambda: rc.append(
            main(
                [
                    "autopilot",
                    "--onboard-port",
                    str(client.port),
                    "--no-state",
                    "--duration-s",
                    "3",
                    "--param",
                    "MIS_TAKEOFF_ALT=1.2",
                    "--north-m",
                    "2",
                ]
            )
        )
    )
    node.start()
    try:
        hb = client.wait_for("HEARTBEAT", timeout_s=10.0)
        assert hb is not None and hb.autopilot == 12
        alt = client.param("MIS_TAKEOFF_ALT")
        assert alt is not None and alt.param_value == pytest.approx(1.2)
        lp = client.wait_for("LOCAL_POSITION_NED", timeout_s=2.0)
        assert lp is not None and lp.x == pytest.approx(2.0)
    finally:
        node.join(timeout=20)
        client.close()
    assert rc == [0]


@pytest.mark.parametrize(
    "args,message",
    [
        (["--param", "NOPE=1"], "unknown parameter"),
        (["--param", "MIS_TAKEOFF_ALT"], "NAME=VALUE"),
        (["--param", "COM_OBL_RC_ACT=12"], "outside"),
        (["--onboard-port", "70000"], "not a UDP port"),
        (["--set", "autopilot.sim_rate_hz=1.0", "--no-state"], "sim_rate_hz"),
    ],
)
def test_user_errors_are_one_line(capsys: pytest.CaptureFixture[str], args: list[str], message: str) -> None:
    assert main(["autopilot", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1
