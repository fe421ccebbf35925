"""The demo's end-to-end latency in stages, as pure code: when the onboard node handled the frame behind each map
(`MapTiming`, kept by onboard.node) and when the flight got, judged and first flew the plan made from it
(onboard.flight), split into `LATENCY_STAGES` and summarised for the flight's report."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from common.messages import Proposals


@dataclass(frozen=True)
class MapTiming:
    """When the onboard node handled the depth frame behind one published map (time.time_ns), for the flight's
    latency breakdown (`latency_stages`): the map's stamp, the frame read from the depth source,
    its pose found, the frame integrated, the map cut and published."""

    stamp_ns: int
    read_ns: int
    posed_ns: int
    mapped_ns: int
    published_ns: int


# The end-to-end latency (depth frame stamp -> first setpoint following a plan made from it) in stages, each from
# the previous one's end: the camera and the depth link (the frame read by the mapping loop), the wait for a pose
# after the frame's stamp, the frame's integration, the map cut and published, the ground station apart from its
# planner (the map's way there, its queue, the policy; stamped by the ground station's clock: one clock only where
# both run on one machine, as in the demo), the planner (`Proposals.inference_ms`), the plan's way back, the pilot
# (the plan judged, stitched and checked, and held back while the vehicle brakes for a sharp turn), and the
# setpoint loop's wake-up to the setpoint that follows it.
LATENCY_STAGES = (
    "camera",
    "pose_wait",
    "integrate",
    "publish",
    "groundstation",
    "planner",
    "plan_link",
    "pilot",
    "tick",
)


def latency_stages(
    timing: MapTiming, plan: Proposals, arrived_ns: int, followed_ns: int, setpoint_ns: int
) -> dict[str, float]:
    """One plan's latency split into LATENCY_STAGES (ms); they add up to setpoint - map stamp."""
    ms = 1e-6
    return {
        "camera": (timing.read_ns - timing.stamp_ns) * ms,
        "pose_wait": (timing.posed_ns - timing.read_ns) * ms,
        "integrate": (timing.mapped_ns - timing.posed_ns) * ms,
        "publish": (timing.published_ns - timing.mapped_ns) * ms,
        "groundstation": (plan.header.stamp_ns - timing.published_ns) * ms - plan.inference_ms,
        "planner": plan.inference_ms,
        "plan_link": (arrived_ns - plan.header.stamp_ns) * ms,
        "pilot": (followed_ns - arrived_ns) * ms,
        "tick": (setpoint_ns - followed_ns) * ms,
    }


def stage_summary(rows: Sequence[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """Median and p95 (ms) of each stage over the plans, for the flight report."""
    if not rows:
        return {}
    return {
        name: {
            "median": round(float(np.median([r[name] for r in rows])), 1),
            "p95": round(float(np.percentile([r[name] for r in rows], 95)), 1),
        }
        for name in LATENCY_STAGES
    }
