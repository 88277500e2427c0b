"""The evaluator's inputs: reconstruction points (global frame) and laser scans (scanner frames + transforms)."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from .errors import EvalError
from .geometry import split_transform, transform_points
from .mlp import read_mlp
from .ply import read_ply


@dataclass
class Scan:
    """One laser scan: `points` (N, 3) in the scanner's own frame, scanner at the origin, and the 4x4
    `global_T_scan` that maps them to the global frame. Accuracy needs the scanner frame for its rays."""

    points: np.ndarray
    global_T_scan: np.ndarray
    name: str = "scan"

    def __post_init__(self) -> None:
        self.points = as_points(self.points, self.name)
        matrix = np.asarray(self.global_T_scan, np.float32)
        if matrix.shape != (4, 4) or not np.array_equal(matrix[3], np.float32([0, 0, 0, 1])):
            raise EvalError(f"{self.name}: global_T_scan must be a 4x4 matrix with last row 0 0 0 1")
        self.global_T_scan = matrix

    def global_points(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Points [start:stop] in the global frame, transformed in float32 like `pcl::transformPointCloud`."""
        rotation, translation = split_transform(self.global_T_scan)
        return transform_points(self.points[start:stop], rotation, translation)


def as_points(points: np.ndarray, source: str) -> np.ndarray:
    """Validate an (N, 3) array of finite coordinates and return it as C-contiguous float32."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise EvalError(f"{source}: expected an (N, 3) array of points, got shape {points.shape}")
    bad = np.count_nonzero(~np.isfinite(points).all(axis=1))
    if bad:
        raise EvalError(f"{source}: {bad} points have non-finite coordinates")
    return points


def load_reconstruction(path: str | os.PathLike) -> np.ndarray:
    """The reconstruction's vertex positions (global frame) as (N, 3) float32; colours are ignored."""
    return as_points(read_ply(path).xyz, str(path))


def load_scans(mlp_path: str | os.PathLike) -> list[Scan]:
    """The scans of a MeshLab project, each in its scanner frame with its `MLMatrix44` as `global_T_scan`."""
    return [
        Scan(read_ply(entry.path).xyz, entry.global_T_mesh, str(entry.path)) for entry in read_mlp(mlp_path)
    ]


def global_chunks(scans: Sequence[Scan], chunk_size: int) -> Iterator[tuple[int, np.ndarray]]:
    """All scan points in the global frame, scan after scan, `chunk_size` at a time, each chunk with the
    index of its first point in that concatenated order."""
    offset = 0
    for scan in scans:
        for start in range(0, len(scan.points), chunk_size):
            points = scan.global_points(start, start + chunk_size)
            yield offset, points
            offset += len(points)


def num_chunks(scans: Sequence[Scan], chunk_size: int) -> int:
    """How many chunks `global_chunks` yields (for progress bars)."""
    return sum(-(-len(scan.points) // chunk_size) for scan in scans)
