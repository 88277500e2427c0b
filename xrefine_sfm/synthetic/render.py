"""Supersampled ray-cast rendering of the textured mesh, plus z-depth maps at pixel centres.

Pixel (i, j) covers [i, i+1) x [j, j+1) (COLMAP's convention); it is the box-filtered mean of s x s rays
through i + (k + 0.5)/s, j + (l + 0.5)/s. Each ray's hit gives a triangle and barycentrics, which map
affinely to atlas coordinates (texels sampled bilinearly) and to a Gouraud-interpolated, view-independent
shading. No per-pixel Python loops: rays are processed in row blocks of about a million samples.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .cameras import PinholeCamera, Pose, rotate
from .mesh import Mesh
from .raycast import INVALID, MeshRaycaster

CHUNK_SAMPLES = 1 << 20
THREADS = 2
SKY_HORIZON = np.array([0.78, 0.82, 0.86], np.float32)
SKY_ZENITH = np.array([0.36, 0.52, 0.82], np.float32)


@dataclass
class Shader:
    """Per-triangle lookup table and the texture atlas the renderer samples."""

    table: np.ndarray  # (T, 9) float32: atlas q0 (2), q1 - q0 (2), q2 - q0 (2), shade s0, s1 - s0, s2 - s0
    atlas: np.ndarray  # (H * W, 3) uint8, flattened atlas
    atlas_width: int

    @classmethod
    def build(
        cls,
        mesh: Mesh,
        vertex_uv: np.ndarray,
        atlas: np.ndarray,
        lights: list[tuple[np.ndarray, float]],
        ambient: float,
    ) -> Shader:
        tri = mesh.triangles
        v0, v1, v2 = (mesh.vertices[tri[:, k]] for k in range(3))
        face_normals = np.cross(v1 - v0, v2 - v0)  # length = 2 x area: area-weighted vertex normals
        normals = np.zeros_like(mesh.vertices)
        for k in range(3):
            np.add.at(normals, tri[:, k], face_normals)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        shade = np.full(len(normals), ambient)
        for direction, strength in lights:
            shade += strength * np.clip(np.einsum("ij,j->i", normals, direction), 0.0, None)
        q, s = vertex_uv[tri], shade[tri]
        table = np.concatenate(
            [
                q[:, 0],
                q[:, 1] - q[:, 0],
                q[:, 2] - q[:, 0],
                s[:, :1],
                s[:, 1:2] - s[:, :1],
                s[:, 2:] - s[:, :1],
            ],
            axis=1,
        )
        return cls(table.astype(np.float32), atlas.reshape(-1, 3), atlas.shape[1])

    def shade(self, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Shaded colour (N, 3) float32 in [0, ~1.5] of hits on triangles `prim` at barycentrics (u, v)."""
        rows = np.take(self.table, prim.astype(np.int64), axis=0)
        a, b = bary[:, :1], bary[:, 1:]
        q = rows[:, 0:2] + a * rows[:, 2:4]
        q += b * rows[:, 4:6]
        shade = rows[:, 6:7] + a * rows[:, 7:8]
        shade += b * rows[:, 8:9]
        colour = self.bilinear(q)
        colour *= shade * np.float32(1.0 / 255.0)
        return colour

    def bilinear(self, q: np.ndarray) -> np.ndarray:
        """Bilinear atlas lookup at (x, y) positions (texel centres at integers), float32 0..255."""
        x0 = q[:, 0].astype(np.int64)  # q >= 0 inside every chart's gutter, so truncation is floor
        y0 = q[:, 1].astype(np.int64)
        fx = (q[:, 0] - x0)[:, None]
        fy = (q[:, 1] - y0)[:, None]
        gx = 1.0 - fx
        i = y0 * self.atlas_width + x0
        top = np.take(self.atlas, i, axis=0) * gx
        top += np.take(self.atlas, i + 1, axis=0) * fx
        bottom = np.take(self.atlas, i + self.atlas_width, axis=0) * gx
        bottom += np.take(self.atlas, i + self.atlas_width + 1, axis=0) * fx
        top *= 1.0 - fy
        bottom *= fy
        top += bottom
        return top


