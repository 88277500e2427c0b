"""Pinhole cameras and world-to-camera poses in COLMAP's conventions.

Camera frame: x right, y down, z forward. Pixel coordinates: (0, 0) is the top-left corner of the
top-left pixel, whose centre is (0.5, 0.5). Poses are stored as the unit quaternion (qw >= 0) and
translation that images.txt holds, and the rotation is derived from that quaternion, so what is
written is exactly what was rendered.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """COLMAP PINHOLE camera: params (fx, fy, cx, cy)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def params(self) -> list[float]:
        return [self.fx, self.fy, self.cx, self.cy]

    def pixel_rays(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Camera-frame ray directions with z = 1 through pixel positions (x, y), float64 (..., 3)."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        x, y = np.broadcast_arrays((x - self.cx) / self.fx, (y - self.cy) / self.fy)
        return np.stack([x, y, np.ones_like(x)], -1)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel positions (N, 2) and z-depths (N,) of camera-frame points."""
        z = points_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.stack(
                [self.fx * points_cam[:, 0] / z + self.cx, self.fy * points_cam[:, 1] / z + self.cy], -1
            )
        return xy, z

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """Whether pixel positions lie inside the image [0, W) x [0, H)."""
        return (xy[:, 0] >= 0) & (xy[:, 0] < self.width) & (xy[:, 1] >= 0) & (xy[:, 1] < self.height)


@dataclass(frozen=True)
class Pose:
    """World-to-camera pose x_cam = R x_world + t, with R from the unit quaternion (w, x, y, z)."""

    qvec: tuple[float, float, float, float]
    tvec: tuple[float, float, float]

    @property
    def R(self) -> np.ndarray:
        return quaternion_to_matrix(np.asarray(self.qvec))

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.tvec, np.float64)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        return rotate(self.R, points_world) + self.t

    @classmethod
    def look_at(cls, center, target, roll: float = 0.0) -> Pose:
        """The pose of a camera at `center` looking at `target` with world z up, rolled by `roll` rad."""
        center = np.asarray(center, np.float64)
        forward = np.asarray(target, np.float64) - center
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        c, s = np.cos(roll), np.sin(roll)
        R = np.stack([c * right + s * down, -s * right + c * down, forward])
        q = matrix_to_quaternion(R)
        return cls(tuple(float(v) for v in q), tuple(float(v) for v in -quaternion_to_matrix(q) @ center))


def rotate(R: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """R @ v for every vector in (..., 3); einsum, because a BLAS (N, 3) x (3, 3) product is ~10x slower
    when other processes load the CPUs (OpenBLAS threads spin)."""
    return np.einsum("ij,...j->...i", R, vectors)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z), normalised first as COLMAP does."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method)."""
    m = np.asarray(R, np.float64)
    trace = np.trace(m)
    candidates = [trace, m[0, 0], m[1, 1], m[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def sample_intrinsics(rng: np.random.Generator, width: int) -> PinholeCamera:
    """DSLR-like undistorted intrinsics: 3:2 aspect, focal 0.82-0.98 x width, principal point near centre."""
    height = int(round(width * 2 / 3))
    f = width * rng.uniform(0.82, 0.98)
    return PinholeCamera(
        width=width,
        height=height,
        fx=float(f * (1 + rng.uniform(-5e-4, 5e-4))),
        fy=float(f * (1 + rng.uniform(-5e-4, 5e-4))),
        cx=float(width / 2 + rng.uniform(-0.01, 0.01) * width),
        cy=float(height / 2 + rng.uniform(-0.01, 0.01) * height),
    )
