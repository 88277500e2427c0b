"""Completeness of eval_eth3d and the parts of `evaluate` around it (sorting, empty input, F1).

Expected values are worked out by hand in test_eval_eth3d_scenes.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_eval_eth3d_scenes import completeness_scene, rigid_transform, two_grid_scene

from eval_eth3d import EvalError, Scan, evaluate, f1_scores


def test_completeness_by_hand_on_a_tiny_case():
    scene = completeness_scene()
    result = evaluate(
        scene["reconstruction"],
        [Scan(scene["ground_truth"], np.eye(4))],
        scene["tolerances"],
        voxel_size=scene["voxel_size"],
        return_labels=True,
    )
    assert result.completenesses == pytest.approx(scene["completenesses"], abs=1e-6)
    assert result.num_complete == scene["num_complete"]
    assert result.num_completeness_cells == scene["num_cells"]
    assert result.num_ground_truth_points == 4
    assert result.completeness_labels.tolist() == [[True, True], [False, True], [False, True], [False, False]]


def test_scans_are_moved_to_the_global_frame_and_pooled():
    """The same ground truth split over two scans stored in their own frames: the same answer."""
    scene = completeness_scene()
    pose = rigid_transform()
    ground_truth = scene["ground_truth"]
    local = (ground_truth[2:] - pose[:3, 3]) @ pose[:3, :3]  # R^T (g - t), row-wise
    scans = [Scan(ground_truth[:2], np.eye(4)), Scan(local, pose)]
    result = evaluate(scene["reconstruction"], scans, scene["tolerances"], voxel_size=scene["voxel_size"])
    assert result.completenesses == pytest.approx(scene["completenesses"], abs=1e-6)
    assert result.num_completeness_cells == scene["num_cells"]


def test_tolerances_are_sorted_and_results_follow_them():
    scene = completeness_scene()
    scan = Scan(scene["ground_truth"], np.eye(4))
    result = evaluate(
        scene["reconstruction"], [scan], scene["tolerances"][::-1], voxel_size=scene["voxel_size"]
    )
    assert result.tolerances == scene["tolerances"]
    assert result.completenesses == pytest.approx(scene["completenesses"], abs=1e-6)


def test_two_grid_scene_completeness_and_f1():
    scene = two_grid_scene()
    scan = Scan(scene["scan_local"], scene["global_T_scan"])
    result = evaluate(
        scene["reconstruction"],
        [scan],
        scene["tolerances"],
        voxel_size=scene["voxel_size"],
        return_labels=True,
    )
    assert result.completenesses == pytest.approx(scene["completenesses"], abs=1e-6)
    assert result.f1_scores == pytest.approx(scene["f1_scores"], abs=1e-6)
    assert result.completeness_labels.tolist() == [list(row) for row in scene["complete"]]


def test_empty_reconstruction_scores_zero():
    scene = completeness_scene()
    result = evaluate(
        np.zeros((0, 3)),
        [Scan(scene["ground_truth"], np.eye(4))],
        (0.05, 0.01),
        voxel_size=scene["voxel_size"],
        return_labels=True,
    )
    assert result.tolerances == (0.01, 0.05)
    assert result.completenesses == (0.0, 0.0)
    assert result.accuracies == (0.0, 0.0)
    assert result.f1_scores == (0.0, 0.0)
    assert result.num_reconstruction_points == 0 and result.num_complete == (0, 0)
    assert result.num_completeness_cells == 7 and result.num_accuracy_cells == (0, 0)
    assert result.accuracy_labels.shape == (0, 2)


def test_f1_is_the_harmonic_mean_and_zero_when_both_are_zero():
    assert f1_scores(np.array([0.5, 0.0, 0.0, 1.0]), np.array([0.25, 0.0, 0.3, 1.0])) == pytest.approx(
        [2 * 0.5 * 0.25 / 0.75, 0.0, 0.0, 1.0]
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"tolerances": ()}, "tolerances"),
        ({"tolerances": (0.01, -0.02)}, "tolerances"),
        ({"voxel_size": 0.0}, "voxel_size"),
        ({"beam_start_radius_meters": -1.0}, "beam_start_radius_meters"),
        ({"beam_divergence_halfangle_deg": 90.0}, "beam_divergence_halfangle_deg"),
    ],
)
def test_bad_parameters_are_rejected(kwargs, message):
    scan = Scan(np.ones((1, 3)), np.eye(4))
    with pytest.raises(EvalError, match=message):
        evaluate(np.ones((1, 3)), [scan], **kwargs)


def test_bad_arrays_are_rejected():
    with pytest.raises(EvalError, match=r"reconstruction points: 1 points have non-finite"):
        evaluate(np.array([[0.0, np.nan, 0.0]]), [Scan(np.ones((1, 3)), np.eye(4))])
    with pytest.raises(EvalError, match=r"scan7: expected an \(N, 3\) array"):
        Scan(np.ones((4, 2)), np.eye(4), "scan7")
    bad_pose = np.eye(4)
    bad_pose[3, 0] = 1.0
    with pytest.raises(EvalError, match="last row 0 0 0 1"):
        Scan(np.ones((1, 3)), bad_pose)


def test_cells_use_a_true_floor_for_negative_coordinates():
    """GT a, b, c at x = -0.03, 0.03, 0.07 (voxel 0.1, x10 = -0.3, 0.3, 0.7); one reconstruction point at
    x = 0.035 completes only b at 1 cm. floor: grid 0 {a}, {b, c}; grid 1 (+0.5) {a, b}, {c}
    -> (0 + 1/2 + 1/2 + 0) / 4 = 0.25. (Truncation towards zero would merge a, b, c in grid 0: 0.2778.)"""
    ground_truth = np.array([[-0.03, 0.02, 0.02], [0.03, 0.02, 0.02], [0.07, 0.02, 0.02]])
    result = evaluate(
        np.array([[0.035, 0.02, 0.02]]), [Scan(ground_truth, np.eye(4))], (0.01,), voxel_size=0.1
    )
    assert result.completenesses == pytest.approx((0.25,), abs=1e-6)
    assert result.num_completeness_cells == 4 and result.num_complete == (1,)
