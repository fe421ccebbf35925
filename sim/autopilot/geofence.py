"""Geofence of the mock autopilot: the uploaded fence plan in local NED, and PX4's containment rule.

PX4 (src/modules/navigator/geofence.cpp) breaches when the vehicle is outside every inclusion area
(if there is any) or inside any exclusion area; polygons and circles count alike. GF_MAX_HOR_DIST
and GF_MAX_VER_DIST (0 = off) add a cylinder around home. What happens on a breach is GF_ACTION:
0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land (the commander applies it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.autopilot import mission as m

GF_ACTIONS: dict[int, str] = {0: "none", 1: "warning", 2: "hold", 3: "return", 4: "terminate", 5: "land"}
Vec = NDArray[np.float64]


@dataclass(frozen=True)
class Polygon:
    vertices_ne_m: Vec  # (n, 2) north, east in local NED metres, n >= 3
    inclusion: bool

    def contains(self, north_m: float, east_m: float) -> bool:
        """Even-odd ray casting (a point on an edge may fall either way)."""
        v = self.vertices_ne_m
        inside = False
        n = len(v)
        for i in range(n):
            (n1, e1), (n2, e2) = v[i], v[(i + 1) % n]
            if (e1 > east_m) != (e2 > east_m):
                cross_n = n1 + (east_m - e1) * (n2 - n1) / (e2 - e1)
                if north_m < cross_n:
                    inside = not inside
        return inside


@dataclass(frozen=True)
class Circle:
    centre_ne_m: Vec  # (2,)
    radius_m: float
    inclusion: bool

    def contains(self, north_m: float, east_m: float) -> bool:
        return float(np.hypot(north_m - self.centre_ne_m[0], east_m - self.centre_ne_m[1])) <= self.radius_m


@dataclass(frozen=True)
class Fence:
    """All fence areas; an empty fence never breaches."""

    areas: tuple[Polygon | Circle, ...] = ()

    @property
    def empty(self) -> bool:
        return not self.areas

    def breached(self, position_ned_m: Vec) -> bool:
        north, east = float(position_ned_m[0]), float(position_ned_m[1])
        inclusions = [a for a in self.areas if a.inclusion]
        if inclusions and not any(a.contains(north, east) for a in inclusions):
            return True
        return any(a.contains(north, east) for a in self.areas if not a.inclusion)


def breached_limits(position_ned_m: Vec, home_ned_m: Vec, max_hor_m: float, max_ver_m: float) -> bool:
    """GF_MAX_HOR_DIST / GF_MAX_VER_DIST from home (0 or less = that limit is off)."""
    d = np.asarray(position_ned_m) - np.asarray(home_ned_m)
    if max_hor_m > 0 and float(np.hypot(d[0], d[1])) > max_hor_m:
        return True
    return max_ver_m > 0 and -float(d[2]) > max_ver_m


def from_items(items: list[m.Item], to_ne_m: Callable[[float, float], tuple[float, float]]) -> Fence:
    """Fence plan items (already checked by mission.check_item / check_polygons) -> Fence.

    to_ne_m(lat_deg, lon_deg) -> (north_m, east_m) converts a fence point into local NED.
    """
    areas: list[Polygon | Circle] = []
    i = 0
    while i < len(items):
        item = items[i]
        if item.command in (m.NAV_FENCE_POLYGON_VERTEX_INCLUSION, m.NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            count = int(item.param1)
            pts = np.array([to_ne_m(it.lat_deg, it.lon_deg) for it in items[i : i + count]], dtype=np.float64)
            areas.append(Polygon(pts, item.command == m.NAV_FENCE_POLYGON_VERTEX_INCLUSION))
            i += count
            continue
        if item.command in (m.NAV_FENCE_CIRCLE_INCLUSION, m.NAV_FENCE_CIRCLE_EXCLUSION):
            centre = np.array(to_ne_m(item.lat_deg, item.lon_deg), dtype=np.float64)
            areas.append(Circle(centre, float(item.param1), item.command == m.NAV_FENCE_CIRCLE_INCLUSION))
        i += 1  # NAV_FENCE_RETURN_POINT is stored, not used (PX4 multicopters return home)
    return Fence(tuple(areas))
