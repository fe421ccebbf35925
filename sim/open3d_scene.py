"""open3d adapter: the only module that imports open3d. A triangle mesh in, rays cast against it out.

open3d is imported when a scene is first built (worlds are loaded, generated and scored without it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class RayHits:
    """Per ray: distance along the ray in units of its direction's length (inf: no hit), the hit triangle's
    unit normal (3,) and its index (meaningless where nothing is hit)."""

    t_hit: NDArray[np.float32]
    normals: NDArray[np.float32]
    triangle_ids: NDArray[np.int64]


class RaycastScene:
    """An `open3d.t.geometry.RaycastingScene` holding one static mesh."""

    def __init__(self, vertices: NDArray[np.float32], triangles: NDArray[np.int32]) -> None:
        import open3d as o3d

        self._o3d: Any = o3d
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor.from_numpy(np.ascontiguousarray(vertices, dtype=np.float32))
        mesh.triangle.indices = o3d.core.Tensor.from_numpy(np.ascontiguousarray(triangles, dtype=np.int32))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(mesh)

    def cast(self, rays: NDArray[np.float32], nthreads: int = 1) -> RayHits:
        """Cast rays (N, 6): origin xyz then direction xyz."""
        hits = self._scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays), nthreads=nthreads)
        return RayHits(
            hits["t_hit"].numpy(), hits["primitive_normals"].numpy(), hits["primitive_ids"].numpy().astype(np.int64)
        )
