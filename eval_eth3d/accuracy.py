"""Accuracy: ray-based free-space reasoning against each laser scan, then voxel averaging.

A scan point s is a laser ray from the scanner (the scan frame's origin) to s. A reconstruction point p
is compared only with scan points whose ray passes within the beam radius of p
(`beam = beam_start + |p| tan(divergence)`, the beam cylinder). p is accurate for tolerance t if such a
scan point is within t of p; otherwise it is inaccurate if it lies in front of such a scan point along the
ray (in space the laser saw to be empty); otherwise it is unobserved and does not count.

The official program finds the rays with a spherical grid that over-covers the cone of half-angle
asin(beam/|p|); a KD-tree over the rays' unit directions with the matching chord radius finds a superset
of the same rays, and the exact float32 tests below decide, so the outcome is the same.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from .geometry import inverse_rigid, row_dot, squared_norm, transform_points
from .inputs import Scan
from .interrupts import sigint_deferred
from .voxels import GRID_SHIFTS, CellKeys, cell_histograms


class PointLabel(IntEnum):
    """Accuracy class of a reconstruction point for one tolerance (the colours of the accuracy cloud)."""

    UNOBSERVED = 0
    ACCURATE = 1
    INACCURATE = 2


@dataclass(frozen=True)
class AccuracyResult:
    """Per tolerance: `accuracy` (float32), point counts and the number of valid cells (both grids).

    Per reconstruction point: `first_tolerance`, the index of the smallest tolerance it is accurate for
    (len(tolerances) if none), and `in_front`, whether it lies in observed free space before a scan point."""

    accuracy: np.ndarray
    num_accurate: np.ndarray
    num_inaccurate: np.ndarray
    num_valid_cells: np.ndarray
    first_tolerance: np.ndarray
    in_front: np.ndarray

    def labels(self) -> np.ndarray:
        """(N, num_tolerances) uint8 `PointLabel` of every reconstruction point for every tolerance."""
        num_tol = len(self.accuracy)
        accurate = np.arange(num_tol)[None, :] >= self.first_tolerance[:, None]
        inaccurate = ~accurate & self.in_front[:, None]
        return np.where(
            accurate, PointLabel.ACCURATE, np.where(inaccurate, PointLabel.INACCURATE, PointLabel.UNOBSERVED)
        ).astype(np.uint8)


class _Rays:
    """The laser rays of one scan: points, ranges |s| and unit directions (float32), plus a direction KD-tree.

    Points at the scanner origin have no direction; they can never pass the beam test and are dropped."""

    def __init__(self, scan: Scan) -> None:
        ranges = np.sqrt(squared_norm(scan.points))
        keep = ranges > 0
        self.points = scan.points if keep.all() else scan.points[keep]
        self.ranges = ranges[keep]
        self.directions = self.points / self.ranges[:, None]
        self.tree = cKDTree(self.directions, balanced_tree=False, compact_nodes=False)


def compute_accuracy(
    reconstruction: np.ndarray,
    scans: Sequence[Scan],
    tolerances: np.ndarray,
    voxel_size_inv: np.float32,
    beam_start: np.float32,
    tan_divergence: np.float32,
    *,
    chunk_size: int = 1 << 16,
    workers: int = -1,
    quiet: bool = True,
) -> AccuracyResult:
    """Accuracy of (N, 3) float32 global `reconstruction` points for sorted float32 `tolerances`."""
    num_tol = len(tolerances)
    squared_tolerances = tolerances * tolerances
    first = np.full(len(reconstruction), num_tol, np.uint8)
    in_front = np.zeros(len(reconstruction), bool)
    for scan in tqdm(scans, disable=quiet, desc="accuracy", unit="scan"):
        active = np.flatnonzero(first > 0)  # a point accurate for the smallest tolerance is done
        if not len(active) or not len(scan.points):
            continue
        rays = _Rays(scan)
        rotation, translation = inverse_rigid(scan.global_T_scan)
        for start in range(0, len(active), chunk_size):
            chunk = active[start : start + chunk_size]
            points = transform_points(reconstruction[chunk], rotation, translation)
            chunk_first, chunk_in_front = _test_rays(
                rays, points, squared_tolerances, beam_start, tan_divergence, workers
            )
            first[chunk] = np.minimum(first[chunk], chunk_first)
            in_front[chunk] |= chunk_in_front
    accuracy, num_valid_cells = _voxel_average(reconstruction, first, in_front, num_tol, voxel_size_inv)
    tolerance_index = np.arange(num_tol)[None, :]
    accurate = tolerance_index >= first[:, None]
    return AccuracyResult(
        accuracy=accuracy,
        num_accurate=accurate.sum(axis=0),
        num_inaccurate=(~accurate & in_front[:, None]).sum(axis=0),
        num_valid_cells=num_valid_cells,
        first_tolerance=first,
        in_front=in_front,
    )


def _test_rays(
    rays: _Rays,
    points: np.ndarray,
    squared_tolerances: np.ndarray,
    beam_start: np.float32,
    tan_divergence: np.float32,
    workers: int,
) -> tuple[np.ndarray, np.ndarray]:
    """For (M, 3) float32 points in the scanner frame: the first tolerance index met by a scan point whose
    beam contains the point, and whether the point lies in front of such a scan point."""
    num_tol = len(squared_tolerances)
    ranges = np.sqrt(squared_norm(points))
    beam = beam_start + ranges * tan_divergence
    squared_beam = beam * beam

    # Candidate rays: directions within the cone of half-angle asin(min(1, beam/r)) around the point's
    # direction, widened a little so float32 rounding at the cone's edge cannot lose a ray.
    ranges64 = ranges.astype(np.float64)
    ratio = np.divide(beam.astype(np.float64), ranges64, out=np.full(len(points), np.inf), where=ranges64 > 0)
    half_angle = np.arcsin(np.minimum(ratio, 1.0)) * (1 + 1e-5) + 1e-6
    directions = np.divide(
        points, ranges64[:, None], out=np.tile([1.0, 0.0, 0.0], (len(points), 1)), where=ranges64[:, None] > 0
    )
    with sigint_deferred():
        neighbours = rays.tree.query_ball_point(
            directions, 2 * np.sin(half_angle / 2), return_sorted=False, workers=workers
        )
    counts = np.fromiter(map(len, neighbours), np.intp, len(neighbours))
    query = np.repeat(np.arange(len(points)), counts)
    ray = np.fromiter(itertools.chain.from_iterable(neighbours), np.intp, int(counts.sum()))

    # The official per-candidate tests, in float32.
    p, direction = points[query], rays.directions[ray]
    along = row_dot(direction, p)
    perpendicular = squared_norm(p - along[:, None] * direction)
    hit = (along >= 0) & (perpendicular <= squared_beam[query])
    query, ray, along, p = query[hit], ray[hit], along[hit], p[hit]
    squared = squared_norm(rays.points[ray] - p)
    first = np.full(len(points), num_tol, np.uint8)
    np.minimum.at(first, query, np.searchsorted(squared_tolerances, squared, side="left").astype(np.uint8))
    in_front = np.zeros(len(points), bool)
    in_front[query[along < rays.ranges[ray]]] = True
    return first, in_front


def _voxel_average(
    reconstruction: np.ndarray,
    first: np.ndarray,
    in_front: np.ndarray,
    num_tol: int,
    voxel_size_inv: np.float32,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean over cells of both grids with any accurate or inaccurate point of accurate/(accurate+inaccurate)."""
    if not len(reconstruction):
        return np.zeros(num_tol, np.float32), np.zeros(num_tol, np.int64)
    num_bins = 2 * (num_tol + 1)
    bins = first.astype(np.int64) * 2 + in_front
    total_ratio = np.zeros(num_tol, np.float64)
    num_valid = np.zeros(num_tol, np.int64)
    for shift in GRID_SHIFTS:
        grid = CellKeys(
            reconstruction.min(axis=0), reconstruction.max(axis=0), voxel_size_inv, shift, num_bins
        )
        counts = cell_histograms(grid(reconstruction, bins), num_bins)
        by_first = counts.reshape(len(counts), num_tol + 1, 2)  # [cell, first tolerance, in front]
        accurate = np.cumsum(by_first.sum(axis=2), axis=1)[:, :num_tol]
        flagged = by_first[:, :, 1]
        inaccurate = (flagged.sum(axis=1)[:, None] - np.cumsum(flagged, axis=1))[:, :num_tol]
        observed = accurate + inaccurate
        valid = observed > 0
        ratios = accurate.astype(np.float32) / np.maximum(observed, 1).astype(np.float32)
        total_ratio += np.where(valid, ratios, 0).sum(axis=0, dtype=np.float64)
        num_valid += valid.sum(axis=0)
    accuracy = np.divide(total_ratio, num_valid, out=np.zeros(num_tol), where=num_valid > 0)
    return accuracy.astype(np.float32), num_valid
