"""Indoor worlds: axis-aligned boxes in local NED, plus the metadata a flight needs.

A `World` is a list of solid boxes (walls, pillars, furniture) in NED metres, an optional floor
(at down = 0) and ceiling plane, a start pose, and what the demo and the scorer need to know about
it: junctions, the suggested route through them (["left", "straight", ...]) and the centre-line
that route follows. Heights are metres above the floor, so NED down = -height_m.

Ground-truth occupancy grids (`World.occupancy`) are indexed [i, j] with cell (i, j) centred at
north = origin_n + (i + 0.5) * res, east = origin_e + (j + 0.5) * res: row index grows northwards,
column index eastwards. A cell is occupied when its centre lies inside a box that spans the height.

Worlds load from YAML/JSON (`load_world`, `save_world`) and from 2D occupancy images extruded into
walls (`world_from_pgm`, ROS map_server thresholds; `world_from_ros_map`, a map_server map's YAML);
procedural ones come from `sim.world_gen.generate_world`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from common.frames import PoseNED
from sim.open3d_scene import RaycastScene

BoolGrid = NDArray[np.bool_]
FloatArray = NDArray[np.float64]

ROUTE_CHOICES = ("left", "straight", "right")
_FREE_THRESH = 0.196  # ROS map_server defaults: darkness below this is free
_OCC_THRESH = 0.65  # above this is occupied, in between unknown
WORLD_KEYS = frozenset(
    {
        "name",
        "kind",
        "seed",
        "floor",
        "ceiling_height_m",
        "start",
        "route",
        "junctions",
        "centerline_ne",
        "boxes",
        "extras",
    }
)  # the keys of the YAML/JSON world format
MAX_COORD_M = 2000.0  # every coordinate of an indoor world lies within this of the origin
MAX_RASTER_CELLS = 100_000_000  # an occupancy slice larger than this (a 0.05 m grid of 500 m x 500 m) is refused


class WorldError(ValueError):
    """A world file or image that cannot be turned into a world (named field, line or value)."""


@dataclass(frozen=True)
class Junction:
    """A corridor junction on the route: where it is, the heading the route arrives with, the exits
    it offers relative to that heading, and the one the suggested route takes."""

    north_m: float
    east_m: float
    heading_in_rad: float
    exits: tuple[str, ...]
    choice: str
    width_m: float = 1.5


@dataclass
class World:
    """Solid boxes (N, 6) as [north_min, north_max, east_min, east_max, down_min, down_max] in metres."""

    boxes: FloatArray
    name: str = "world"
    kind: str = "custom"
    seed: int | None = None
    floor: bool = True
    ceiling_height_m: float | None = 2.6
    start: PoseNED = field(default_factory=lambda: PoseNED(0.0, 0.0, -1.0))
    junctions: list[Junction] = field(default_factory=list)
    route: list[str] = field(default_factory=list)
    centerline_ne: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.boxes = _check_boxes(self.boxes)
        self.centerline_ne = np.asarray(self.centerline_ne, dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(self.centerline_ne)) or np.any(np.abs(self.centerline_ne) > MAX_COORD_M):
            raise WorldError(f"centerline_ne: every point must be finite and within {MAX_COORD_M:g} m of the origin")
        for i, choice in enumerate(self.route):
            if choice not in ROUTE_CHOICES:
                raise WorldError(f"route[{i}]: {choice!r} is not one of {ROUTE_CHOICES}")
        position = np.array([self.start.north_m, self.start.east_m, self.start.down_m])
        if not np.all(np.isfinite(position)) or np.any(np.abs(position) > MAX_COORD_M):
            raise WorldError(f"start: position must be finite and within {MAX_COORD_M:g} m of the origin")
        q = np.asarray(self.start.q_wxyz, dtype=np.float64)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or not 0.99 < float(np.linalg.norm(q)) < 1.01:
            raise WorldError(f"start.q_wxyz: {self.start.q_wxyz} is not a unit quaternion (w, x, y, z)")
        if self.ceiling_height_m is not None and not (
            math.isfinite(self.ceiling_height_m) and 0.0 < self.ceiling_height_m <= MAX_COORD_M
        ):
            raise WorldError(f"ceiling_height_m: {self.ceiling_height_m} must be positive (or null for an open top)")
        for k, j in enumerate(self.junctions):
            if not (0.0 < j.width_m <= MAX_COORD_M) or max(abs(j.north_m), abs(j.east_m)) > MAX_COORD_M:
                raise WorldError(f"junctions[{k}]: width must be positive, position within {MAX_COORD_M:g} m")

    # ----------------------------------------------------------------- geometry

    def bounds_ne(self) -> tuple[float, float, float, float]:
        """(north_min, north_max, east_min, east_max) of all boxes and the centre-line."""
        pts = [
            self.boxes[:, [0, 2]],
            self.boxes[:, [1, 3]],
            self.centerline_ne,
            np.array([[self.start.north_m, self.start.east_m]]),
        ]
        allp = np.concatenate([p for p in pts if len(p)], axis=0)
        return float(allp[:, 0].min()), float(allp[:, 0].max()), float(allp[:, 1].min()), float(allp[:, 1].max())

    def occupancy(self, height_m: float, resolution_m: float) -> tuple[BoolGrid, tuple[float, float]]:
        """Ground-truth occupancy of the horizontal slice `height_m` above the floor.

        Returns (grid bool (rows, cols), (origin_north_m, origin_east_m)); origin is the south-west
        corner of cell [0, 0] and a multiple of `resolution_m`, so grids of one resolution align.
        """
        if not (resolution_m > 0 and math.isfinite(resolution_m)):
            raise WorldError(f"resolution_m must be positive, got {resolution_m}")
        n0, n1, e0, e1 = self.bounds_ne()
        eps = 1e-6  # box edges on cell edges (PGM imports) must not gain a row from rounding
        origin_n = math.floor(n0 / resolution_m + eps) * resolution_m
        origin_e = math.floor(e0 / resolution_m + eps) * resolution_m
        rows = max(1, math.ceil((n1 - origin_n) / resolution_m - eps))
        cols = max(1, math.ceil((e1 - origin_e) / resolution_m - eps))
        if rows * cols > MAX_RASTER_CELLS:
            raise WorldError(
                f"a {rows} x {cols} occupancy grid at {resolution_m} m is too large (max {MAX_RASTER_CELLS})"
            )
        grid = np.zeros((rows, cols), dtype=bool)
        down = -float(height_m)
        spans = self.boxes[(self.boxes[:, 4] <= down) & (self.boxes[:, 5] >= down)]
        # cells whose centre (i + 0.5) * res lies inside [min, max]
        i0 = np.ceil((spans[:, 0] - origin_n) / resolution_m - 0.5).astype(int)
        i1 = np.floor((spans[:, 1] - origin_n) / resolution_m - 0.5).astype(int) + 1
        j0 = np.ceil((spans[:, 2] - origin_e) / resolution_m - 0.5).astype(int)
        j1 = np.floor((spans[:, 3] - origin_e) / resolution_m - 0.5).astype(int) + 1
        for a, b, c, d in zip(
            np.clip(i0, 0, rows), np.clip(i1, 0, rows), np.clip(j0, 0, cols), np.clip(j1, 0, cols), strict=True
        ):
            grid[a:b, c:d] = True
        return grid, (origin_n, origin_e)

    def triangle_mesh(self) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
        """All boxes, the floor and the ceiling as one triangle soup: vertices (V, 3), triangles (T, 3)."""
        boxes = self.boxes
        n0, n1, e0, e1 = self.bounds_ne()
        margin = 50.0  # planes reach past every wall so no ray escapes between them
        slabs = []
        if self.floor:
            slabs.append([n0 - margin, n1 + margin, e0 - margin, e1 + margin, 0.0, 0.0])
        if self.ceiling_height_m is not None:
            h = -float(self.ceiling_height_m)
            slabs.append([n0 - margin, n1 + margin, e0 - margin, e1 + margin, h, h])
        if slabs:
            boxes = np.concatenate([boxes, np.asarray(slabs)], axis=0)
        return _boxes_to_mesh(boxes)

    def raycast_scene(self) -> RaycastScene:
        """A ray-casting scene holding this world (built once per call)."""
        return RaycastScene(*self.triangle_mesh())

    def is_free(self, north_m: float, east_m: float, height_m: float, radius_m: float = 0.0) -> bool:
        """True if a vertical cylinder of `radius_m` at this point touches no box at this height."""
        down = -height_m
        b = self.boxes
        hit = (
            (b[:, 0] - radius_m <= north_m)
            & (north_m <= b[:, 1] + radius_m)
            & (b[:, 2] - radius_m <= east_m)
            & (east_m <= b[:, 3] + radius_m)
            & (b[:, 4] <= down)
            & (down <= b[:, 5])
        )
        return not bool(hit.any())

    # ----------------------------------------------------------------- (de)serialisation

    def to_dict(self) -> dict[str, Any]:
        q = self.start.q_wxyz
        return {
            "name": self.name,
            "kind": self.kind,
            "seed": self.seed,
            "floor": self.floor,
            "ceiling_height_m": self.ceiling_height_m,
            "start": {
                "north_m": self.start.north_m,
                "east_m": self.start.east_m,
                "down_m": self.start.down_m,
                "q_wxyz": [float(v) for v in q],
            },
            "route": list(self.route),
            "junctions": [
                {
                    "north_m": j.north_m,
                    "east_m": j.east_m,
                    "heading_in_rad": j.heading_in_rad,
                    "exits": list(j.exits),
                    "choice": j.choice,
                    "width_m": j.width_m,
                }
                for j in self.junctions
            ],
            "centerline_ne": [[round(float(a), 4), round(float(b), 4)] for a, b in self.centerline_ne],
            "boxes": [[round(float(v), 4) for v in row] for row in self.boxes],
            "extras": _plain(self.extras),
        }


def _plain(value: Any) -> Any:
    """Numpy values inside `extras` -> plain YAML/JSON types."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _check_boxes(boxes: Any) -> FloatArray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 6))
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise WorldError(f"boxes: expected shape (N, 6), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > MAX_COORD_M):
        raise WorldError(f"boxes: NaN, inf or a coordinate beyond {MAX_COORD_M:g} m of the origin")
    bad = np.nonzero((arr[:, 0] > arr[:, 1]) | (arr[:, 2] > arr[:, 3]) | (arr[:, 4] > arr[:, 5]))[0]
    if len(bad):
        raise WorldError(f"boxes[{bad[0]}]: min greater than max in {arr[bad[0]].tolist()}")
    return arr


def _boxes_to_mesh(boxes: FloatArray) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """Boxes (N, 6) -> 8 vertices and 12 outward-wound triangles each."""
    n = len(boxes)
    # corner k has bit 0 -> north max, bit 1 -> east max, bit 2 -> down max
    idx_n = np.array([0, 1, 0, 1, 0, 1, 0, 1])
    idx_e = np.array([2, 2, 3, 3, 2, 2, 3, 3])
    idx_d = np.array([4, 4, 4, 4, 5, 5, 5, 5])
    verts = np.stack([boxes[:, idx_n], boxes[:, idx_e], boxes[:, idx_d]], axis=-1).reshape(-1, 3)
    faces = np.array(
        [
            [0, 2, 1],
            [1, 2, 3],  # down min (top)
            [4, 5, 6],
            [5, 7, 6],  # down max (bottom)
            [0, 1, 4],
            [1, 5, 4],  # east min
            [2, 6, 3],
            [3, 6, 7],  # east max
            [0, 4, 2],
            [2, 4, 6],  # north min
            [1, 3, 5],
            [3, 7, 5],  # north max
        ]
    )
    tris = (faces[None, :, :] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3)
    return verts.astype(np.float32), tris.astype(np.int32)


# --------------------------------------------------------------------------- grids -> boxes


def grid_to_rects(occ: BoolGrid) -> list[tuple[int, int, int, int]]:
    """Cover the True cells of a 2D grid with disjoint rectangles (r0, r1, c0, c1), ends exclusive.

    Row runs are merged with identical runs in the following rows, which keeps walls and solid
    regions to a few boxes each.
    """
    occ = np.asarray(occ, dtype=bool)
    rects: list[tuple[int, int, int, int]] = []
    open_runs: dict[tuple[int, int], int] = {}
    for r in range(occ.shape[0] + 1):
        runs: set[tuple[int, int]] = set()
        if r < occ.shape[0]:
            edges = np.diff(np.concatenate([[0], occ[r].view(np.int8), [0]]))
            starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
            runs = set(zip(starts.tolist(), ends.tolist(), strict=True))
        for run in list(open_runs):
            if run not in runs:
                rects.append((open_runs.pop(run), r, run[0], run[1]))
        for run in runs:
            open_runs.setdefault(run, r)
    return rects


def world_from_grid(
    occ: BoolGrid,
    resolution_m: float,
    wall_height_m: float,
    origin_ne_m: tuple[float, float] = (0.0, 0.0),
    **world_kwargs: Any,
) -> World:
    """Extrude an occupancy grid (indexed [i, j] as in `World.occupancy`) into floor-to-ceiling boxes."""
    occ = np.asarray(occ, dtype=bool)
    if occ.ndim != 2:
        raise WorldError(f"occupancy grid must be 2D, got shape {occ.shape}")
    if not resolution_m > 0 or not wall_height_m > 0:
        raise WorldError("resolution_m and wall_height_m must be positive")
    on, oe = origin_ne_m
    rects = np.asarray(grid_to_rects(occ), dtype=np.float64).reshape(-1, 4)
    boxes = np.column_stack(
        [
            on + rects[:, 0] * resolution_m,
            on + rects[:, 1] * resolution_m,
            oe + rects[:, 2] * resolution_m,
            oe + rects[:, 3] * resolution_m,
            np.full(len(rects), -wall_height_m),
            np.zeros(len(rects)),
        ]
    )
    world_kwargs.setdefault("ceiling_height_m", wall_height_m)
    return World(boxes=boxes, **world_kwargs)


def read_pgm_occupancy(path: str | Path, unknown_as_occupied: bool = True) -> BoolGrid:
    """A map_server-style PGM as an occupancy grid in image orientation (row 0 = top of the image)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            if img.format != "PPM" or img.mode not in ("L", "I", "I;16", "I;16B"):
                raise WorldError(f"{path}: not a greyscale PGM (format {img.format}, mode {img.mode})")
            maxval = 255 if img.mode == "L" else 65535
            pixels = np.asarray(img, dtype=np.float64)
    except FileNotFoundError as exc:
        raise WorldError(f"map image not found: {path}") from exc
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        if isinstance(exc, WorldError):
            raise
        raise WorldError(f"{path}: unreadable PGM ({exc})") from None
    darkness = (maxval - pixels) / maxval
    occupied = darkness > _OCC_THRESH
    if unknown_as_occupied:
        occupied |= darkness >= _FREE_THRESH
    return occupied


def world_from_pgm(
    path: str | Path,
    resolution_m: float,
    wall_height_m: float = 2.6,
    unknown_as_occupied: bool = True,
    origin_ne_m: tuple[float, float] = (0.0, 0.0),
    flight_height_m: float = 1.0,
) -> World:
    """A floor plan image (PGM, ROS map_server thresholds) extruded into walls `wall_height_m` tall.

    The image's top is north and its left is west; `origin_ne_m` is the south-west corner of the
    bottom-left pixel. Unknown pixels are solid by default (nobody should fly into them). The start
    pose is the free point farthest from any wall, facing north.
    """
    occ_image = read_pgm_occupancy(path, unknown_as_occupied)
    return world_from_image(occ_image, resolution_m, path, wall_height_m, origin_ne_m, flight_height_m)


def world_from_ros_map(
    path: str | Path,
    wall_height_m: float = 2.6,
    unknown_as_occupied: bool = True,
    flight_height_m: float = 1.0,
    data: Any = None,
) -> World:
    """A ROS map_server map (its YAML file, `sim.ros_map`; `data`: that file's parsed YAML where the caller has
    it) extruded as `world_from_pgm` does, at its own resolution and origin."""
    from sim.ros_map import RosMapError, read_ros_map

    try:
        m = read_ros_map(path, data)
    except RosMapError as exc:
        raise WorldError(str(exc)) from None
    occ_image = m.solid(unknown_as_occupied)
    return world_from_image(occ_image, m.resolution_m, path, wall_height_m, m.origin_ne_m, flight_height_m)


def world_from_image(
    occ_image: BoolGrid,
    resolution_m: float,
    source: str | Path,
    wall_height_m: float = 2.6,
    origin_ne_m: tuple[float, float] = (0.0, 0.0),
    flight_height_m: float = 1.0,
) -> World:
    """Solid cells in image orientation (row 0 the top, north) extruded into walls; the start pose is the free
    point farthest from any wall, facing north."""
    from scipy import ndimage

    occ = occ_image[::-1]  # image rows run top (north) to bottom; grid rows grow northwards
    free = ~occ
    if not free.any():
        raise WorldError(f"{source}: the map has no free cell")
    clearance = ndimage.distance_transform_edt(free)
    i, j = np.unravel_index(int(np.argmax(clearance)), clearance.shape)
    on, oe = origin_ne_m
    start = PoseNED.from_yaw(
        float(on + (i + 0.5) * resolution_m), float(oe + (j + 0.5) * resolution_m), -flight_height_m, 0.0
    )
    return world_from_grid(
        occ,
        resolution_m,
        wall_height_m,
        origin_ne_m,
        name=Path(source).stem,
        kind="pgm",
        start=start,
        extras={"source": str(source), "resolution_m": resolution_m},
    )


# --------------------------------------------------------------------------- files


def _num(d: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    value = d.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise WorldError(f"{where}.{key}: expected a number, got {value!r}")
    return float(value)


def world_from_dict(data: Any, where: str = "world") -> World:
    """Build a World from the mapping `World.to_dict` writes (the YAML/JSON world format)."""
    if not isinstance(data, dict):
        raise WorldError(f"{where}: expected a mapping at the top level")
    known = WORLD_KEYS
    extra = set(data) - known
    if extra:
        raise WorldError(f"{where}: unknown keys {sorted(extra)} (known: {', '.join(sorted(known))})")
    if "boxes" not in data:
        raise WorldError(f"{where}: missing 'boxes'")
    boxes = data["boxes"]
    if not isinstance(boxes, list) or not all(isinstance(b, list) and len(b) == 6 for b in boxes):
        raise WorldError(f"{where}.boxes: expected a list of [n_min, n_max, e_min, e_max, d_min, d_max]")
    start_d = data.get("start", {})
    if not isinstance(start_d, dict):
        raise WorldError(f"{where}.start: expected a mapping")
    if "q_wxyz" in start_d:
        q = start_d["q_wxyz"]
        if not isinstance(q, list) or len(q) != 4:
            raise WorldError(f"{where}.start.q_wxyz: expected 4 numbers")
        qd = dict(zip("wxyz", q, strict=True))
        w_, x_, y_, z_ = (_num(qd, c, f"{where}.start.q_wxyz") for c in "wxyz")
        start = PoseNED(
            _num(start_d, "north_m", f"{where}.start", 0.0),
            _num(start_d, "east_m", f"{where}.start", 0.0),
            _num(start_d, "down_m", f"{where}.start", -1.0),
            (w_, x_, y_, z_),
        )
    else:
        start = PoseNED.from_yaw(
            _num(start_d, "north_m", f"{where}.start", 0.0),
            _num(start_d, "east_m", f"{where}.start", 0.0),
            _num(start_d, "down_m", f"{where}.start", -1.0),
            _num(start_d, "yaw_rad", f"{where}.start", 0.0),
        )
    junctions = []
    junctions_d = data.get("junctions") or []
    if not isinstance(junctions_d, list):
        raise WorldError(f"{where}.junctions: expected a list")
    extras = data.get("extras") or {}
    if not isinstance(extras, dict):
        raise WorldError(f"{where}.extras: expected a mapping")
    for k, jd in enumerate(junctions_d):
        w = f"{where}.junctions[{k}]"
        if not isinstance(jd, dict):
            raise WorldError(f"{w}: expected a mapping")
        exits = jd.get("exits", [])
        choice = jd.get("choice", "straight")
        if not isinstance(exits, list) or any(e not in ROUTE_CHOICES for e in exits) or choice not in ROUTE_CHOICES:
            raise WorldError(f"{w}: exits and choice must be among {ROUTE_CHOICES}")
        junctions.append(
            Junction(
                _num(jd, "north_m", w),
                _num(jd, "east_m", w),
                _num(jd, "heading_in_rad", w, 0.0),
                tuple(exits),
                choice,
                _num(jd, "width_m", w, 1.5),
            )
        )
    ceiling = data.get("ceiling_height_m", 2.6)
    if ceiling is not None:  # an explicit null means an open top
        ceiling = _num(data, "ceiling_height_m", where, 2.6)
    route = data.get("route") or []
    if not isinstance(route, list):
        raise WorldError(f"{where}.route: expected a list")
    seed = data.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise WorldError(f"{where}.seed: expected an integer or null")
    try:
        return World(
            boxes=np.asarray(boxes, dtype=np.float64) if boxes else np.zeros((0, 6)),
            name=str(data.get("name", "world")),
            kind=str(data.get("kind", "custom")),
            seed=seed,
            floor=bool(data.get("floor", True)),
            ceiling_height_m=ceiling,
            start=start,
            junctions=junctions,
            route=list(route),
            centerline_ne=np.asarray(data.get("centerline_ne") or np.zeros((0, 2)), dtype=np.float64),
            extras=dict(extras),
        )
    except (TypeError, ValueError) as exc:
        if isinstance(exc, WorldError):
            raise
        raise WorldError(f"{where}: {exc}") from None


def load_world(path: str | Path) -> World:
    """Load a world from a .yaml/.yml or .json file (the format `save_world` writes), or a ROS map_server map's
    YAML file (`world_from_ros_map`)."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError as exc:
        raise WorldError(f"world file not found: {p}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise WorldError(f"cannot read world file {p}: {exc}") from None
    try:
        data = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise WorldError(f"{p}: not valid {'JSON' if p.suffix.lower() == '.json' else 'YAML'}: {exc}") from None
    from sim.ros_map import is_map_yaml

    if is_map_yaml(data):
        return world_from_ros_map(p, data=data)
    return world_from_dict(data, where=p.name)


def save_world(world: World, path: str | Path) -> None:
    """Write a world as YAML (or JSON for a .json path)."""
    p = Path(path)
    data = world.to_dict()
    if p.suffix.lower() == ".json":
        p.write_text(json.dumps(data))
    else:
        p.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=200))
