"""Training scenes as the network sees them: ego windows with unknown regions and a past track.

A scene comes from a simulated flight through a world: a drone explores the ground-truth free
space (random far targets, forward ones preferred, shortest paths between them, heading along the
path) and a sensor builds the map as it goes; every `scene_spacing_m` of flight after a warm-up the
heading-aligned 4 x H x W ego window (occupied, free, unknown, track) is taken.

Sensors:
- "camera": the real pipeline, `sim.depth_camera.DepthCamera` depth frames into the real
  `onboard.mapper.Mapper` (log-odds, fixed-height band); the window is `Mapper.ego_grid`.
- "visibility": a fast stand-in: 2D rays over the ground-truth slice, within the camera's
  horizontal field of view and range, mark what the camera could have seen; the window is cut with
  the mapper's own `cut_window` / `rasterise_track`, so geometry and conventions are identical.

Worlds: procedural sim worlds (`sim.world_gen.generate_world(kind, seed)`) and the real PGM floor
plans in /work/shared/data/real-maps (extruded with `sim.world.world_from_pgm`). A PGM map is cut
into `PGM_REGIONS` x `PGM_REGIONS` regions and a flight starts in one region, so that one region is
one "world" for the train / val / test split (windows near a region border can overlap the next
region; that leak is small and documented).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from common.config import CameraConfig, MapConfig
from common.frames import GridSpec, PoseNED, WindowPose, body_from_camera
from common.messages import GridChannel
from groundstation.flight import geodesic as geo
from onboard.mapper import Mapper, cut_window, rasterise_track

BoolGrid = NDArray[np.bool_]
FloatArray = NDArray[np.float64]

REAL_MAPS_DIR = Path("/work/shared/data/real-maps")
PGM_MAPS = {"intel": ("intel.pgm", 0.05), "willow": ("willow-full-0.05.pgm", 0.05)}  # name -> (file, m/cell)
PGM_REGIONS = 3
SIM_KINDS = ("corridor_L", "corridor_T", "corridor_X", "rooms", "hall_pillars", "clutter", "dead_end", "maze")


class SceneError(ValueError):
    """A world or map that cannot give scenes (unknown kind, missing file, no free space)."""


@dataclass(frozen=True)
class SceneParams:
    """How flights are flown and scenes are taken."""

    spec: GridSpec = GridSpec()
    flight_height_m: float = 1.0
    drone_radius_m: float = 0.25  # flights keep this clearance from ground-truth walls
    sensor: str = "camera"  # "camera" (DepthCamera + Mapper) or "visibility" (2D rays)
    fov_rad: float = math.radians(87.0)  # RealSense D435 horizontal field of view
    max_range_m: float = 6.0
    frame_step_m: float = 0.1  # a sensor frame every this much travel (or 10 deg of yaw)
    scene_spacing_m: float = 0.5
    warmup_m: float = 1.0  # flown before the first scene, so there is a track and a map
    track_length: int = 200  # past positions, one per cell of travel (the mapper's rule)


@dataclass(frozen=True)
class Scene:
    grid: NDArray[np.uint8]  # (4, H, W) occupied, free, unknown, track
    world_id: int
    pose: tuple[float, float, float]  # drone north_m, east_m, yaw_rad


@dataclass(frozen=True)
class OccupancyMap:
    """Ground-truth slice: occ[i, j] True when occupied, i northwards, j eastwards (as `World.occupancy`)."""

    occ: BoolGrid
    origin_ne_m: tuple[float, float]
    resolution_m: float

    def to_cell(self, north_m: float, east_m: float) -> tuple[int, int]:
        return (
            int(math.floor((north_m - self.origin_ne_m[0]) / self.resolution_m)),
            int(math.floor((east_m - self.origin_ne_m[1]) / self.resolution_m)),
        )


# --------------------------------------------------------------------------- worlds


def sim_world(kind: str, seed: int):  # -> sim.world.World
    """A procedural world from the sim package."""
    from sim.world import WorldError
    from sim.world_gen import generate_world

    try:
        return generate_world(kind, seed)
    except WorldError as exc:
        raise SceneError(str(exc)) from None


def pgm_world(name: str, maps_dir: Path = REAL_MAPS_DIR):  # -> sim.world.World
    """A real floor plan extruded into walls (unknown pixels are solid): one of PGM_MAPS by name, or a ROS
    map_server map by the path of its YAML file."""
    from sim.world import WorldError, world_from_pgm, world_from_ros_map

    try:
        if name.endswith((".yaml", ".yml")):
            return world_from_ros_map(name)
        if name not in PGM_MAPS:
            raise SceneError(f"unknown real map {name!r} (known: {', '.join(PGM_MAPS)}, or a map_server map's .yaml)")
        file, res = PGM_MAPS[name]
        return world_from_pgm(maps_dir / file, res)
    except WorldError as exc:
        raise SceneError(str(exc)) from None


def occupancy_of(world, params: SceneParams) -> OccupancyMap:  # world: sim.world.World
    occ, origin = world.occupancy(params.flight_height_m, params.spec.resolution_m)
    return OccupancyMap(occ, origin, params.spec.resolution_m)


# --------------------------------------------------------------------------- flights


def _heading_rad(d_ne: FloatArray) -> float:
    return math.atan2(float(d_ne[1]), float(d_ne[0]))  # NED yaw: 0 north, +pi/2 east


def fly(
    omap: OccupancyMap,
    rng: np.random.Generator,
    length_m: float,
    params: SceneParams,
    start_ne: tuple[float, float] | None = None,
    start_region: tuple[int, int] | None = None,
) -> FloatArray:
    """An exploration flight: poses (N, 3) north_m, east_m, yaw_rad, one per cell of travel.

    Starts at start_ne (if free) or at a random free cell (inside `start_region` (k, of n) of the
    map, as (index, n) over a n x n split, if given). Raises SceneError when there is no free space.
    """
    res = omap.resolution_m
    trav = ndimage.distance_transform_edt(~omap.occ) * res > params.drone_radius_m
    if not trav.any():
        raise SceneError("the world has no free space for the drone")
    if start_ne is not None and _valid_cell(trav, omap.to_cell(*start_ne)):
        cell = omap.to_cell(*start_ne)
    else:
        cell = _random_free_cell(trav, rng, start_region)
    pos = np.array([omap.origin_ne_m[0] + (cell[0] + 0.5) * res, omap.origin_ne_m[1] + (cell[1] + 0.5) * res])
    heading = rng.uniform(-math.pi, math.pi)
    points = [pos]
    flown = 0.0
    half = int(round(8.0 / res))  # plan in a 16 m crop: cheap, and targets are at most 8 m away
    while flown < length_m:
        i, j = omap.to_cell(float(pos[0]), float(pos[1]))
        i0, j0 = max(i - half, 0), max(j - half, 0)
        crop = trav[i0 : i + half, j0 : j + half]
        start_rc = (i - i0 + 0.5, j - j0 + 0.5)
        dist, _ = geo.geodesic_field(crop, start_rc)
        ok = np.isfinite(dist) & (dist * res >= 2.0)
        if not ok.any():
            break  # boxed in: end the flight here
        ci, cj = np.nonzero(ok)
        d = np.stack([ci + 0.5 - start_rc[0], cj + 0.5 - start_rc[1]], axis=1)
        bearing = np.arctan2(d[:, 1], d[:, 0])
        weight = np.cos(bearing - heading) + 1.1  # prefer going on over turning back
        k = int(rng.choice(len(ci), p=weight / weight.sum()))
        path = geo.geodesic_paths(crop, start_rc, np.array([[ci[k] + 0.5, cj[k] + 0.5]]))[0]
        if path is None:
            break
        path_ne = np.stack(
            [omap.origin_ne_m[0] + (path[:, 0] + i0) * res, omap.origin_ne_m[1] + (path[:, 1] + j0) * res], axis=1
        )
        n = max(2, int(math.ceil(geo.path_length(path) + 1)))
        seg = geo.resample_polyline(path_ne, n)[1:]
        points.extend(seg)
        flown += geo.path_length(path) * res
        pos = seg[-1]
        heading = _heading_rad(seg[-1] - seg[max(len(seg) - 10, 0)])
    pts = np.array(points)
    return np.column_stack([pts, _yaws(pts, lookahead=10, first=heading if len(pts) == 1 else None)])


def _valid_cell(trav: BoolGrid, cell: tuple[int, int]) -> bool:
    return 0 <= cell[0] < trav.shape[0] and 0 <= cell[1] < trav.shape[1] and bool(trav[cell])


def _random_free_cell(trav: BoolGrid, rng: np.random.Generator, region: tuple[int, int] | None) -> tuple[int, int]:
    mask = trav
    if region is not None:
        k, n = region
        rows = np.array_split(np.arange(trav.shape[0]), n)[k // n]
        cols = np.array_split(np.arange(trav.shape[1]), n)[k % n]
        mask = np.zeros_like(trav)
        mask[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = trav[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
        if not mask.any():
            raise SceneError(f"region {k} of {n} x {n} has no free space")
    ii, jj = np.nonzero(mask)
    k = int(rng.integers(len(ii)))
    return int(ii[k]), int(jj[k])


def _yaws(pts: FloatArray, lookahead: int, first: float | None) -> FloatArray:
    """Heading along the flight: towards the point `lookahead` steps ahead, unwrapped then smoothed."""
    if len(pts) < 2:
        return np.array([first or 0.0])
    ahead = pts[np.minimum(np.arange(len(pts)) + lookahead, len(pts) - 1)] - pts
    ahead[-1] = pts[-1] - pts[-2]
    for k in range(len(pts) - 2, -1, -1):  # keep the last heading where the flight ends
        if np.hypot(*ahead[k]) < 1e-9:
            ahead[k] = ahead[k + 1]
    yaw = np.unwrap(np.arctan2(ahead[:, 1], ahead[:, 0]))
    yaw = ndimage.uniform_filter1d(yaw, size=5, mode="nearest")
    return (yaw + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------- sensors


class VisibilitySensor:
    """What a forward camera could have seen, by 2D rays over the ground-truth slice."""

    def __init__(self, omap: OccupancyMap, params: SceneParams) -> None:
        self.omap, self.params = omap, params
        self.seen = np.zeros(omap.occ.shape, bool)
        res = omap.resolution_m
        n_rays = int(math.ceil(params.fov_rad * params.max_range_m / res)) + 1  # one cell apart at max range
        self._angles = np.linspace(-params.fov_rad / 2, params.fov_rad / 2, n_rays)
        self._ranges = np.arange(0.0, params.max_range_m, 0.5 * res)
        self.track: list[tuple[float, float]] = []

    def observe(self, north_m: float, east_m: float, yaw_rad: float) -> None:
        om = self.omap
        theta = yaw_rad + self._angles[:, None]
        n = north_m + self._ranges[None, :] * np.cos(theta)
        e = east_m + self._ranges[None, :] * np.sin(theta)
        i = np.floor((n - om.origin_ne_m[0]) / om.resolution_m).astype(np.intp)
        j = np.floor((e - om.origin_ne_m[1]) / om.resolution_m).astype(np.intp)
        inside = (i >= 0) & (i < om.occ.shape[0]) & (j >= 0) & (j < om.occ.shape[1])
        blocked = ~inside
        blocked[inside] = om.occ[i[inside], j[inside]]
        first = np.where(blocked.any(axis=1), np.argmax(blocked, axis=1), blocked.shape[1])
        upto = np.arange(blocked.shape[1])[None, :] <= first[:, None]  # the hit cell itself is seen too
        keep = upto & inside
        self.seen[i[keep], j[keep]] = True

    def record(self, north_m: float, east_m: float) -> None:
        res = self.omap.resolution_m
        if not self.track or math.hypot(north_m - self.track[-1][0], east_m - self.track[-1][1]) >= res:
            self.track.append((north_m, east_m))
            del self.track[: -self.params.track_length]

    def ego_grid(self, north_m: float, east_m: float, yaw_rad: float) -> NDArray[np.uint8]:
        om, spec = self.omap, self.params.spec
        window = WindowPose(north_m, east_m, yaw_rad)
        out = np.zeros((4, spec.rows, spec.cols), np.uint8)
        logodds = np.where(om.occ, 1.0, -1.0).astype(np.float32)
        out[:3] = cut_window(logodds, self.seen, om.origin_ne_m, om.resolution_m, window, spec, 0.0)
        track = np.array(self.track + [(north_m, east_m)], dtype=np.float64)
        out[GridChannel.TRACK] = rasterise_track(track, window, spec)
        return out


class CameraSensor:
    """The real pipeline: simulated depth frames (`sim.depth_camera.DepthCamera`) into `onboard.mapper.Mapper`.

    The camera renders at 1/4 of the configured width and height with the mapper's pixel stride set
    to 1: the same rays the mapper samples at its default stride of 4, 16 times less ray casting.
    """

    def __init__(
        self,
        world,
        params: SceneParams,
        rng: np.random.Generator,
        camera_cfg: CameraConfig | None = None,
        map_cfg: MapConfig | None = None,
    ) -> None:
        import dataclasses

        try:
            from sim.depth_camera import DepthCamera
        except ImportError as exc:
            raise SceneError(f"sensor 'camera' needs sim.depth_camera ({exc}); use sensor 'visibility'") from None
        cam = camera_cfg or CameraConfig()
        stride = (map_cfg or MapConfig()).pixel_stride
        cam = dataclasses.replace(
            cam,
            width_px=max(8, cam.width_px // stride),
            height_px=max(8, cam.height_px // stride),
            max_range_m=max(cam.max_range_m, params.max_range_m),
        )
        mcfg = dataclasses.replace(
            map_cfg or MapConfig(),
            rows=params.spec.rows,
            cols=params.spec.cols,
            resolution_m=params.spec.resolution_m,
            flight_height_m=params.flight_height_m,
            track_length=params.track_length,
            max_range_m=params.max_range_m,
            pixel_stride=1,
        )
        b_from_c = body_from_camera(cam.pitch_rad)
        self.camera = DepthCamera(world, cam, b_from_c)
        self.mapper = Mapper(mcfg, b_from_c)
        self.height_m = params.flight_height_m
        self.rng = rng

    def _pose(self, north_m: float, east_m: float, yaw_rad: float) -> PoseNED:
        return PoseNED.from_yaw(north_m, east_m, -self.height_m, yaw_rad)

    def observe(self, north_m: float, east_m: float, yaw_rad: float) -> None:
        pose = self._pose(north_m, east_m, yaw_rad)
        depth = self.camera.render(pose, self.rng)
        self.mapper.integrate(depth, self.camera.intrinsics, pose)

    def record(self, north_m: float, east_m: float) -> None:
        pass  # the mapper keeps its own track from the poses it integrates

    def ego_grid(self, north_m: float, east_m: float, yaw_rad: float) -> NDArray[np.uint8]:
        return self.mapper.ego_grid(self._pose(north_m, east_m, yaw_rad))


def flight_scenes(
    world,
    world_id: int,
    rng: np.random.Generator,
    n_scenes: int,
    params: SceneParams,
    start_region: tuple[int, int] | None = None,
) -> Iterator[Scene]:
    """Fly through `world` (a sim.world.World) and yield up to `n_scenes` scenes.

    Several flights are flown when one ends early (boxed in); each starts from scratch (empty map).
    """
    omap = occupancy_of(world, params)
    made, flights = 0, 0
    while made < n_scenes and flights < 4 * n_scenes + 4:
        flights += 1
        length = params.warmup_m + params.scene_spacing_m * (n_scenes - made) + 0.5
        start = (world.start.north_m, world.start.east_m) if flights == 1 and start_region is None else None
        poses = fly(omap, rng, length, params, start_ne=start, start_region=start_region)
        sensor: VisibilitySensor | CameraSensor
        if params.sensor == "camera":
            sensor = CameraSensor(world, params, rng)
        elif params.sensor == "visibility":
            sensor = VisibilitySensor(omap, params)
        else:
            raise SceneError(f"sensor {params.sensor!r} is not 'camera' or 'visibility'")
        since_frame, since_scene, flown = math.inf, 0.0, 0.0
        last_yaw = poses[0, 2]
        for k, (n, e, yaw) in enumerate(poses):
            if k:
                step = float(np.hypot(n - poses[k - 1, 0], e - poses[k - 1, 1]))
                flown += step
                since_frame += step
                since_scene += step
            sensor.record(float(n), float(e))
            turned = abs((yaw - last_yaw + math.pi) % (2 * math.pi) - math.pi) > math.radians(10)
            if since_frame >= params.frame_step_m - 1e-9 or turned:
                sensor.observe(float(n), float(e), float(yaw))
                since_frame, last_yaw = 0.0, yaw
            if flown >= params.warmup_m and since_scene >= params.scene_spacing_m - 1e-9:
                since_scene = 0.0
                if since_frame > 0:
                    sensor.observe(float(n), float(e), float(yaw))
                    since_frame = 0.0
                yield Scene(sensor.ego_grid(float(n), float(e), float(yaw)), world_id, (float(n), float(e), float(yaw)))
                made += 1
                if made >= n_scenes:
                    return
