"""`forkpath autopilot`: the PX4-like mock autopilot as a process (thin node over sim.autopilot)."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from typing import Any

from common.cli import UserError, add_config_arguments, config_from_args
from sim.autopilot import AutopilotError, MockAutopilot
from sim.autopilot.commander import OFFBOARD_LOSS_ACTIONS
from sim.autopilot.params import PARAM_SPECS, ParamError, Params

log = logging.getLogger("forkpath.autopilot")

EPILOG = """\
links (MAVLink 2, system 1, component 1, UDP):
  onboard  sends to autopilot.onboard_host:onboard_port (default 127.0.0.1:14540, like PX4 SITL);
           connect MAVSDK with udpin://127.0.0.1:14540. PX4 onboard-link rates: LOCAL_POSITION_NED
           30 Hz, ATTITUDE 100 Hz, ATTITUDE_QUATERNION 50 Hz, GLOBAL_POSITION_INT 50 Hz, ODOMETRY 30 Hz,
           EXTENDED_SYS_STATE 5 Hz, SYS_STATUS 5 Hz, HOME_POSITION 0.5 Hz (SET_MESSAGE_INTERVAL honoured).
  gcs      with --gcs-port 14550 (or autopilot.gcs_port): a second link at PX4's normal-link rates for
           QGroundControl or `mavproxy.py --master=udpin:127.0.0.1:14550`.
  true state: VehicleState on Zenoh forkpath/<drone_id>/sim/state at autopilot.state_hz (--no-state off).

modes: Hold (boot), Takeoff (to MIS_TAKEOFF_ALT, then Hold), Land (land detection, auto-disarm),
  Return (climb to RTL_RETURN_ALT, fly home at MPC_XY_CRUISE, land), Offboard
  (SET_POSITION_TARGET_LOCAL_NED position/velocity/acceleration/yaw/yaw rate, LOCAL_NED or BODY_NED, or
  SET_ATTITUDE_TARGET attitude + thrust; refused without a setpoint younger than COM_OF_LOSS_T),
  Mission (MISSION_INT upload/download; waypoint, takeoff, land, RTL, change speed, loiter time), Orbit
  (DO_ORBIT), DO_REPOSITION in Hold, Position/Altitude/Manual/Stabilized on MANUAL_CONTROL (virtual RC).
  Geofence plans (polygons, circles) with GF_ACTION; MAVLink FTP answered at once (no files).
  See sim/autopilot/EMULATION.md.

failsafes:
  offboard loss   no setpoint for COM_OF_LOSS_T s -> COM_OBL_RC_ACT: {actions}
  auto-disarm     COM_DISARM_LAND s after landing; COM_DISARM_PRFLT s armed without taking off
  RC loss         no MANUAL_CONTROL for COM_RC_LOSS_T s (after it was seen armed) -> NAV_RCL_ACT
  geofence        breach -> GF_ACTION (0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land)
  arming checks   refused in Land/Return, when not landed, after flight termination, without a position
  position loss   indoors (EKF2_GPS_CTRL=0) the position comes only from external vision (ODOMETRY /
                  VISION_POSITION_ESTIMATE per EKF2_EV_CTRL); none for EKF2_NOAID_TOUT -> Descend, land

parameters (PX4 names; set with --param NAME=VALUE or over MAVLink):
{params}
"""


def _epilog() -> str:
    actions = ", ".join(f"{k} {v}" for k, v in OFFBOARD_LOSS_ACTIONS.items())
    lines = [f"  {name:<17} {spec.default:g}  {spec.why}" for name, spec in PARAM_SPECS.items()]
    return EPILOG.format(actions=actions, params="\n".join(lines))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _epilog()
    add_config_arguments(parser)
    parser.add_argument("--onboard-port", type=int, help="UDP port of the onboard MAVSDK (autopilot.onboard_port)")
    parser.add_argument("--gcs-port", type=int, help="UDP port of a GCS, e.g. 14550 (autopilot.gcs_port)")
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a PX4 parameter at boot, e.g. --param MIS_TAKEOFF_ALT=1.5 (repeatable)",
    )
    parser.add_argument("--north-m", type=float, default=0.0, help="initial position north of the origin")
    parser.add_argument("--east-m", type=float, default=0.0, help="initial position east of the origin")
    parser.add_argument("--yaw-deg", type=float, default=0.0, help="initial heading, degrees from north")
    parser.add_argument("--no-state", action="store_true", help="do not publish the true state on Zenoh")
    parser.add_argument("--duration-s", type=float, default=0.0, help="stop after this long (0 = until Ctrl-C)")


def parse_params(items: list[str]) -> dict[str, float]:
    """['NAME=VALUE', ...] -> checked parameter values (UserError on mistakes)."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep:
            raise UserError(f"--param {item!r} is not NAME=VALUE")
        try:
            value = float(text)
        except ValueError:
            raise UserError(f"--param {name}: {text!r} is not a number") from None
        if value.is_integer():
            value = int(value)
        out[name.strip()] = value
    try:
        Params(out)  # validates names, types and ranges
    except ParamError as exc:
        raise UserError(str(exc)) from None
    return out


def run(args: argparse.Namespace) -> int:
    import math

    cfg = config_from_args(args)
    ap_cfg = cfg.autopilot
    if args.onboard_port is not None:
        ap_cfg.onboard_port = args.onboard_port
    if args.gcs_port is not None:
        ap_cfg.gcs_port = args.gcs_port
    for name in ("onboard_port", "gcs_port", "local_port", "gcs_local_port"):
        if not 0 <= getattr(ap_cfg, name) <= 65535:
            raise UserError(f"autopilot.{name} {getattr(ap_cfg, name)} is not a UDP port")
    params = parse_params(args.param)
    transport: Any = None
    if ap_cfg.publish_state and not args.no_state:
        from common.transport import Transport

        transport = Transport(cfg.transport)
    try:
        autopilot = MockAutopilot(ap_cfg, params, transport)
        autopilot.set_initial_pose([args.north_m, args.east_m, 0.0], math.radians(args.yaw_deg))
        autopilot.start()
    except AutopilotError as exc:
        if transport is not None:
            transport.close()
        raise UserError(str(exc)) from None
    done = threading.Event()
    if threading.current_thread() is threading.main_thread():  # signals only reach the main thread
        signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        done.wait(args.duration_s if args.duration_s > 0 else None)
    except KeyboardInterrupt:
        pass
    finally:
        autopilot.stop()
        if transport is not None:
            transport.close()
        log.info("autopilot stopped: %s", autopilot.counters)
    return 0
