"""ROS map_server maps: a YAML file naming an image, as map_server's and nav2's map_saver and slam_toolbox write them.

The keys (ROS map_server, nav2_map_server): `image` (its path, relative to the YAML file), `resolution` (m a
cell), `origin` [x, y, yaw] (the lower-left pixel's pose in the map frame: x east, y north), `negate` (0 / 1),
`occupied_thresh`, `free_thresh`, `mode` (`trinary`, the default, `scale` or `raw`). Other keys are ignored, as
map_server does. A pixel's shade is its grey level over the image's maximum (the mean of the colour channels),
`1 - shade` with negate; its occupancy is `1 - shade`: above occupied_thresh occupied, below free_thresh free,
unknown between (in `scale` mode, between is a partial occupancy, and a transparent pixel unknown); in `raw` mode
the grey level itself is the occupancy in percent, 0-100, any other value unknown. Yaw is not applied (map_server's
own users ignore it too): the image's top is north.

Everything is checked before the image's pixels are read: the YAML's size, every value's type and range, the
image's format and pixel count (so a hostile file cannot make this allocate more than MAX_PIXELS cells).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

MAX_YAML_BYTES = 1 << 20
MAX_PIXELS = 64_000_000  # 8000 x 8000 cells: 400 m a side at 5 cm
RESOLUTION_RANGE_M = (0.005, 1.0)
MODES = ("trinary", "scale", "raw")

BoolGrid = NDArray[np.bool_]


class RosMapError(ValueError):
    """A map YAML or image that cannot be read as a map_server map."""


@dataclass(frozen=True)
class RosMap:
    """A map in image orientation: row 0 is the image's top (north), column 0 its left (west)."""

    occupied: BoolGrid
    unknown: BoolGrid
    resolution_m: float
    origin_ne_m: tuple[float, float]  # north, east of the lower-left pixel's outer corner
    image: Path

    def solid(self, unknown_as_occupied: bool = True) -> BoolGrid:
        """Cells nobody should fly into: the occupied ones, and the unknown ones unless told otherwise."""
        return self.occupied | self.unknown if unknown_as_occupied else self.occupied.copy()


def is_map_yaml(data: Any) -> bool:
    """True for a parsed YAML mapping that is a map_server map (it names an image and a resolution)."""
    return isinstance(data, dict) and "image" in data and "resolution" in data


def read_yaml(path: str | Path) -> Any:
    """The parsed YAML of a file no larger than MAX_YAML_BYTES."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_YAML_BYTES + 1)
    except FileNotFoundError:
        raise RosMapError(f"map file not found: {p}") from None
    except OSError as exc:
        raise RosMapError(f"cannot read map file {p}: {exc.strerror or exc}") from None
    if len(raw) > MAX_YAML_BYTES:
        raise RosMapError(f"{p}: larger than {MAX_YAML_BYTES} bytes, not a map YAML")
    try:
        return yaml.safe_load(raw.decode("utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RosMapError(f"{p}: not valid YAML ({first})") from None


def _number(data: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    value = data.get(key, default)
    if value is None:
        raise RosMapError(f"{where}: missing '{key}'")
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RosMapError(f"{where}: '{key}' must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class MapParams:
    image: Path
    resolution_m: float
    origin_ne_m: tuple[float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: str


def map_params(data: Any, base_dir: Path, where: str) -> MapParams:
    """The checked values of a map YAML's mapping (`base_dir`: where a relative image path starts)."""
    if not is_map_yaml(data):
        raise RosMapError(f"{where}: not a map_server map (expected a mapping with 'image' and 'resolution')")
    image = data["image"]
    if not isinstance(image, str) or not image.strip():
        raise RosMapError(f"{where}: 'image' must be a file name, got {image!r}")
    res = _number(data, "resolution", where)
    lo, hi = RESOLUTION_RANGE_M
    if not lo <= res <= hi:
        raise RosMapError(f"{where}: 'resolution' {res} m is outside {lo}-{hi} m a cell")
    origin = data.get("origin", [0.0, 0.0, 0.0])
    if (
        not isinstance(origin, list)
        or len(origin) != 3
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in origin)
    ):
        raise RosMapError(f"{where}: 'origin' must be [x, y, yaw], three finite numbers, got {origin!r}")
    negate = data.get("negate", 0)
    if negate not in (0, 1) or isinstance(negate, float):
        raise RosMapError(f"{where}: 'negate' must be 0 or 1, got {negate!r}")
    occ_t = _number(data, "occupied_thresh", where, 0.65)
    free_t = _number(data, "free_thresh", where, 0.196)
    if not 0.0 <= free_t <= occ_t <= 1.0:
        raise RosMapError(f"{where}: need 0 <= free_thresh ({free_t}) <= occupied_thresh ({occ_t}) <= 1")
    mode = data.get("mode", "trinary")
    if mode not in MODES:
        raise RosMapError(f"{where}: 'mode' must be one of {', '.join(MODES)}, got {mode!r}")
    path = Path(image) if Path(image).is_absolute() else base_dir / image
    return MapParams(path, res, (float(origin[1]), float(origin[0])), bool(negate), occ_t, free_t, str(mode))


