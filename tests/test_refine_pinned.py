"""A pin for refactors: ``refine`` with the shipped default network turns the grid scene (tests/conftest.py)
into the very same float32 keypoints, bit for bit: with the default options, and with the network's move
unchecked (``--no-symmetric --min-similarity -1 --max-scale-change 0``: with the v8 weights it gave the
hash pinned before the checks existed, so the checks changed nothing else; both re-pinned for v9).

Pinned with one CPU thread, fp32 and the whole scene in one forward pass. Two threads or small batches change
the last bit of some keypoints (measured: at most 1.5e-5 px with ``--threads 2``, 3e-5 px with
``--batch-size 7``): float rounding, not a change of behaviour, but a different hash. Three runs with one
thread gave the same hash. Another CPU family (other SIMD kernels) or torch version may round differently
too; the coordinate sums below, which hold to 0.01 px, tell such rounding from a real change before
anyone re-pins.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

# What the refinement reads: if one of these fails, the scene or the weights changed, not the refinement.
SCENE_KEYPOINTS_SHA256 = "43df5126aef48a716c782ac343bdc72ca557f1ba856bc5fc2f6936a84f242433"
SCENE_PIXELS_SHA256 = "959f33e739be96be5b857ac6d3575ae9d5f8b9445116123dc39e5f3cbdb4dc70"
WEIGHTS_SHA256 = "dcc152be2775ca79c169a67d81583d73efdc38a7770de153f1d2c43f703930b6"  # xrefine_small_second.pt
# What it writes: flags -> (sha256, coordinate sums).
PINNED = {
    "default": (
        (),
        "7c06919cf7204e55afbec417b078d7e9a19d41742d36a264de46f4127338da13",
        (185023.9382, 140882.7849),
    ),
    "unchecked": (
        ("--no-symmetric", "--min-similarity", "-1", "--max-scale-change", "0"),
        "71bdf04b611b5865d04b34fe2b87a7f7a95f913dc5ddc1d6f4c426658b7be87e",
        (185019.3939, 140873.6159),
    ),
}


def keypoints_sha256(keypoints: dict[int, np.ndarray]) -> str:
    """sha256 of every image's keypoint array (all columns), in image-id order, as float32 C-order bytes."""
    digest = hashlib.sha256()
    for image_id in sorted(keypoints):
        digest.update(np.ascontiguousarray(keypoints[image_id], np.float32).tobytes())
    return digest.hexdigest()


def pixels_sha256(scene) -> str:
    """sha256 of the decoded images, in image-id order (PNG bytes could differ for the same pixels)."""
    digest = hashlib.sha256()
    for image_id in sorted(scene.names):
        digest.update(
            cv2.imread(str(scene.image_dir / scene.names[image_id]), cv2.IMREAD_UNCHANGED).tobytes()
        )
    return digest.hexdigest()


@pytest.mark.parametrize("name", PINNED)
def test_refined_keypoints_match_the_pinned_hash(grid_scene, default_weights: Path, read_db, tmp_path, name):
    flags, pinned_sha256, pinned_sums = PINNED[name]
    assert keypoints_sha256(read_db(grid_scene.database).keypoints) == SCENE_KEYPOINTS_SHA256, "scene changed"
    assert pixels_sha256(grid_scene) == SCENE_PIXELS_SHA256, "scene images changed"
    assert hashlib.sha256(default_weights.read_bytes()).hexdigest() == WEIGHTS_SHA256, (
        "shipped weights changed"
    )
    out = tmp_path / "refined.db"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "xrefine_sfm",
            "refine",
            "--database",
            str(grid_scene.database),
            "--image-path",
            str(grid_scene.image_dir),
            "--output",
            str(out),
            "--threads",
            "1",
            "--precision",
            "fp32",
            "--batch-size",
            "4096",
            "--quiet",
            *flags,
        ],
        check=True,
        capture_output=True,
    )
    refined = read_db(out).keypoints
    sums = np.concatenate([refined[i] for i in sorted(refined)]).astype(np.float64).sum(axis=0)
    np.testing.assert_allclose(sums, pinned_sums, rtol=0, atol=0.01)  # fails on behaviour, not rounding
    assert keypoints_sha256(refined) == pinned_sha256
