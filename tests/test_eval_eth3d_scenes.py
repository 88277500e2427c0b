"""Hand-built ETH3D scenes for the eval_eth3d tests, each with its answer worked out by hand.

Other test files import the builders; the tests here re-check the hand arithmetic of the docstrings in
plain float64 geometry (no evaluator code), so a slip in a scene's derivation fails loudly.

Beam model (defaults): beam(r) = 0.001125 + r * tan(0.011 deg) = 0.001125 + r * 1.919862e-4, so
beam(5.1) = 0.002104, beam(9.995) = 0.003044, beam(19.995) = 0.004964.
"""

from __future__ import annotations

import math

import numpy as np

TAN_DIVERGENCE = math.tan(math.radians(0.011))
U, A, I = "unobserved", "accurate", "inaccurate"


def beam(r: float) -> float:
    return 0.001125 + r * TAN_DIVERGENCE


def wall_scan(x: float = 10.0) -> np.ndarray:
    """Scanner at the origin facing a wall at x: a 7 x 7 grid of scan points, 0.1 m apart (y, z in [-0.3, 0.3]).

    The rays are ~0.1 m apart at the wall, far wider than the ~3 mm beam, so a point near the x axis can only
    ever be inside the beam of the central ray to (x, 0, 0)."""
    ys, zs = np.meshgrid(np.arange(-3, 4) * 0.1, np.arange(-3, 4) * 0.1)
    return np.stack([np.full(ys.size, x), ys.ravel(), zs.ravel()], axis=1)


# Points against wall_scan(10), tolerances (0.01, 0.02, 0.05), and their labels per tolerance.
WALL_TOLERANCES = (0.01, 0.02, 0.05)
WALL_CASES = [
    ((9.995, 0.0, 0.0), (A, A, A)),  # on the central ray, 5 mm in front of the wall
    ((9.985, 0.0, 0.0), (I, A, A)),  # 15 mm in front: in seen free space, accurate from 2 cm
    ((9.9, 0.0, 0.0), (I, I, I)),  # 10 cm in front
    ((10.1, 0.0, 0.0), (U, U, U)),  # 10 cm behind the wall: never seen, so never wrong
    ((10.03, 0.0, 0.0), (U, U, A)),  # 3 cm behind: only the 5 cm tolerance reaches the wall point
    ((9.9, 0.05, 0.05), (U, U, U)),  # between rays: no beam passes within 7 cm
    ((9.995, 0.002, 0.0), (A, A, A)),  # 2 mm off the central ray < beam 3.04 mm; d = 5.39 mm
    ((9.995, 0.004, 0.0), (U, U, U)),  # 4 mm off the ray > beam: unobserved, though 6.4 mm from a scan point
]


def two_grid_scene() -> dict:
    """Three scan rays with reconstruction points A (accurate), B (15 mm in front), C (3 mm behind) on them,
    plus an unmatched scan point D; voxel 0.1 m, tolerances (0.01, 0.02); scanner at global (0.02, 0.033, 0).

    Scanner frame: A = (4.997, 0, 1.02), B = (4.985, 0, 1.07), C = (5.003, 0, 1.18); each scan point is where
    the ray through the point meets x = 5: d(A) = |A| (5/4.997 - 1) = 3.06 mm, d(B) = 15.34 mm,
    d(C) = |C| (1 - 5/5.003) = 3.08 mm; D = (5, 0, 1.63) is 0.45 m from every ray.

    Cells (global, x10): x in 50.05..50.23 and y = 0.33 fall into one x/y cell in both grids; z:
    A 10.2, B 10.7, C 11.8 -> grid 0 cells {A, B}, {C}; grid 1 (z + 0.5) cells {A}, {B}, {C}.
    Accuracy @1cm: grid 0: 1/2, 1; grid 1: 1, 0, 1 -> 3.5/5 = 0.7 (a single grid or a plain point mean
    would give 0.75, 0.667 or 0.667). @2cm everything is accurate -> 1.
    Completeness: scan points sA, sB, sC sit in the same cells as A, B, C (z x10 = 10.21, 10.73, 11.79);
    D (z x10 = 16.3) is a cell of its own in both grids and has no point within 2 cm.
    @1cm: (1/2 + 1 + 0) + (1 + 0 + 1 + 0) = 3.5 over 7 cells = 0.5; @2cm: 5/7 = 0.714286.
    F1 @1cm = 2 * 0.7 * 0.5 / 1.2 = 0.583333; @2cm = 2 * 1 * (5/7) / (12/7) = 0.833333."""
    reconstruction_local = np.array([[4.997, 0.0, 1.02], [4.985, 0.0, 1.07], [5.003, 0.0, 1.18]])
    scan_local = np.concatenate(
        [reconstruction_local * (5.0 / reconstruction_local[:, :1]), [[5.0, 0.0, 1.63]]]
    )
    global_T_scan = np.eye(4)
    global_T_scan[:3, 3] = (0.02, 0.033, 0.0)
    return {
        "scan_local": scan_local,
        "global_T_scan": global_T_scan,
        "reconstruction": reconstruction_local + global_T_scan[:3, 3],
        "voxel_size": 0.1,
        "tolerances": (0.01, 0.02),
        "accuracies": (0.7, 1.0),
        "completenesses": (0.5, 5 / 7),
        "f1_scores": (2 * 0.7 * 0.5 / 1.2, 2 * (5 / 7) / (12 / 7)),
        "accuracy_labels": [(A, A), (I, A), (A, A)],
        "complete": [(True, True), (False, True), (True, True), (False, False)],
    }


