"""Writes tests/common/data/realsense_v255.bag with pyrealsense2 2.55 (the last SDK that records ROS 1 .bag).

The fixture checks that `common.realsense.Playback` reads the older .bag format that 2.59 still plays
back but can no longer write. Regenerate with an old SDK in a scratch venv:
    python -m venv /tmp/rs255 && /tmp/rs255/bin/pip install pyrealsense2==2.55.1.6486 numpy
    /tmp/rs255/bin/python tests/common/make_realsense_bag_fixture.py
Frame i holds pixel (r, c) = (i * 977 + r * WIDTH + c) % 65536, so tests can recompute it.
"""

from pathlib import Path

import numpy as np
import pyrealsense2 as rs

WIDTH, HEIGHT, FRAMES = 64, 48, 5
STAMP0_NS, PERIOD_NS = 1_000_000_000, 33_333_000
OUT = Path(__file__).parent / "data" / "realsense_v255.bag"


def expected_frame(i: int) -> np.ndarray:
    r, c = np.mgrid[0:HEIGHT, 0:WIDTH]
    return ((i * 977 + r * WIDTH + c) % 65536).astype(np.uint16)


def main() -> None:
    dev = rs.software_device()
    sensor = dev.add_sensor("Stereo Module")
    k = rs.intrinsics()
    k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = WIDTH, HEIGHT, 50.5, 50.5, 31.5, 23.5
    k.model, k.coeffs = rs.distortion.brown_conrady, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = (
        rs.stream.depth,
        0,
        0,
        WIDTH,
        HEIGHT,
        30,
        2,
        rs.format.z16,
    )
    vs.intrinsics = k
    profile = sensor.add_video_stream(vs).as_video_stream_profile()
    sensor.add_read_only_option(rs.option.depth_units, 0.001)
    OUT.unlink(missing_ok=True)
    recorder = rs.recorder(str(OUT), dev)
    sensor.open(profile)
    sensor.start(lambda f: None)
    for i in range(FRAMES):
        f = rs.software_video_frame()
        f.pixels = expected_frame(i)
        f.bpp, f.stride = 2, 2 * WIDTH
        f.timestamp = (STAMP0_NS + i * PERIOD_NS) / 1e6
        f.domain = rs.timestamp_domain.global_time
        f.frame_number = i
        f.depth_units = 0.001
        f.profile = profile
        sensor.on_video_frame(f)
    sensor.stop()
    sensor.close()
    recorder.pause()
    del recorder


if __name__ == "__main__":
    main()
