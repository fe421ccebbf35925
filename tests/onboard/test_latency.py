"""The latency stages: they add up to the latency, and summarise per stage."""

import numpy as np
import pytest

from common.messages import Header, Proposals
from onboard.latency import LATENCY_STAGES, MapTiming, latency_stages, stage_summary


def plan_for(map_seq: int, stamp_ns: int, inference_ms: float) -> Proposals:
    wp = np.zeros((1, 4, 2), np.float32)
    return Proposals(Header("drone1", 1, stamp_ns), map_seq, wp, wp, np.ones(1, np.float32), 0, inference_ms, -1.0, 0)


def test_latency_stages_add_up_to_the_latency_and_summarise():
    ms = 1_000_000
    timing = MapTiming(
        stamp_ns=1000 * ms, read_ns=1020 * ms, posed_ns=1021 * ms, mapped_ns=1025 * ms, published_ns=1027 * ms
    )
    row = latency_stages(timing, plan_for(7, 1050 * ms, 15.0), 1052 * ms, 1052 * ms, 1055 * ms)
    assert list(row) == list(LATENCY_STAGES)
    assert row == pytest.approx(
        {
            "camera": 20,
            "pose_wait": 1,
            "integrate": 4,
            "publish": 2,
            "groundstation": 8,
            "planner": 15,
            "plan_link": 2,
            "pilot": 0,
            "tick": 3,
        }
    )
    assert sum(row.values()) == pytest.approx(55.0)
    slow = latency_stages(timing, plan_for(7, 1150 * ms, 15.0), 1152 * ms, 1252 * ms, 1253 * ms)  # queued, held back
    summary = stage_summary([row] * 19 + [slow])
    assert summary["groundstation"]["median"] == 8 and summary["groundstation"]["p95"] == 13.0
    assert summary["pilot"] == {"median": 0.0, "p95": 5.0}
    assert stage_summary([]) == {}
