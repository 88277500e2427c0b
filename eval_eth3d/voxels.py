"""The two voxel grids (shifts 0 and 0.5 cell) that normalise point density in both metrics.

Each metric gives every point a small integer bin (e.g. "first tolerance it meets") and averages per-cell
counts of those bins. A point's cell and bin are packed into one int64 key (cells numbered inside the
bounding box of all points), so one in-place sort of 8 bytes per point yields every cell's histogram.
"""

from __future__ import annotations

import numpy as np

from .errors import EvalError

GRID_SHIFTS = (np.float32(0.0), np.float32(0.5))


def voxel_size_inverse(voxel_size: float) -> np.float32:
    """`float(1.0 / voxel_size)`: the inverse is taken in double and then rounded, as the official program does."""
    return np.float32(1.0 / voxel_size)


def cell_indices(points: np.ndarray, voxel_size_inv: np.float32, shift: np.float32) -> np.ndarray:
    """(N, 3) int64 cells `floor(p * voxel_size_inv + shift)` in float32 (a true floor for negatives too)."""
    return np.floor(points * voxel_size_inv + shift).astype(np.int64)


class CellKeys:
    """Packs (cell of one grid, bin) of points into int64 keys, for points inside a known bounding box.

    `lower`/`upper` are the float32 min/max corners of all points that will be keyed; floor and float
    rounding are monotonic, so their cells bound every point's cell."""

    def __init__(
        self,
        lower: np.ndarray,
        upper: np.ndarray,
        voxel_size_inv: np.float32,
        shift: np.float32,
        num_bins: int,
    ) -> None:
        self.voxel_size_inv, self.shift, self.num_bins = voxel_size_inv, shift, num_bins
        self.lower_cell = cell_indices(lower[None, :], voxel_size_inv, shift)[0]
        self.dims = cell_indices(upper[None, :], voxel_size_inv, shift)[0] - self.lower_cell + 1
        if int(self.dims[0]) * int(self.dims[1]) * int(self.dims[2]) * num_bins >= 1 << 63:
            raise EvalError(
                f"voxel grid: {self.dims.tolist()} cells do not fit an int64 key; use a larger voxel_size"
            )

    def __call__(self, points: np.ndarray, bins: np.ndarray) -> np.ndarray:
        """(N,) int64 keys of (N, 3) float32 points with their (N,) bins in [0, num_bins)."""
        cells = cell_indices(points, self.voxel_size_inv, self.shift) - self.lower_cell
        cell_key = (cells[:, 0] * self.dims[1] + cells[:, 1]) * self.dims[2] + cells[:, 2]
        return cell_key * self.num_bins + bins


def cell_histograms(keys: np.ndarray, num_bins: int) -> np.ndarray:
    """(num_occupied_cells, num_bins) int32 point counts from `CellKeys` keys; sorts `keys` in place.

    Runs of equal keys in the sorted array are the (cell, bin) pairs; temporaries are freed as soon as
    possible because at 1 cm most scan points sit in a cell of their own (runs ~ points)."""
    keys.sort()
    if not len(keys):
        return np.zeros((0, num_bins), np.int32)
    change = np.empty(len(keys), bool)
    change[0] = True
    np.not_equal(keys[1:], keys[:-1], out=change[1:])
    run_starts = np.flatnonzero(change)
    del change
    run_lengths = np.diff(run_starts, append=len(keys)).astype(np.int32)
    cells, bins = np.divmod(keys[run_starts], num_bins)
    del run_starts
    new_cell = np.empty(len(cells), bool)
    new_cell[0] = True
    np.not_equal(cells[1:], cells[:-1], out=new_cell[1:])
    del cells
    cell_index = np.cumsum(new_cell, dtype=np.int32 if len(new_cell) < 1 << 31 else np.int64) - 1
    del new_cell
    counts = np.zeros((int(cell_index[-1]) + 1, num_bins), np.int32)
    counts[cell_index, bins] = run_lengths  # each (cell, bin) pair is one run of the sorted keys
    return counts
