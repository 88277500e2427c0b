"""Completeness: the voxel-averaged fraction of ground-truth scan points with a reconstruction point nearby.

Every scan point is moved to the global frame and looked up in a KD-tree of the reconstruction; it is
complete for tolerance t if its nearest reconstruction point is within t. Per cell of both voxel grids
the complete fraction is taken, and completeness is the mean over all occupied cells of both grids.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from .geometry import squared_norm
from .inputs import Scan, global_chunks, num_chunks
from .interrupts import sigint_deferred
from .voxels import GRID_SHIFTS, CellKeys, cell_histograms


@dataclass(frozen=True)
class CompletenessResult:
    """Per tolerance: `completeness` (float32) and `num_complete` GT points; plus the GT point and cell counts.

    `first_tolerance` (if kept) gives per GT point, in scan order, the index of the smallest tolerance it is
    complete for (len(tolerances) if none)."""

    completeness: np.ndarray
    num_complete: np.ndarray
    num_points: int
    num_cells: int
    first_tolerance: np.ndarray | None


def compute_completeness(
    reconstruction: np.ndarray,
    scans: Sequence[Scan],
    tolerances: np.ndarray,
    voxel_size_inv: np.float32,
    *,
    chunk_size: int = 1 << 20,
    keep_labels: bool = False,
    workers: int = -1,
    quiet: bool = True,
) -> CompletenessResult:
    """Completeness of (N, 3) float32 global `reconstruction` points for sorted float32 `tolerances`."""
    num_tol = len(tolerances)
    num_points = sum(len(scan.points) for scan in scans)
    if not num_points:
        zeros = np.zeros(num_tol, np.float32)
        return CompletenessResult(zeros, np.zeros(num_tol, np.int64), 0, 0, np.zeros(0, np.uint8))
    squared_tolerances = tolerances * tolerances
    tree = cKDTree(reconstruction)
    # The tree searches in float64; a slightly wider radius keeps every candidate the float32 test accepts.
    search_radius = float(tolerances[-1]) * (1 + 1e-5) + 1e-9
    first = np.empty(num_points, np.uint8)  # per GT point: smallest tolerance index it is complete for
    lower = np.full(3, np.inf, np.float32)
    upper = np.full(3, -np.inf, np.float32)
    for offset, points in tqdm(
        global_chunks(scans, chunk_size),
        total=num_chunks(scans, chunk_size),
        disable=quiet,
        desc="completeness",
        unit="chunk",
    ):
        with sigint_deferred():
            _, index = tree.query(points, k=1, distance_upper_bound=search_radius, workers=workers)
        found = index < len(reconstruction)
        squared = np.full(len(points), np.inf, np.float32)
        squared[found] = squared_norm(points[found] - reconstruction[index[found]])
        first[offset : offset + len(points)] = np.searchsorted(squared_tolerances, squared, side="left")
        lower, upper = np.minimum(lower, points.min(axis=0)), np.maximum(upper, points.max(axis=0))

    total_ratio = np.zeros(num_tol, np.float64)
    num_cells = 0
    for shift in GRID_SHIFTS:
        grid = CellKeys(lower, upper, voxel_size_inv, shift, num_bins=num_tol + 1)
        keys = np.empty(num_points, np.int64)
        for offset, points in global_chunks(scans, chunk_size):
            keys[offset : offset + len(points)] = grid(points, first[offset : offset + len(points)])
        counts = cell_histograms(keys, num_tol + 1)
        del keys
        np.cumsum(counts, axis=1, out=counts)  # column t: points complete for tolerance t; last: all points
        totals = counts[:, num_tol].astype(np.float32)
        for t in range(num_tol):
            total_ratio[t] += (counts[:, t].astype(np.float32) / totals).sum(dtype=np.float64)
        num_cells += len(counts)
        del counts, totals
    return CompletenessResult(
        completeness=(total_ratio / num_cells).astype(np.float32),
        num_complete=np.cumsum(np.bincount(first, minlength=num_tol + 1))[:num_tol],
        num_points=num_points,
        num_cells=num_cells,
        first_tolerance=first if keep_labels else None,
    )
