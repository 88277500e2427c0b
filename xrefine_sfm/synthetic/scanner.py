"""Simulated terrestrial laser scans, filtered like ETH3D's evaluation clouds.

A station casts rays over a regular azimuth x inclination grid in its own (slightly tilted, arbitrarily
yawed) frame, as a FARO-type scanner does, leaving out the cone below it. As ETH3D's GroundTruthCreator
does, only points visible in at least two images are kept: inside the image and not occluded, with a
0.01 m depth tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import PinholeCamera, Pose, rotate
from .raycast import MeshRaycaster

OCCLUSION_TOLERANCE = 0.01  # metres, GroundTruthCreator's default occlusion_depth_threshold
MIN_VIEWS = 2
MAX_INCLINATION_DEG = 150.0  # from the zenith; the tripod hides the rest


@dataclass(frozen=True)
class Station:
    """A scanner pose: x_world = rotation @ x_scan + position."""

    rotation: np.ndarray
    position: np.ndarray

    @classmethod
    def sample(cls, rng: np.random.Generator, position: np.ndarray) -> Station:
        """A levelled scanner (tilt within 2 degrees) with a random heading at `position`."""
        yaw, pitch, roll = rng.uniform(0, 2 * np.pi), *np.deg2rad(rng.uniform(-2, 2, 2))
        cz, sz, cy, sy, cx, sx = (
            np.cos(yaw),
            np.sin(yaw),
            np.cos(pitch),
            np.sin(pitch),
            np.cos(roll),
            np.sin(roll),
        )
        Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        return cls(Rz @ Ry @ Rx, np.asarray(position, np.float64))

    @property
    def matrix(self) -> np.ndarray:
        """global_T_scan, the 4x4 matrix the .mlp stores."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.rotation, self.position
        return m

    def to_scanner(self, points_world: np.ndarray) -> np.ndarray:
        return rotate(self.rotation.T, points_world - self.position)


def scan(raycaster: MeshRaycaster, station: Station, step_deg: float) -> np.ndarray:
    """World points (N, 3) float64 hit by the station's spherical ray grid, in grid order."""
    step = np.deg2rad(step_deg)
    azimuth = np.arange(0.0, 2 * np.pi, step)
    inclination = np.arange(0.5 * step, np.deg2rad(MAX_INCLINATION_DEG), step)
    rows = max(1, (1 << 21) // len(azimuth))
    points = []
    for r0 in range(0, len(inclination), rows):
        inc, az = np.meshgrid(inclination[r0 : r0 + rows], azimuth, indexing="ij")
        local = np.stack([np.sin(inc) * np.cos(az), np.sin(inc) * np.sin(az), np.cos(inc)], -1).reshape(-1, 3)
        directions = rotate(station.rotation, local)
        t, _ = raycaster.intersect(station.position, directions)
        hit = np.isfinite(t)
        points.append(station.position + t[hit, None] * directions[hit])
    return np.concatenate(points)


def covisible(
    raycaster: MeshRaycaster,
    points: np.ndarray,
    camera: PinholeCamera,
    poses: list[Pose],
    min_views: int = MIN_VIEWS,
    tolerance: float = OCCLUSION_TOLERANCE,
) -> np.ndarray:
    """Mask of the points seen by at least `min_views` images (inside the image, not occluded)."""
    counts = np.zeros(len(points), np.int64)
    for pose in poses:
        todo = np.flatnonzero(counts < min_views)
        xy, z = camera.project(pose.to_camera(points[todo]))
        todo = todo[(z > 0) & camera.contains(xy)]
        seen = raycaster.visible(pose.center, points[todo], abs_tol=tolerance)
        counts[todo[seen]] += 1
    return counts >= min_views
