"""PX4-like mock autopilot: MAVLink 2 over UDP, PX4 modes and failsafes, quadrotor dynamics.

Modules, one concern each: params (PX4 parameters), modes (PX4 mode encoding), dynamics (the
quadrotor model), offboard (setpoint decoding), commander (flight state machine), telemetry
(streamed messages and rates), protocol (inbound MAVLink), link (UDP + pymavlink), vehicle (the
MockAutopilot object and its threads).
"""

from sim.autopilot.vehicle import AutopilotError, MockAutopilot

__all__ = ["AutopilotError", "MockAutopilot"]