def _pixels(path: Path) -> tuple[NDArray[np.float64], NDArray[np.bool_] | None]:
    """Shade in [0, 1] (the mean of the colour channels over the maximum) and, where the image has one, opacity."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            w, h = img.size
            if w * h > MAX_PIXELS or w < 1 or h < 1:
                raise RosMapError(f"{path}: {w} x {h} pixels, more than {MAX_PIXELS} or empty")
            mode = img.mode
            if mode not in ("1", "L", "P", "RGB", "RGBA", "LA", "PA", "I", "I;16", "I;16B", "I;16L"):
                raise RosMapError(f"{path}: image mode {mode} is not a grey or colour map image")
            maxval = 65535.0 if mode.startswith("I") else 255.0
            image: Image.Image = img.convert("L") if mode in ("1", "P") else img.convert("LA") if mode == "PA" else img
            has_alpha = image.mode in ("LA", "RGBA")
            pixels = np.asarray(image, dtype=np.float64)
    except FileNotFoundError:
        raise RosMapError(f"map image not found: {path}") from None
    except RosMapError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise RosMapError(f"{path}: unreadable image ({exc})") from None
    opaque = None
    if pixels.ndim == 3:
        colour = pixels[..., :-1] if has_alpha else pixels
        if has_alpha:
            opaque = pixels[..., -1] >= maxval
        pixels = colour.mean(axis=2)
    return pixels / maxval, opaque


def occupancy(params: MapParams) -> RosMap:
    """Read the image a map YAML names and classify its pixels as map_server does."""
    shade, opaque = _pixels(params.image)
    if params.negate:
        shade = 1.0 - shade
    if params.mode == "raw":
        percent = np.rint(shade * 255.0)
        known = (percent >= 0) & (percent <= 100)
        occupied = known & (percent > 100.0 * params.occupied_thresh)
        free = known & (percent < 100.0 * params.free_thresh)
    else:
        occ = 1.0 - shade
        occupied = occ > params.occupied_thresh
        free = occ < params.free_thresh
        if params.mode == "scale" and opaque is not None:
            occupied &= opaque
            free &= opaque
    return RosMap(occupied, ~(occupied | free), params.resolution_m, params.origin_ne_m, params.image)


def read_ros_map(path: str | Path, data: Any = None) -> RosMap:
    """A map_server map from its YAML file (`data`: the file's parsed YAML, where the caller has read it)."""
    p = Path(path)
    return occupancy(map_params(read_yaml(p) if data is None else data, p.parent, p.name))


def resample(solid: BoolGrid, resolution_m: float, target_m: float) -> BoolGrid:
    """`solid` (image orientation, cells of resolution_m) on cells of target_m: a target cell is solid where any
    source cell it overlaps is (a thin wall stays a wall on coarser cells)."""
    if abs(resolution_m - target_m) < 1e-9 * target_m:
        return solid.copy()
    h, w = solid.shape
    rows, cols = max(1, int(round(h * resolution_m / target_m))), max(1, int(round(w * resolution_m / target_m)))
    ratio = target_m / resolution_m
    r0 = np.floor(np.arange(rows) * ratio).astype(int).clip(0, h - 1)
    r1 = np.maximum(r0 + 1, np.ceil((np.arange(rows) + 1) * ratio).astype(int)).clip(1, h)
    c0 = np.floor(np.arange(cols) * ratio).astype(int).clip(0, w - 1)
    c1 = np.maximum(c0 + 1, np.ceil((np.arange(cols) + 1) * ratio).astype(int)).clip(1, w)
    # any() over each target cell's source block, by prefix sums of the solid cells
    summed = np.zeros((h + 1, w + 1), dtype=np.int64)
    summed[1:, 1:] = solid.astype(np.int64).cumsum(0).cumsum(1)
    total = summed[r1][:, c1] - summed[r0][:, c1] - summed[r1][:, c0] + summed[r0][:, c0]
    return total > 0
