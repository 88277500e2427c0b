"""Coloured PLY clouds that show where a reconstruction is accurate and where the ground truth is covered.

One file per tolerance, `<prefix>.tolerance_<t>.ply`, like the official program's optional outputs:
the accuracy cloud is the reconstruction (green accurate, red inaccurate, blue unobserved); the
completeness cloud is the ground truth in the global frame (green complete, red incomplete).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .accuracy import PointLabel
from .inputs import Scan
from .ply import write_ply

GREEN, RED, BLUE = (0, 255, 0), (255, 0, 0), (0, 0, 255)
_ACCURACY_COLOURS = np.zeros((len(PointLabel), 3), np.uint8)
_ACCURACY_COLOURS[PointLabel.ACCURATE] = GREEN
_ACCURACY_COLOURS[PointLabel.INACCURATE] = RED
_ACCURACY_COLOURS[PointLabel.UNOBSERVED] = BLUE
_COMPLETENESS_COLOURS = np.array([RED, GREEN], np.uint8)  # indexed by "complete"


def cloud_path(prefix: str | os.PathLike, tolerance: float) -> Path:
    """`<prefix>.tolerance_<t>.ply`, t printed like the program's output lines (float32, %g)."""
    return Path(f"{os.fspath(prefix)}.tolerance_{float(np.float32(tolerance)):g}.ply")


def write_accuracy_clouds(
    prefix: str | os.PathLike, reconstruction: np.ndarray, labels: np.ndarray, tolerances: Sequence[float]
) -> list[Path]:
    """The reconstruction coloured by its (N, T) `PointLabel`s, one file per tolerance."""
    paths = [cloud_path(prefix, t) for t in tolerances]
    for column, path in enumerate(paths):
        write_ply(path, reconstruction, _ACCURACY_COLOURS[labels[:, column]])
    return paths


def write_completeness_clouds(
    prefix: str | os.PathLike, scans: Sequence[Scan], complete: np.ndarray, tolerances: Sequence[float]
) -> list[Path]:
    """The ground truth (global frame, scans in order) coloured by its (M, T) `complete` flags."""
    ground_truth = np.concatenate([np.zeros((0, 3), np.float32)] + [scan.global_points() for scan in scans])
    paths = [cloud_path(prefix, t) for t in tolerances]
    for column, path in enumerate(paths):
        write_ply(path, ground_truth, _COMPLETENESS_COLOURS[complete[:, column].astype(np.intp)])
    return paths