def render(
    raycaster: MeshRaycaster, shader: Shader, camera: PinholeCamera, pose: Pose, supersampling: int, sky: bool
) -> np.ndarray:
    """Linear radiance image (H, W, 3) float32: the box-filtered mean of supersampling^2 rays per pixel."""
    s = supersampling
    offsets = (np.arange(s) + 0.5) / s
    R, center = pose.R, pose.center
    # World ray direction R^T (a, b, 1) = a R[0] + b R[1] + R[2], built as an outer sum (cheaper than pixel_rays).
    across = (((np.arange(camera.width)[:, None] + offsets).ravel() - camera.cx) / camera.fx)[:, None] * R[0]
    image = np.empty((camera.height, camera.width, 3), np.float32)
    rows = max(1, CHUNK_SAMPLES // (camera.width * s * s))

    def block(r0: int) -> None:
        r1 = min(r0 + rows, camera.height)
        down = (((np.arange(r0, r1)[:, None] + offsets).ravel() - camera.cy) / camera.fy)[:, None] * R[1] + R[
            2
        ]
        rays = np.empty((len(down), len(across), 6), np.float32)
        rays[..., :3] = center
        rays[..., 3:] = down[:, None, :] + across[None, :, :]
        rays = rays.reshape(-1, 6)
        prim, bary = raycaster.cast_raw(rays)
        hit = prim != INVALID
        if hit.all():
            colour = shader.shade(prim, bary)
        else:
            colour = np.zeros((len(rays), 3), np.float32)
            colour[hit] = shader.shade(prim[hit], bary[hit])
            if sky:
                colour[~hit] = sky_colour(rays[~hit, 3:])
        image[r0:r1] = colour.reshape(r1 - r0, s, camera.width, s, 3).mean(axis=(1, 3))

    with ThreadPoolExecutor(THREADS) as pool:  # numpy releases the GIL in the heavy array operations
        list(pool.map(block, range(0, camera.height, rows)))
    return image


def depth_map(raycaster: MeshRaycaster, camera: PinholeCamera, pose: Pose) -> np.ndarray:
    """z-depth (H, W) float32 of the ray through each pixel centre (i + 0.5, j + 0.5); inf where nothing is hit."""
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width] + 0.5
    directions = rotate(pose.R.T, camera.pixel_rays(xs, ys).reshape(-1, 3))  # camera z = 1: t is the z-depth
    t, _ = raycaster.intersect(pose.center, directions)
    return t.reshape(camera.height, camera.width).astype(np.float32)


def sky_colour(directions: np.ndarray) -> np.ndarray:
    """A smooth sky gradient by elevation, for rays that leave an outdoor scene."""
    elevation = np.clip(directions[:, 2] / np.linalg.norm(directions, axis=1), 0.0, 1.0) ** 0.6
    return SKY_HORIZON + (SKY_ZENITH - SKY_HORIZON) * elevation[:, None].astype(np.float32)


def texel_sizes(
    raycaster: MeshRaycaster,
    mesh: Mesh,
    camera: PinholeCamera,
    poses: list[Pose],
    budget: float,
    detail: float = 0.8,
    stride: int = 8,
) -> np.ndarray:
    """Texel size (metres) per surface from a coarse preview of every view.

    A surface gets texels slightly finer (`detail`) than one pixel at the 10th-percentile distance it is
    seen from; surfaces no view sees get coarse charts. If the total exceeds `budget` texels, all sizes grow
    by the same factor, and no chart side exceeds 8190 texels.
    """
    f = 0.5 * (camera.fx + camera.fy)
    ys, xs = np.mgrid[stride // 2 : camera.height : stride, stride // 2 : camera.width : stride] + 0.5
    rays = camera.pixel_rays(xs, ys).reshape(-1, 3)
    surface_ids, distances = [], []
    for pose in poses:
        directions = rotate(pose.R.T, rays)
        t, tri = raycaster.intersect(pose.center, directions)
        hit = tri >= 0
        surface_ids.append(mesh.surface_of_triangle[tri[hit]])
        distances.append(t[hit] * np.linalg.norm(directions[hit], axis=1))
    surface_ids, distances = np.concatenate(surface_ids), np.concatenate(distances)
    sizes = np.array([s.size for s in mesh.surfaces], np.float64)
    texel = sizes.max(axis=1) / 64.0  # unseen surfaces
    order = np.argsort(surface_ids, kind="stable")
    ids, starts = np.unique(surface_ids[order], return_index=True)
    for sid, group in zip(ids, np.split(distances[order], starts[1:])):
        texel[sid] = detail * np.percentile(group, 10) / f
    total = float(np.sum(sizes[:, 0] * sizes[:, 1] / texel**2))
    if total > budget:
        texel *= np.sqrt(total / budget)
    return np.maximum(texel, sizes.max(axis=1) / 8190.0)
