"""Operator live view with rerun (the only module importing rerun-sdk).

Logs, per drone, in NED metres seen from above (x = east, y = north so the picture looks like a map):
the map as an image placed by its window pose, the k proposals, the chosen trajectory and the drone
position. Live in a rerun viewer (`spawn=True`, or `connect_url`) or saved to a .rrd file when
headless (`rerun FILE.rrd` opens it later).
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from common.messages import MAP_CLASSES, GridChannel, LocalMap, Proposals

# RGB per map class: occupied dark, free light, unknown grey; track drawn blue on top
_COLOURS = np.array([[30, 30, 30], [235, 235, 235], [150, 150, 150]], np.uint8)
_PROPOSAL_COLOURS = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180)]


def map_rgb(m: LocalMap) -> np.ndarray:
    """(rows, cols, 3) uint8 picture of a map (row 0 = forward)."""
    labels = np.argmax(m.grid[MAP_CLASSES], axis=0)
    rgb = _COLOURS[labels].copy()
    rgb[m.grid[GridChannel.TRACK].astype(bool)] = (70, 110, 230)
    return rgb


class Viewer:
    def __init__(self, rrd_path: str | None = None, spawn: bool = False, connect_url: str | None = None) -> None:
        self.rec = rr.RecordingStream("forkpath")
        if rrd_path:
            self.rec.save(rrd_path)
        elif connect_url:
            self.rec.connect_grpc(connect_url)
        elif spawn:
            self.rec.spawn()

    def log(self, m: LocalMap, p: Proposals) -> None:
        drone = m.header.drone_id
        self.rec.set_time("map_stamp", timestamp=m.header.stamp_ns * 1e-9)
        self.rec.log(f"{drone}/map", rr.Image(map_rgb(m)))
        # plan view in (east, north): rerun's 2D y axis points down, so north is flipped by the view
        strips = [np.stack([wp[:, 1], wp[:, 0]], axis=1) for wp in p.waypoints_ne]
        colours = [_PROPOSAL_COLOURS[i % len(_PROPOSAL_COLOURS)] for i in range(len(strips))]
        self.rec.log(
            f"{drone}/world/proposals",
            rr.LineStrips2D(strips, colors=colours, labels=[f"{i}: {s:.2f}" for i, s in enumerate(p.scores)]),
        )
        if p.chosen >= 0:
            self.rec.log(
                f"{drone}/world/chosen", rr.LineStrips2D([strips[p.chosen]], colors=[(255, 255, 255)], radii=0.04)
            )
        else:
            self.rec.log(f"{drone}/world/chosen", rr.Clear(recursive=False))
        self.rec.log(
            f"{drone}/world/drone", rr.Points2D([[m.window_east_m, m.window_north_m]], radii=0.2, colors=[(255, 0, 0)])
        )
        self.rec.log(f"{drone}/inference_ms", rr.Scalars(p.inference_ms))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
