"""Ray casting against the scene mesh: open3d (Embree, float32) finds the triangle, float64 finishes the hit.

The float32 caster is exact enough to pick the right triangle; the hit distance is then recomputed in
float64 from that triangle's plane, so ground-truth points are exact to ~1e-12 m rather than ~1e-6 m.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID
CHUNK = 1 << 21  # rays per open3d call, to bound memory


class MeshRaycaster:
    """Casts rays (origin, direction) against a fixed triangle mesh."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        self.vertices = np.asarray(vertices, np.float64)
        self.triangles = np.asarray(triangles, np.int64)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3c.Tensor(self.vertices.astype(np.float32)), o3c.Tensor(self.triangles.astype(np.uint32))
        )
        v0, v1, v2 = (self.vertices[self.triangles[:, k]] for k in range(3))
        self.normals = np.cross(v1 - v0, v2 - v0)  # unnormalised; only the plane matters
        self.offsets = np.einsum("ij,ij->i", self.normals, v0)

    def cast_raw(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """open3d's hits for float32 rays (N, 6): triangle ids (N,) uint32 and barycentrics (N, 2)."""
        result = self._scene.cast_rays(o3c.Tensor(np.ascontiguousarray(rays, np.float32)))
        return result["primitive_ids"].numpy(), result["primitive_uvs"].numpy()

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays o + t d (float64 in and out): t (N,) in units of |d| (inf: no hit), triangle (N,).

        `origins` may be one point (3,) shared by all rays. Triangle ids are -1 where nothing is hit.
        """
        directions = np.asarray(directions, np.float64).reshape(-1, 3)
        origins = np.broadcast_to(np.asarray(origins, np.float64), directions.shape)
        t = np.full(len(directions), np.inf)
        tri = np.full(len(directions), -1, np.int64)
        for start in range(0, len(directions), CHUNK):
            sl = slice(start, start + CHUNK)
            prim, _ = self.cast_raw(np.concatenate([origins[sl], directions[sl]], axis=1))
            hit = prim != INVALID
            p = prim[hit].astype(np.int64)
            n = self.normals[p]
            o, d = origins[sl][hit], directions[sl][hit]
            t[sl][hit] = (self.offsets[p] - np.einsum("ij,ij->i", n, o)) / np.einsum("ij,ij->i", n, d)
            tri[sl][hit] = p
        return t, tri

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (N,) of each point to the nearest point of the mesh (open3d, float32: ~1e-6 m)."""
        query = o3c.Tensor(np.ascontiguousarray(np.asarray(points).reshape(-1, 3), np.float32))
        return self._scene.compute_distance(query).numpy().astype(np.float64)

    def visible(
        self, center: np.ndarray, points: np.ndarray, abs_tol: float, rel_tol: float = 0.0
    ) -> np.ndarray:
        """Whether each point is seen from `center`: the first surface along the ray lies within
        abs_tol + rel_tol * distance of the point (not in front of it)."""
        offsets = np.asarray(points, np.float64) - center
        dist = np.linalg.norm(offsets, axis=1)
        t, _ = self.intersect(center, offsets)  # t = 1 at the point itself
        return (1.0 - t) * dist <= abs_tol + rel_tol * dist
