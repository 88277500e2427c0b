"""SIFT on the rendered images finds plenty of keypoints, and its matches agree with the exact ground-truth
correspondences to a fraction of a pixel: the images are geometrically what the calibration says.

Conventions checked on the way: pycolmap's SIFT returns COLMAP coordinates. OpenCV puts the top-left pixel's
centre at (0, 0), so +0.5 gives COLMAP coordinates, but only with `enable_precise_upscale=True`: by default
its SIFT upsamples the image so that every keypoint comes out +0.25 px too far right and down.
"""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from xrefine_sfm.synthetic import SceneGroundTruth

pytestmark = pytest.mark.renders  # every test here renders or loads a rendered scene


@pytest.fixture(scope="module", params=["indoor", "outdoor"])
def gt(request) -> SceneGroundTruth:
    fixture = "synthetic_scene_small" if request.param == "indoor" else "synthetic_scene_outdoor"
    return SceneGroundTruth.load(request.getfixturevalue(fixture))


def _gray(gt: SceneGroundTruth, name: str) -> np.ndarray:
    return cv2.imread(str(gt.scene_dir / "images" / name), cv2.IMREAD_GRAYSCALE)


def _opencv_sift(gt: SceneGroundTruth, name: str, precise: bool = True) -> tuple[np.ndarray, np.ndarray]:
    sift = cv2.SIFT_create(enable_precise_upscale=precise)
    keypoints, descriptors = sift.detectAndCompute(_gray(gt, name), None)
    return np.array([k.pt for k in keypoints], np.float64) + 0.5, descriptors


def _pycolmap_sift(gt: SceneGroundTruth, name: str) -> tuple[np.ndarray, np.ndarray]:
    extractor = pycolmap.FeatureExtractor.create(pycolmap.FeatureExtractionOptions(), pycolmap.Device.cpu)
    keypoints, descriptors = extractor.extract_from_uint8_array(_gray(gt, name))
    return np.array([[k.x, k.y] for k in keypoints], np.float64), np.asarray(descriptors.data, np.float32)


def _match_errors(gt: SceneGroundTruth, detect) -> np.ndarray:
    """Signed errors (detected - true) of ratio-test matches between consecutive images, in pixels."""
    features = {name: detect(gt, name) for name in gt.image_names}
    errors = []
    for src, dst in zip(gt.image_names[:-1], gt.image_names[1:]):
        (xy_src, d_src), (xy_dst, d_dst) = features[src], features[dst]
        pairs = cv2.BFMatcher().knnMatch(d_src, d_dst, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
        i = np.array([m.queryIdx for m in good])
        j = np.array([m.trainIdx for m in good])
        true, valid = gt.correspondences(src, xy_src[i], dst)
        errors.append(xy_dst[j][valid] - true[valid])
    errors = np.concatenate(errors)
    return errors[np.linalg.norm(errors, axis=1) < 2.0]  # correct matches; the rest are mismatches


def test_sift_finds_thousands_of_keypoints(gt):
    for name in gt.image_names:
        assert len(_opencv_sift(gt, name)[0]) > 1000  # at 480 x 320 pixels


@pytest.mark.parametrize("detector", [_opencv_sift, _pycolmap_sift], ids=["opencv", "pycolmap"])
def test_sift_matches_agree_with_ground_truth_correspondences(gt, detector):
    errors = _match_errors(gt, detector)
    assert len(errors) > 300
    assert np.median(np.linalg.norm(errors, axis=1)) < 0.3
    assert np.all(np.abs(errors.mean(axis=0)) < 0.02)  # no systematic offset (a half-pixel slip gives ~0.07)


def test_opencv_sift_without_precise_upscale_is_offset_by_a_quarter_pixel(gt):
    from scipy.spatial import cKDTree

    name = gt.image_names[0]
    precise, _ = _opencv_sift(gt, name)
    default, _ = _opencv_sift(gt, name, precise=False)
    distance, nearest = cKDTree(precise).query(default)
    same = distance < 0.6
    assert same.sum() > 300
    np.testing.assert_allclose(np.median(default[same] - precise[nearest[same]], axis=0), 0.25, atol=0.05)
