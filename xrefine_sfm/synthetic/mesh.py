"""Triangle-mesh primitives with surface coordinates, the building blocks of the synthetic scenes.

Every primitive is a `Surface`: one texture chart whose vertices carry metric surface coordinates `st`,
so texture detail has the same physical size on every object whatever its texel resolution.
Triangles are wound counter-clockwise seen from the front, so `cross(v1-v0, v2-v0)` is the outward normal
(used for shading).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Surface:
    """One texture chart: triangles, world vertices and metric surface coordinates in [0, size]."""

    vertices: np.ndarray  # (V, 3) float64, world frame, metres
    triangles: np.ndarray  # (T, 3) int64, counter-clockwise seen from the front
    st: np.ndarray  # (V, 2) float64, surface coordinates in metres
    size: tuple[float, float]  # extent of st along s and t, metres
    material: str  # texture family, see textures.MATERIALS


@dataclass
class Mesh:
    """All surfaces of a scene merged into one mesh; `surface_of_triangle` maps back to the charts."""

    vertices: (
        np.ndarray
    )  # (V, 3) float64 (float32-representable, so the float32 ray caster sees the same mesh)
    triangles: np.ndarray  # (T, 3) int64
    surface_of_triangle: np.ndarray  # (T,) int64
    surfaces: list[Surface]


def merge(surfaces: list[Surface]) -> Mesh:
    """Concatenate surfaces; vertices are rounded to float32 so float64 ground truth and float32 rays agree."""
    offsets = np.cumsum([0] + [len(s.vertices) for s in surfaces])
    vertices = np.concatenate([s.vertices for s in surfaces]).astype(np.float32).astype(np.float64)
    triangles = np.concatenate([s.triangles + o for s, o in zip(surfaces, offsets)])
    surface_of_triangle = np.concatenate([np.full(len(s.triangles), i) for i, s in enumerate(surfaces)])
    return Mesh(vertices, triangles.astype(np.int64), surface_of_triangle.astype(np.int64), surfaces)


def grid_triangles(nu: int, nv: int) -> np.ndarray:
    """Triangles of a (nv, nu) vertex grid in row-major order, counter-clockwise for s right / t up."""
    idx = np.arange(nu * nv).reshape(nv, nu)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    return np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])


def rect(center, normal, up, width: float, height: float, material: str) -> Surface:
    """A rectangle facing `normal`, with its t axis along `up` (projected orthogonal to the normal)."""
    normal = _unit(normal)
    up = _unit(np.asarray(up, float) - np.dot(up, normal) * normal)
    right = np.cross(up, normal)  # right x up = normal: counter-clockwise seen from the front
    corner = np.asarray(center, float) - 0.5 * width * right - 0.5 * height * up
    return plane_patch(corner, right, up, width, height, material)


def plane_patch(
    corner,
    s_axis,
    t_axis,
    width: float,
    height: float,
    material: str,
    holes: tuple[tuple[float, float, float, float], ...] = (),
) -> Surface:
    """A planar rectangle spanned by unit axes s, t (front = s x t), optionally with rectangular holes.

    Holes `(s0, t0, s1, t1)` are cut by splitting the rectangle into a grid along all hole edges and
    dropping the cells inside a hole; the holes are then filled by recesses or relief panels that share
    their edges exactly, so the surface stays closed.
    """
    s_cuts = np.unique(np.concatenate([[0.0, width], [h[0] for h in holes], [h[2] for h in holes]]))
    t_cuts = np.unique(np.concatenate([[0.0, height], [h[1] for h in holes], [h[3] for h in holes]]))
    ss, tt = np.meshgrid(s_cuts, t_cuts)
    st = np.stack([ss.ravel(), tt.ravel()], -1)
    tris = grid_triangles(len(s_cuts), len(t_cuts))
    if holes:
        centre = st[tris].mean(axis=1)
        inside = np.zeros(len(tris), bool)
        for s0, t0, s1, t1 in holes:
            inside |= (centre[:, 0] > s0) & (centre[:, 0] < s1) & (centre[:, 1] > t0) & (centre[:, 1] < t1)
        tris = tris[~inside]
    vertices = np.asarray(corner, float) + st[:, :1] * _unit(s_axis) + st[:, 1:] * _unit(t_axis)
    return Surface(vertices, tris, st, (width, height), material)


def heightfield(
    corner, s_axis, t_axis, width: float, height: float, heights: np.ndarray, material: str
) -> Surface:
    """A relief over the rectangle (s, t): `heights[nv, nu]` displaces along the front normal s x t.

    Border heights should be zero so the relief closes the hole it fills.
    """
    nv, nu = heights.shape
    s_axis, t_axis = _unit(s_axis), _unit(t_axis)
    normal = np.cross(s_axis, t_axis)
    ss, tt = np.meshgrid(np.linspace(0, width, nu), np.linspace(0, height, nv))
    st = np.stack([ss.ravel(), tt.ravel()], -1)
    vertices = (
        np.asarray(corner, float) + st[:, :1] * s_axis + st[:, 1:] * t_axis + heights.reshape(-1, 1) * normal
    )
    return Surface(vertices, grid_triangles(nu, nv), st, (width, height), material)


def random_relief(rng: np.random.Generator, nu: int, nv: int, amplitude: float) -> np.ndarray:
    """Smooth random heights in [0, amplitude] (bumps at several scales), tapered to zero at the border."""
    field = np.zeros((nv, nu))
    for cells, weight in ((3, 1.0), (7, 0.5), (15, 0.25)):
        coarse = rng.standard_normal((max(2, cells * nv // nu), cells)).astype(np.float32)
        field += weight * cv2.resize(coarse, (nu, nv), interpolation=cv2.INTER_CUBIC)
    field = (field - field.min()) / max(np.ptp(field), 1e-9)
    taper = np.outer(_taper(nv), _taper(nu))
    return amplitude * field * taper


def box(
    center, size, yaw: float, materials: tuple[str, ...], bottom: bool = False, top: Surface | None = None
) -> list[Surface]:
    """An axis-up box rotated by `yaw`; `center` is the centre of its bottom face.

    `top` replaces the top face (e.g. by a relief on a terrain block); each face is its own chart.
    """
    sx, sy, sz = size
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    mid = np.asarray(center, float) + 0.5 * sz * ez
    faces = [
        rect(mid + 0.5 * sx * ex, ex, ez, sy, sz, materials[0]),
        rect(mid - 0.5 * sx * ex, -ex, ez, sy, sz, materials[1 % len(materials)]),
        rect(mid + 0.5 * sy * ey, ey, ez, sx, sz, materials[2 % len(materials)]),
        rect(mid - 0.5 * sy * ey, -ey, ez, sx, sz, materials[3 % len(materials)]),
        top if top is not None else rect(mid + 0.5 * sz * ez, ez, ey, sx, sy, materials[4 % len(materials)]),
    ]
    if bottom:
        faces.append(rect(mid - 0.5 * sz * ez, -ez, ey, sx, sy, materials[5 % len(materials)]))
    return faces


def box_axes(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """The horizontal axes (x, y) of a box rotated by `yaw`, as used by `box`."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c, s, 0.0]), np.array([-s, c, 0.0])


