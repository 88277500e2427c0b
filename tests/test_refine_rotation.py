"""--max-rotation-change: members detected turned in the image plane against their reference are refined on
patches turned to the reference's orientation (``passes.PatchGrids``), and the network's delta is turned
back. Ground truth: images rotated by known angles (cv2.warpAffine, the rendered planar scenes of
tests/conftest.py with fixed view angles)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from test_refine_accuracy import member_errors, reference_tracks
from test_refine_gates import refined

from xrefine_sfm import XRefineError
from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.network.patches import extract_patches_bilinear
from xrefine_sfm.refinement.engine import RefineOptions
from xrefine_sfm.refinement.refine_options import UNCHECKED

TURN = np.deg2rad(40)


def _turned(image: np.ndarray, centre: np.ndarray, angle: float, zoom: float = 1.0):
    """``image`` turned by ``angle`` (x toward y) and zoomed about ``centre`` (COLMAP px), and the map
    [2, 3] of COLMAP points into the turned image."""
    c, s = np.cos(angle) * zoom, np.sin(angle) * zoom
    linear = np.array([[c, -s], [s, c]])
    colmap = np.c_[linear, centre - linear @ centre]
    cv = colmap.copy()
    cv[:, 2] += linear @ [0.5, 0.5] - 0.5  # cv2's pixel centres are at integers, COLMAP's at + 0.5
    height, width = image.shape[:2]
    return cv2.warpAffine(image, cv, (width, height), flags=cv2.INTER_CUBIC), colmap


@pytest.mark.parametrize("angle, zoom", [(TURN, 1.0), (-2.5, 1.0), (TURN, 1.6)])
def test_a_turned_patch_shows_the_turned_image_upright(angle, zoom):
    """Smooth texture turned (and zoomed) about a point: the patch cut at the corresponding point on a grid
    turned by the same angle (and spaced by the zoom) is the original's patch, within interpolation
    error; the upright patch there is not."""
    rng = np.random.default_rng(4)
    texture = cv2.GaussianBlur(rng.random((200, 200)).astype(np.float32), (0, 0), 4)
    turned, to_turned = _turned(texture, np.array([97.3, 104.6]), angle, zoom)
    points = rng.uniform(70, 130, (20, 2))
    there = points @ to_turned[:, :2].T + to_turned[:, 2]
    original = extract_patches_bilinear(texture, points)
    step = np.full(len(points), zoom)
    same = extract_patches_bilinear(turned, there, step, np.full(len(points), angle))
    upright = extract_patches_bilinear(turned, there, step)
    spread = original.std()
    # measured: max 2.7 %, mean 0.7 % of the spread (a patch 0.3 px off: mean 4 to 6.5 %); upright 41 to 90 %
    assert np.abs(same - original).max() < 0.05 * spread
    assert np.abs(same - original).mean() < 0.02 * spread
    assert np.abs(upright - original).mean() > 0.3 * spread


@pytest.mark.filterwarnings("ignore:pycolmap.Sift is deprecated:DeprecationWarning")  # its 4 plain columns
def test_pycolmap_sift_orientations_turn_with_the_image():
    """The convention ``engine._detection_orientations`` assumes, on COLMAP's own SIFT (4 columns): an image
    turned by 40 deg (x toward y) turns the orientation of the same keypoints by +40 deg."""
    import pycolmap
    from scipy.spatial import cKDTree
    from skimage.data import immunohistochemistry

    gray = cv2.cvtColor(cv2.resize(immunohistochemistry(), (384, 384)), cv2.COLOR_RGB2GRAY)
    turned, to_turned = _turned(gray, np.array([192.0, 192.0]), TURN)
    sift = pycolmap.Sift()
    (first, _), (second, _) = sift.extract(gray), sift.extract(turned)
    assert first.shape[1] == 4
    distance, nearest = cKDTree(second[:, :2]).query(first[:, :2] @ to_turned[:, :2].T + to_turned[:, 2])
    same = distance < 0.5
    turn = np.angle(np.exp(1j * (second[nearest[same], 3] - first[same, 3])))
    assert same.sum() > 500
    assert abs(np.degrees(np.median(turn)) - 40) < 1  # measured 39.99 (512 px image)


@pytest.fixture(scope="module")
def turned_scene(make_planar_scene):
    """SIFT (6 columns) in 4 views, two of them turned 40 deg against the others: about two thirds of the
    members are turned against their reference."""
    return make_planar_scene(
        "sift", noise=0.5, zooms=(0.5,) * 4, num_views=4, seed=3, angles=(0.0, TURN, 0.0, TURN)
    )


def _orientations(scene, tracks, nodes) -> np.ndarray:
    a = np.array([scene.keypoints[i][k, 2:] for i, k in zip(tracks.image_id[nodes], tracks.keypoint[nodes])])
    return np.arctan2(a[:, 2], a[:, 0])


def test_members_turned_against_their_reference_are_refined_upright(
    turned_scene, default_model, tmp_path, read_db
):
    """With --max-rotation-change 20 the members whose SIFT orientation is > 20 deg off their reference's
    are refined on turned patches (counted in the report) and end closer to the truth; the others as
    before. Measured median px of the 784 turned members: 0.901 at the start, 0.712 upright, 0.193
    turned (others 0.096 both)."""
    tracks = reference_tracks(turned_scene, tmp_path)
    members = np.flatnonzero(~tracks.is_reference)
    refs = tracks.reference_of_node()[members]
    turn = np.angle(
        np.exp(
            1j * (_orientations(turned_scene, tracks, members) - _orientations(turned_scene, tracks, refs))
        )
    )
    far = np.abs(turn) > np.deg2rad(20)
    turned_out, turned = refined(turned_scene, default_model, tmp_path, "turned", max_rotation_change=20.0)
    plain_out, plain = refined(turned_scene, default_model, tmp_path, "plain")
    before = member_errors(turned_scene, tracks, turned_scene.keypoints)
    after = member_errors(turned_scene, tracks, read_db(turned_out).keypoints)
    without = member_errors(turned_scene, tracks, read_db(plain_out).keypoints)
    assert len(members) / 2 < far.sum() < len(members) - 100
    assert turned.keypoints_rotated == far.sum() and plain.keypoints_rotated == 0
    assert f"{far.sum()} turned to their reference's orientation" in turned.summary()
    assert np.median(after[far]) < min(np.median(before[far]), np.median(without[far])) - 0.3
    assert abs(np.median(after[~far]) - np.median(without[~far])) < 1e-3  # the others as before


def test_keypoints_without_orientation_are_not_turned(
    make_planar_scene, default_model, tmp_path, same_keypoints
):
    """2-column keypoints in views turned 40 deg: the option changes nothing."""
    scene = make_planar_scene("grid", noise=1.0, num_views=3, seed=5, angles=(0.0, TURN, 0.0))
    turned_out, turned = refined(scene, default_model, tmp_path, "turned", max_rotation_change=20.0)
    plain_out, _ = refined(scene, default_model, tmp_path, "plain")
    assert turned.keypoints_rotated == 0 and turned.keypoints_refined > 100
    assert same_keypoints(turned_out, plain_out)


@pytest.mark.parametrize("command", ["refine", "refine-hloc"])
def test_the_option_is_in_the_help_checked_and_off_by_default(command, capsys):
    with pytest.raises(SystemExit):
        cli_main([command, "--help"])
    assert "--max-rotation-change" in capsys.readouterr().out
    assert RefineOptions().max_rotation_change == 0 and UNCHECKED["max_rotation_change"] == 0
    with pytest.raises(XRefineError, match="--max-rotation-change -5: must be between 0 and 180"):
        RefineOptions(max_rotation_change=-5).check()
