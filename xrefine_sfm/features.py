"""Keypoint detection for the ETH3D protocol: detect at a working resolution, report at full resolution.

As the PixSfM/hloc ETH3D protocol: images are read in grayscale, resized with cv2.INTER_AREA so the long edge
is at most ``max_edge`` (1600), features detected there, and keypoints mapped back to full resolution. All
keypoints here are in COLMAP's convention (top-left pixel corner at 0), where mapping is a pure scale.

Detectors are pluggable: ``DETECTORS[name](gray_uint8) -> (keypoints [N, >=2] float32, descriptors [N, D])``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from . import XRefineError

Detector = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def sift_detector() -> Detector:
    """pycolmap's SIFT with hloc's 'dog' settings (first octave 0, COLMAP thresholds, RootSIFT, unlimited)."""
    options = pycolmap.FeatureExtractionOptions()
    options.sift.first_octave = 0
    options.sift.num_octaves = 4
    options.sift.octave_resolution = 3
    options.sift.peak_threshold = 0.02 / 3
    options.sift.edge_threshold = 10.0
    options.sift.max_num_features = 1_000_000
    options.num_threads = 1
    sift = pycolmap.Sift(options)

    def detect(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        keypoints, descriptors = sift.extract(np.ascontiguousarray(gray))
        return keypoints.astype(np.float32), descriptors.astype(np.float32)

    return detect


DETECTORS: dict[str, Callable[[], Detector]] = {"sift": sift_detector}


@dataclass
class Features:
    keypoints: np.ndarray  # [N, 2 or 4] float32, full resolution, COLMAP convention (x, y[, scale, angle])
    descriptors: np.ndarray  # [N, D] float32, L2-normalised


def read_gray(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise XRefineError(f"{path}: cannot read the image (missing, truncated or not an image)")
    return image


def resize_to_max_edge(image: np.ndarray, max_edge: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Downscale with INTER_AREA so that max(H, W) <= max_edge; returns the image and (sx, sy) work/full."""
    height, width = image.shape[:2]
    scale = max_edge / max(height, width) if max_edge else 1.0
    if scale >= 1.0:
        return image, (1.0, 1.0)
    new_w, new_h = int(round(width * scale)), int(round(height * scale))
    resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
    return resized, (new_w / width, new_h / height)


def detect_image(path: Path, detector: Detector, max_edge: int) -> Features:
    gray, (sx, sy) = resize_to_max_edge(read_gray(path), max_edge)
    keypoints, descriptors = detector(gray)
    keypoints = keypoints.copy()
    keypoints[:, 0] /= sx
    keypoints[:, 1] /= sy
    if keypoints.shape[1] >= 3:  # scale columns follow the image
        keypoints[:, 2] /= (sx + sy) / 2
    norms = np.linalg.norm(descriptors, axis=1, keepdims=True)
    return Features(keypoints, descriptors / np.maximum(norms, 1e-12))


def extract_features(image_dir: Path, names: list[str], detector: str = "sift", max_edge: int = 1600,
                     quiet: bool = False) -> dict[str, Features]:
    if detector not in DETECTORS:
        raise XRefineError(f"unknown detector {detector!r}; available: {', '.join(DETECTORS)}")
    detect = DETECTORS[detector]()
    return {name: detect_image(Path(image_dir) / name, detect, max_edge)
            for name in tqdm(names, desc=f"{detector} features", disable=quiet)}