def recess(
    corner, s_axis, t_axis, width: float, height: float, depth: float, back_material: str, side_material: str
) -> list[Surface]:
    """A rectangular niche behind the hole (corner, width x height) of a wall facing s x t."""
    s_axis, t_axis = _unit(s_axis), _unit(t_axis)
    inward = -np.cross(s_axis, t_axis)
    corner = np.asarray(corner, float)
    back = plane_patch(corner + depth * inward, s_axis, t_axis, width, height, back_material)
    far_s, far_t = corner + width * s_axis, corner + height * t_axis
    sides = [  # each side faces into the niche
        plane_patch(corner, inward, t_axis, depth, height, side_material),  # left (faces +s)
        plane_patch(
            far_s + depth * inward, -inward, t_axis, depth, height, side_material
        ),  # right (faces -s)
        plane_patch(
            corner + depth * inward, -inward, s_axis, depth, width, side_material
        ),  # bottom (faces +t)
        plane_patch(far_t, inward, s_axis, depth, width, side_material),  # top (faces -t)
    ]
    return [back] + sides


def cylinder(
    center, radius: float, height: float, segments: int, side_material: str, cap_material: str
) -> list[Surface]:
    """An upright cylinder standing on `center` (side chart wrapped once, plus a top cap)."""
    center = np.asarray(center, float)
    ang = np.linspace(0.0, 2 * np.pi, segments + 1)  # the seam vertex is duplicated for the texture wrap
    ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1) * radius
    zs = np.array([0.0, height])
    vertices = (center + ring[None, :, :] + zs[:, None, None] * np.array([0, 0, 1.0])).reshape(-1, 3)
    st = np.stack(np.meshgrid(ang * radius, zs), -1).reshape(-1, 2)
    side = Surface(vertices, grid_triangles(segments + 1, 2), st, (2 * np.pi * radius, height), side_material)
    top_center = center + np.array([0, 0, height])
    cap_vertices = np.concatenate([top_center[None], top_center + ring[:-1]])
    cap_st = cap_vertices[:, :2] - center[:2] + radius
    k = np.arange(segments)
    cap_tris = np.stack([np.zeros(segments, int), 1 + k, 1 + (k + 1) % segments], -1)
    cap = Surface(cap_vertices, cap_tris, cap_st, (2 * radius, 2 * radius), cap_material)
    return [side, cap]


def _taper(n: int, margin: float = 0.12) -> np.ndarray:
    x = np.linspace(0.0, 1.0, n)
    r = np.clip(np.minimum(x, 1 - x) / margin, 0.0, 1.0)
    return r * r * (3 - 2 * r)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)
