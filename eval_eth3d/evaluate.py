"""The ETH3D multi-view evaluation: accuracy, completeness and F1 of a point cloud against laser scans."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .accuracy import compute_accuracy
from .completeness import compute_completeness
from .errors import EvalError
from .inputs import Scan, as_points
from .voxels import voxel_size_inverse

DEFAULT_TOLERANCES = (0.01, 0.02, 0.05)  # pixsfm's ETH3D triangulation protocol
DEFAULT_VOXEL_SIZE = 0.01
DEFAULT_BEAM_START_RADIUS_METERS = 0.5 * 0.00225
DEFAULT_BEAM_DIVERGENCE_HALFANGLE_DEG = 0.011


@dataclass(frozen=True)
class EvaluationResult:
    """Scores per tolerance (sorted ascending), as fractions in [0, 1], plus the counts behind them.

    `accuracy_labels` (N, T) uint8 `PointLabel` per reconstruction point and `completeness_labels` (M, T)
    bool per ground-truth point (scans in order) are filled only when asked for."""

    tolerances: tuple[float, ...]
    completenesses: tuple[float, ...]
    accuracies: tuple[float, ...]
    f1_scores: tuple[float, ...]
    num_reconstruction_points: int
    num_ground_truth_points: int
    num_accurate: tuple[int, ...]
    num_inaccurate: tuple[int, ...]
    num_unobserved: tuple[int, ...]
    num_complete: tuple[int, ...]
    num_accuracy_cells: tuple[int, ...]
    num_completeness_cells: int
    accuracy_labels: np.ndarray | None = field(default=None, repr=False, compare=False)
    completeness_labels: np.ndarray | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """Everything but the per-point labels, JSON-ready."""
        return {
            name: getattr(self, name)
            for name in self.__dataclass_fields__
            if name not in ("accuracy_labels", "completeness_labels")
        }


def evaluate(
    reconstruction_points: np.ndarray,
    scans: Sequence[Scan],
    tolerances: Sequence[float] = DEFAULT_TOLERANCES,
    voxel_size: float = DEFAULT_VOXEL_SIZE,
    beam_start_radius_meters: float = DEFAULT_BEAM_START_RADIUS_METERS,
    beam_divergence_halfangle_deg: float = DEFAULT_BEAM_DIVERGENCE_HALFANGLE_DEG,
    *,
    return_labels: bool = False,
    workers: int = -1,
    quiet: bool = True,
) -> EvaluationResult:
    """Score (N, 3) global-frame `reconstruction_points` against `scans` exactly as ETH3D's official program."""
    tolerances = sorted(float(t) for t in tolerances)
    if not tolerances or not all(math.isfinite(t) and t > 0 for t in tolerances) or len(tolerances) > 250:
        raise EvalError(f"tolerances: need 1 to 250 positive numbers, got {tolerances}")
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise EvalError(f"voxel_size: must be a positive number, got {voxel_size}")
    if not (math.isfinite(beam_start_radius_meters) and beam_start_radius_meters >= 0):
        raise EvalError(f"beam_start_radius_meters: must be >= 0, got {beam_start_radius_meters}")
    if not (math.isfinite(beam_divergence_halfangle_deg) and 0 <= beam_divergence_halfangle_deg < 90):
        raise EvalError(
            f"beam_divergence_halfangle_deg: must be in [0, 90), got {beam_divergence_halfangle_deg}"
        )
    reconstruction = as_points(reconstruction_points, "reconstruction points")
    tolerances32 = np.array(tolerances, np.float32)
    voxel_size_inv = voxel_size_inverse(voxel_size)

    completeness = compute_completeness(
        reconstruction,
        scans,
        tolerances32,
        voxel_size_inv,
        keep_labels=return_labels,
        workers=workers,
        quiet=quiet,
    )
    accuracy = compute_accuracy(
        reconstruction,
        scans,
        tolerances32,
        voxel_size_inv,
        np.float32(beam_start_radius_meters),
        np.float32(math.tan(math.pi / 180.0 * beam_divergence_halfangle_deg)),
        workers=workers,
        quiet=quiet,
    )
    num_points = len(reconstruction)
    completeness_labels = None
    if return_labels:
        completeness_labels = np.arange(len(tolerances))[None, :] >= completeness.first_tolerance[:, None]
    return EvaluationResult(
        tolerances=tuple(tolerances),
        completenesses=_floats(completeness.completeness),
        accuracies=_floats(accuracy.accuracy),
        f1_scores=_floats(f1_scores(accuracy.accuracy, completeness.completeness)),
        num_reconstruction_points=num_points,
        num_ground_truth_points=completeness.num_points,
        num_accurate=_ints(accuracy.num_accurate),
        num_inaccurate=_ints(accuracy.num_inaccurate),
        num_unobserved=_ints(num_points - accuracy.num_accurate - accuracy.num_inaccurate),
        num_complete=_ints(completeness.num_complete),
        num_accuracy_cells=_ints(accuracy.num_valid_cells),
        num_completeness_cells=completeness.num_cells,
        accuracy_labels=accuracy.labels() if return_labels else None,
        completeness_labels=completeness_labels,
    )


def f1_scores(accuracies: np.ndarray, completenesses: np.ndarray) -> np.ndarray:
    """float32 `2PR / (P + R)` per tolerance (P accuracy, R completeness), 0 where both are <= 0."""
    precision, recall = np.float32(accuracies), np.float32(completenesses)
    both_zero = (precision <= 0) & (recall <= 0)
    denominator = np.where(both_zero, np.float32(1), precision + recall)
    return np.where(both_zero, np.float32(0), np.float32(2) * precision * recall / denominator).astype(
        np.float32
    )


def _floats(values: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


def _ints(values: np.ndarray) -> tuple[int, ...]:
    return tuple(int(v) for v in values)
