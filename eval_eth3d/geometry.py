"""float32 vector arithmetic in the official evaluator's operation order.

The official program works on `float` points and `Matrix4f` transforms; results are reproduced digit for
digit only if every product and sum is rounded to float32 in the same order. NumPy float32 ufuncs round
each operation separately (no fused multiply-add), so writing the sums out left to right does exactly that.
"""

from __future__ import annotations

import numpy as np


def squared_norm(v: np.ndarray) -> np.ndarray:
    """(N, 3) float32 -> (N,) float32 `(x*x + y*y) + z*z`."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return x * x + y * y + z * z


def row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of two (N, 3) float32 arrays, summed left to right."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def transform_points(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """`rotation @ p + translation` for (N, 3) float32 points, each row `((r0*x + r1*y) + r2*z) + t`."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    out = np.empty(points.shape, np.float32)
    for i in range(3):
        r = rotation[i]
        out[:, i] = r[0] * x + r[1] * y + r[2] * z + translation[i]
    return out


def split_transform(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 4x4 float32 rigid transform as (3x3 rotation, 3-vector translation)."""
    return matrix[:3, :3], matrix[:3, 3]


def inverse_rigid(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R^T, -R^T t) of a 4x4 float32 `[R | t]`: maps global points into the scanner frame."""
    rotation, translation = split_transform(matrix)
    rotation_t = np.ascontiguousarray(rotation.T)
    zero = np.zeros(3, np.float32)
    return rotation_t, -transform_points(translation[None, :], rotation_t, zero)[0]
