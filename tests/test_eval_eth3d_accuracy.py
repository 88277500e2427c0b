"""Accuracy of eval_eth3d: the ray/beam model, the scanner frames, several scans and the voxel averaging.

Expected labels and numbers are worked out by hand in test_eval_eth3d_scenes.py (or in the comments here).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_eval_eth3d_scenes import (
    WALL_CASES,
    WALL_TOLERANCES,
    A,
    I,
    U,
    rigid_transform,
    two_grid_scene,
    wall_scan,
)

from eval_eth3d import PointLabel, Scan, evaluate

NAMES = {PointLabel.ACCURATE: A, PointLabel.INACCURATE: I, PointLabel.UNOBSERVED: U}


def labels_of(result) -> list[tuple[str, ...]]:
    return [tuple(NAMES[PointLabel(v)] for v in row) for row in result.accuracy_labels]


def test_ray_model_labels_for_points_in_front_on_and_behind_a_wall():
    points = np.array([p for p, _ in WALL_CASES])
    result = evaluate(points, [Scan(wall_scan(), np.eye(4))], WALL_TOLERANCES, return_labels=True)
    assert labels_of(result) == [labels for _, labels in WALL_CASES]
    expected = np.array([labels for _, labels in WALL_CASES])
    assert result.num_accurate == tuple((expected == A).sum(axis=0))
    assert result.num_inaccurate == tuple((expected == I).sum(axis=0))
    assert result.num_unobserved == tuple((expected == U).sum(axis=0))


def test_labels_do_not_depend_on_the_scanner_pose():
    """The same scan placed anywhere by its global_T_scan: the reconstruction moves with it, labels stay."""
    pose = rigid_transform()
    points = np.array([p for p, _ in WALL_CASES])
    moved = points @ pose[:3, :3].T + pose[:3, 3]
    result = evaluate(moved, [Scan(wall_scan(), pose)], WALL_TOLERANCES, return_labels=True)
    assert labels_of(result) == [labels for _, labels in WALL_CASES]


def test_free_space_is_judged_from_the_scanner_origin_of_the_scan_frame():
    """Same global scan points, scanner moved behind the wall (x = 20, looking back): the point 15 mm
    before the wall (seen from the origin) is now 15 mm *behind* the measured surface, so unobserved."""
    wall_global = wall_scan()
    behind = np.eye(4)
    behind[:3, 3] = (20.0, 0.0, 0.0)
    scan = Scan(wall_global - behind[:3, 3], behind)
    result = evaluate(np.array([[9.985, 0.0, 0.0]]), [scan], WALL_TOLERANCES, return_labels=True)
    assert labels_of(result) == [(U, A, A)]


def test_beam_radius_grows_with_range():
    """2.5 mm off a ray: outside the beam at 5 m (2.08 mm), inside at 20 m (4.96 mm; d = 5.59 mm)."""
    scan = Scan(np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 20.0]]), np.eye(4))
    points = np.array([[4.995, 0.0025, 0.0], [0.0025, 0.0, 19.995]])
    result = evaluate(points, [scan], (0.01,), return_labels=True)
    assert labels_of(result) == [(U,), (A,)]
    # Without divergence the beam is 1.125 mm everywhere: both unobserved.
    result = evaluate(points, [scan], (0.01,), beam_divergence_halfangle_deg=0.0, return_labels=True)
    assert labels_of(result) == [(U,), (U,)]
    # A 3 mm wide beam start catches both again.
    result = evaluate(
        points,
        [scan],
        (0.01,),
        beam_start_radius_meters=0.003,
        beam_divergence_halfangle_deg=0.0,
        return_labels=True,
    )
    assert labels_of(result) == [(A,), (A,)]


@pytest.mark.parametrize(
    "scan_point, expected",
    [
        ((10.0, 0.0, 0.0), I),  # along = +0.5 mm: inside the beam (beam >= r), 10 m in front of the surface
        ((0.0, 10.0, 0.0), I),  # along = 0 is not "behind the scanner": still tested
        ((-10.0, 0.0, 0.0), U),  # along < 0: the ray leaves on the other side of the scanner
    ],
)
def test_point_within_the_beam_start_of_the_scanner(scan_point, expected):
    """A point 0.5 mm from the scanner (closer than the 1.125 mm beam start): every forward ray contains it."""
    result = evaluate(
        np.array([[0.0005, 0.0, 0.0]]), [Scan(np.array([scan_point]), np.eye(4))], (0.01,), return_labels=True
    )
    assert labels_of(result) == [(expected,)]


def test_scans_merge_first_tolerance_and_free_space_flag():
    """P is 3 cm behind the wall of scan 1 (U, U, A). Scan 2, 5 m to its side, sees P either 5 mm before a
    surface (accurate everywhere) or 20 cm before one (inaccurate everywhere); merged: the best tolerance
    over scans and the free-space flag of any scan."""
    point = np.array([[10.03, 0.0, 0.0]])
    first = Scan(wall_scan(), np.eye(4))
    station = np.eye(4)
    station[:3, 3] = (10.03, 5.0, 0.0)
    near = Scan(np.array([[0.0, -5.005, 0.0]]), station)
    far = Scan(np.array([[0.0, -5.2, 0.0]]), station)
    assert labels_of(evaluate(point, [first], WALL_TOLERANCES, return_labels=True)) == [(U, U, A)]
    assert labels_of(evaluate(point, [first, near], WALL_TOLERANCES, return_labels=True)) == [(A, A, A)]
    assert labels_of(evaluate(point, [near, first], WALL_TOLERANCES, return_labels=True)) == [(A, A, A)]
    assert labels_of(evaluate(point, [first, far], WALL_TOLERANCES, return_labels=True)) == [(I, I, A)]
    assert labels_of(evaluate(point, [far, first], WALL_TOLERANCES, return_labels=True)) == [(I, I, A)]


def test_voxel_averaging_pools_both_grids():
    scene = two_grid_scene()
    scan = Scan(scene["scan_local"], scene["global_T_scan"])
    result = evaluate(
        scene["reconstruction"],
        [scan],
        scene["tolerances"][::-1],
        voxel_size=scene["voxel_size"],
        return_labels=True,
    )
    assert result.tolerances == scene["tolerances"]
    assert labels_of(result) == scene["accuracy_labels"]
    assert result.accuracies == pytest.approx(scene["accuracies"], abs=1e-6)
    assert result.num_accuracy_cells == (5, 5)
    assert result.num_accurate == (2, 3) and result.num_inaccurate == (1, 0)


def test_unobserved_points_do_not_count_and_no_valid_cell_gives_zero():
    """One accurate point and, in its own cells, one unobserved point: accuracy 1 (not 0.5). With only
    unobserved points there is no valid cell: accuracy 0."""
    scan = Scan(wall_scan(), np.eye(4))
    result = evaluate(np.array([[9.995, 0.0, 0.0], [10.1, 0.0, 0.0]]), [scan], (0.01,))
    assert result.accuracies == (1.0,) and result.num_accuracy_cells == (2,)
    result = evaluate(np.array([[10.1, 0.0, 0.0]]), [scan], (0.01,))
    assert result.accuracies == (0.0,) and result.num_accuracy_cells == (0,) and result.f1_scores == (0.0,)


def test_matches_a_brute_force_reading_of_the_rules_on_random_points():
    """Against a direct loop over every scan point (no candidate search) on a noisy two-station scene."""
    rng = np.random.default_rng(3)
    wall = np.stack([np.full(4000, 6.0), rng.uniform(-2, 2, 4000), rng.uniform(-1, 1, 4000)], axis=1)
    station = np.eye(4)
    station[:3, 3] = (1.0, 2.0, 0.0)
    scans = [Scan(wall, np.eye(4)), Scan(wall - station[:3, 3], station)]
    points = wall[rng.choice(len(wall), 300)] + rng.normal(0, 0.02, (300, 3))
    tolerances = (0.01, 0.03)
    result = evaluate(points, scans, tolerances, return_labels=True)

    expected = []
    for p in points:
        first, in_front = 2, False
        for scan in scans:
            q = p - scan.global_T_scan[:3, 3]
            r = np.linalg.norm(q)
            b = 0.001125 + r * np.tan(np.radians(0.011))
            rs = np.linalg.norm(scan.points, axis=1)
            dirs = scan.points / rs[:, None]
            along = dirs @ q
            hit = (along >= 0) & (np.linalg.norm(q - along[:, None] * dirs, axis=1) <= b)
            d = np.linalg.norm(scan.points[hit] - q, axis=1)
            for tol_index, tol in enumerate(tolerances):
                if (d <= tol).any():
                    first = min(first, tol_index)
                    break
            in_front |= bool((along[hit] < rs[hit]).any())
        expected.append(tuple(A if t >= first else (I if in_front else U) for t in range(2)))
    assert labels_of(result) == expected
    assert len({labels for labels in expected}) >= 3  # the scene exercises several outcomes