def completeness_scene() -> dict:
    """Ground truth g1..g4 and reconstruction r1, r2 on the line y = z = 0.02; voxel 0.1, tolerances (0.01, 0.05).

    g1 = 0.02, g2 = 0.07, g3 = 0.32, g4 = 0.62 (x); r1 = 0.025, r2 = 0.35.
    Nearest distances: g1 0.005 (r1), g2 0.045 (r1), g3 0.03 (r2), g4 0.27 (r2): complete at
    (1cm, 5cm): g1 (y, y), g2 (n, y), g3 (n, y), g4 (n, n).
    Cells x10: g1 0.2, g2 0.7, g3 3.2, g4 6.2 -> grid 0 {g1, g2}, {g3}, {g4}; grid 1 (+0.5) {g1}, {g2}, {g3}, {g4}.
    @1cm: (1/2 + 0 + 0) + (1 + 0 + 0 + 0) = 1.5 over 7 cells = 0.2142857; @5cm: (1 + 1 + 0) + (1 + 1 + 1 + 0) = 5/7."""
    line = lambda xs: np.array([[x, 0.02, 0.02] for x in xs])  # noqa: E731
    return {
        "ground_truth": line([0.02, 0.07, 0.32, 0.62]),
        "reconstruction": line([0.025, 0.35]),
        "voxel_size": 0.1,
        "tolerances": (0.01, 0.05),
        "completenesses": (1.5 / 7, 5 / 7),
        "num_complete": (1, 3),
        "num_cells": 7,
    }


def rigid_transform() -> np.ndarray:
    """A generic rotation (0.7 rad about (1, 2, 3)) and translation, as a 4x4 matrix."""
    axis = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    matrix = np.eye(4)
    matrix[:3, :3] = np.eye(3) + math.sin(0.7) * k + (1 - math.cos(0.7)) * k @ k
    matrix[:3, 3] = (3.0, -2.0, 1.5)
    return matrix


def _ray_distance(point: np.ndarray, ray_end: np.ndarray) -> float:
    direction = ray_end / np.linalg.norm(ray_end)
    return float(np.linalg.norm(point - (point @ direction) * direction))


def test_wall_cases_match_their_comments():
    rays = wall_scan()
    no_ray = {(9.9, 0.05, 0.05), (9.995, 0.004, 0.0)}
    for case, _ in WALL_CASES:
        point = np.array(case)
        in_beam = [
            s for s in rays if point @ s >= 0 and _ray_distance(point, s) <= beam(np.linalg.norm(point))
        ]
        if case in no_ray:
            assert in_beam == []
        else:
            assert len(in_beam) == 1 and np.allclose(in_beam[0], (10, 0, 0))
    assert math.isclose(beam(9.995), 0.0030439, abs_tol=1e-7)
    assert math.isclose(math.hypot(0.005, 0.002), 0.005385, abs_tol=1e-6)
    assert math.isclose(math.hypot(0.005, 0.004), 0.0064031, abs_tol=1e-6)


def test_two_grid_scene_arithmetic():
    scene = two_grid_scene()
    local = scene["reconstruction"] - scene["global_T_scan"][:3, 3]
    distances = np.linalg.norm(scene["scan_local"][:3] - local, axis=1)
    assert np.allclose(distances, [0.003062, 0.015342, 0.003082], atol=2e-6)
    for point, ray in zip(local, scene["scan_local"][:3]):
        assert _ray_distance(point, ray) < 1e-12
    for point in local:  # every other ray is far outside the beam
        others = [
            _ray_distance(point, ray) for ray in scene["scan_local"] if _ray_distance(point, ray) > 1e-9
        ]
        assert min(others) > 0.04
    cells = lambda p, shift: np.floor(p * 10 + shift).astype(int).tolist()  # noqa: E731
    assert cells(scene["reconstruction"], 0.0) == [[50, 0, 10], [50, 0, 10], [50, 0, 11]]
    assert cells(scene["reconstruction"], 0.5) == [[50, 0, 10], [50, 0, 11], [50, 0, 12]]
    ground_truth = scene["scan_local"] + scene["global_T_scan"][:3, 3]
    assert cells(ground_truth, 0.0) == [[50, 0, 10], [50, 0, 10], [50, 0, 11], [50, 0, 16]]
    assert cells(ground_truth, 0.5) == [[50, 0, 10], [50, 0, 11], [50, 0, 12], [50, 0, 16]]


def test_completeness_scene_arithmetic():
    scene = completeness_scene()
    g, r = scene["ground_truth"], scene["reconstruction"]
    nearest = np.linalg.norm(g[:, None] - r[None], axis=2).min(axis=1)
    assert np.allclose(nearest, [0.005, 0.045, 0.03, 0.27])
    assert np.floor(g[:, 0] * 10).tolist() == [0, 0, 3, 6]
    assert np.floor(g[:, 0] * 10 + 0.5).tolist() == [0, 1, 3, 6]
