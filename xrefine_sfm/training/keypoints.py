"""Where training keypoints come from and how they are disturbed.

Positions are in COLMAP's convention (pixel (i, j) covers [i, i+1) x [j, j+1)). Three sources:
random positions (every pixel is a candidate, as in the paper's "general" recipe), detections (blob and
corner locations that real detectors return: SIFT by default, or XFeat, whose keypoints sit on the pixel
grid and whose matches carry larger errors), and detections quantised to pixel centres (what SuperPoint or
XFeat return). Perturbation is the paper's zero-mean Gaussian of 1.5 px per coordinate.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

from ..sfm.features import Detector, detector_spec, l2_normalised
from ..sfm.matching import match_mutual_nn

NOISE_SIGMA = 1.5  # px, per coordinate (the paper's choice)
NOISE_LIMIT = 5.0  # px: values this large are redrawn (the patch radius)


def random_positions(rng: np.random.Generator, width: int, height: int, count: int) -> np.ndarray:
    """Uniform sub-pixel positions inside the image."""
    return rng.uniform((0.0, 0.0), (width, height), size=(count, 2))


@lru_cache(maxsize=2)
def _detector(name: str) -> Detector:
    return detector_spec(name).create()


def detect(gray: np.ndarray, detector: str = "sift") -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (N, 2) in COLMAP convention and L2-normalised descriptors (N, D) of the ETH3D pipeline's
    ``detector`` (``features.DETECTORS``).

    SIFT is pycolmap's with the pipeline's settings (OpenCV's SIFT reports positions biased by about +0.25 px
    per axis from its image doubling, which would bias the references).
    """
    keypoints, descriptors = _detector(detector)(np.ascontiguousarray(gray))
    return keypoints[:, :2].astype(np.float64), l2_normalised(descriptors)


def descriptor_matches(
    descriptors1: np.ndarray, descriptors2: np.ndarray, detector: str = "sift"
) -> np.ndarray:
    """[M, 2] indices of mutual nearest-neighbour descriptor matches, filtered as the pipeline filters
    ``detector``'s (ratio test for SIFT, minimum similarity for XFeat)."""
    spec = detector_spec(detector)
    return match_mutual_nn(descriptors1, descriptors2, spec.ratio, spec.min_similarity)[0].astype(np.int64)


def quantise(xy: np.ndarray) -> np.ndarray:
    """Snap to pixel centres, as detectors that work on the pixel grid report keypoints."""
    return np.floor(xy) + 0.5


def gaussian_noise(
    rng: np.random.Generator, shape: tuple[int, ...], sigma: float = NOISE_SIGMA, limit: float = NOISE_LIMIT
) -> np.ndarray:
    """N(0, sigma) with every value of magnitude >= limit redrawn (both signs, unlike the official quirk)."""
    noise = rng.normal(0.0, sigma, size=shape)
    bad = np.abs(noise) >= limit
    while bad.any():
        noise[bad] = rng.normal(0.0, sigma, size=int(bad.sum()))
        bad = np.abs(noise) >= limit
    return noise


def nearest_detections(projected: np.ndarray, detections: np.ndarray, radius: float) -> np.ndarray:
    """Index of the detection nearest to each projected point within ``radius`` (mutual), else -1.

    This stands in for an inlier match: the detector fired near the true correspondence, and the
    detection's own error is what refinement has to undo.
    """
    index = np.full(len(projected), -1, np.int64)
    finite = np.flatnonzero(np.isfinite(projected).all(axis=1))
    if len(finite) == 0 or len(detections) == 0:
        return index
    dist, nearest = cKDTree(detections).query(projected[finite], distance_upper_bound=radius)
    hit = np.isfinite(dist)
    # Mutual: among the projected points that chose a detection, keep only the one closest to it.
    _, back = cKDTree(projected[finite]).query(detections)
    mutual = hit & (back[np.minimum(nearest, len(detections) - 1)] == np.arange(len(finite)))
    index[finite[mutual]] = nearest[mutual]
    return index
