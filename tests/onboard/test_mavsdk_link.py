"""The MAVSDK adapter against the mock autopilot over UDP: the pose stream's rate can be raised."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from common.config import AutopilotConfig
from common.net import free_port
from onboard.mavsdk_link import MavsdkLink


async def pose_rate_hz(link: MavsdkLink, seconds: float) -> float:
    n = 0

    async def scan() -> None:
        nonlocal n
        async for _ in link.poses():
            n += 1

    task = asyncio.create_task(scan())
    await asyncio.sleep(0.5)  # let the stream settle
    n, t0 = 0, time.monotonic()
    await asyncio.sleep(seconds)
    rate = n / (time.monotonic() - t0)
    task.cancel()
    return rate


@pytest.mark.timeout(60)
def test_set_pose_rate_raises_the_pose_stream_from_px4s_onboard_default() -> None:
    from sim.autopilot import MockAutopilot

    port = free_port(socket.SOCK_DGRAM)
    ap = MockAutopilot(AutopilotConfig(onboard_port=port))
    ap.start()

    async def flow() -> tuple[float, float]:
        link = MavsdkLink(f"udpin://127.0.0.1:{port}")
        await link.connect()
        try:
            before = await pose_rate_hz(link, 2.0)
            await link.set_pose_rate_hz(100.0)
            return before, await pose_rate_hz(link, 2.0)
        finally:
            await link.close()

    try:
        before, after = asyncio.run(flow())
    finally:
        ap.stop()
    assert before == pytest.approx(30.0, rel=0.15)  # LOCAL_POSITION_NED at PX4's onboard rate
    assert after == pytest.approx(100.0, rel=0.15)
