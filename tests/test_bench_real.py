"""The scoring functions of pipelines/bench_real.py, on geometry built here (no photos, no network)."""

from __future__ import annotations

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap
import pytest

FOCAL, WIDTH, HEIGHT = 800.0, 640, 480


@pytest.fixture(scope="module")
def bench(load_pipeline):
    return load_pipeline("bench_real")


def look_at(centre: np.ndarray, target: np.ndarray) -> pycolmap.Rigid3d:
    """cam_from_world of a camera at ``centre`` looking at ``target`` (y down, as COLMAP's cameras)."""
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(forward, [0.0, -1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    return pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)


def arc_centres(num_views: int) -> list[np.ndarray]:
    """Camera centres on an arc of 40 deg, 6 m from the origin."""
    angles = np.deg2rad(-20 + 40 * np.arange(num_views) / max(num_views - 1, 1))
    return [np.array([6 * np.sin(a), 0.3 * (i + 1), -6 * np.cos(a)]) for i, a in enumerate(angles)]


def synthetic_model(
    num_views: int, points: np.ndarray, centres: list | None = None
) -> pycolmap.Reconstruction:
    """Cameras at ``centres`` (default: on an arc) looking at the origin; every point observed in every view
    at its exact projection."""
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, FOCAL, WIDTH, HEIGHT)
    rec.add_camera_with_trivial_rig(camera)
    point_ids = [rec.add_point3D(p, pycolmap.Track()) for p in points]
    for i, centre in enumerate(arc_centres(num_views) if centres is None else centres, start=1):
        pose = look_at(np.asarray(centre, np.float64), np.zeros(3))
        cam = (pose.matrix() @ np.c_[points, np.ones(len(points))].T).T
        xy = FOCAL * cam[:, :2] / cam[:, 2:] + [WIDTH / 2, HEIGHT / 2]
        image = pycolmap.Image(
            name=f"{i}.png",
            camera_id=1,
            image_id=i,
            points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in xy]),
        )
        rec.add_image_with_trivial_frame(image, pose)
        for k, point_id in enumerate(point_ids):
            rec.add_observation(point_id, pycolmap.TrackElement(i, k))
    return rec


def observation_index(rec: pycolmap.Reconstruction) -> list[tuple[int, int]]:
    """(image id, point2D index) of each error ``held_out_errors`` returns, in its order."""
    return [
        (e.image_id, e.point2D_idx)
        for p in rec.points3D.values()
        if len(p.track.elements) >= 3
        for e in p.track.elements
    ]


@pytest.fixture
def cube_points() -> np.ndarray:
    return np.random.default_rng(3).uniform(-1, 1, (12, 3))


def test_held_out_exact_keypoints_give_zero_error(bench, cube_points):
    errors = bench.held_out_errors(synthetic_model(4, cube_points))
    assert len(errors) == 4 * len(cube_points)
    assert np.max(errors) < 1e-6


def test_held_out_shows_an_offset_on_one_view(bench, cube_points):
    rec = synthetic_model(4, cube_points)
    offset = np.array([1.5, -2.0])  # 2.5 px
    rec.images[2].points2D[5].xy = rec.images[2].points2D[5].xy + offset
    errors = bench.held_out_errors(rec)
    index = observation_index(rec)
    # Held out, the shifted keypoint is predicted from the three exact views: its error is the offset.
    assert errors[index.index((2, 5))] == pytest.approx(2.5, abs=1e-6)
    # Every track without the offset stays exact; the shifted track's other views see some of it.
    untouched = [e for (i, k), e in zip(index, errors) if k != 5]
    assert max(untouched) < 1e-6
    others = [e for (i, k), e in zip(index, errors) if k == 5 and i != 2]
    assert 0.01 < max(others) < 2.5
    stats = bench.held_out_stats(errors)
    assert stats["n"] == len(errors) and stats["median"] < 1e-6 and stats["behind"] == 0


def test_views_without_depth_give_an_estimate_not_an_error(bench):
    """Three views through one centre along one ray fix no depth: the DLT point sits on the centre (z = 0),
    where Gauss-Newton divided by zero and lstsq raised LinAlgError (bench_real stopped with a fine-tune's
    keypoints). It stops instead, and the held-out check counts such a point as behind (inf)."""
    camera = np.hstack([np.eye(3), np.zeros((3, 1))])
    xyz = bench.triangulate_weighted(np.stack([camera] * 3), np.zeros((3, 2)), np.full(3, FOCAL))
    assert xyz.shape == (3,) and not (np.all(np.isfinite(xyz)) and xyz[2] > 0)


def test_held_out_counts_a_track_without_depth_and_scores_the_rest(bench, cube_points):
    """A track whose other views share one centre (three photos from one spot, as a fine-tune's keypoints
    made on Sacre Coeur) fixes no depth for the fourth: that observation is left out and counted as behind,
    the other tracks are scored, and the markdown table shows the count (it raised LinAlgError before)."""
    rec = synthetic_model(4, cube_points)
    camera = rec.cameras[1]
    on_axis = rec.add_point3D(np.array([0.0, 0.0, 5.0]), pycolmap.Track())
    for i in range(5, 8):  # three views at the world origin looking down +z: the point on their axis
        image = pycolmap.Image(
            name=f"{i}.png",
            camera_id=1,
            image_id=i,
            points2D=pycolmap.Point2DList([pycolmap.Point2D([320, 240])]),
        )
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
        rec.add_observation(on_axis, pycolmap.TrackElement(i, 0))
    projected = camera.img_from_cam(rec.images[1].cam_from_world() * np.array([[0.0, 0.0, 5.0]]))[0]
    rec.images[1].points2D.append(pycolmap.Point2D(projected))
    rec.add_observation(on_axis, pycolmap.TrackElement(1, len(rec.images[1].points2D) - 1))
    errors = bench.held_out_errors(rec)
    assert len(errors) == 4 * len(cube_points) + 4
    assert np.sum(~np.isfinite(errors)) == 1  # image 1's view held out: the others see no depth
    stats = bench.held_out_stats(errors)
    assert stats["behind"] == 1 and stats["n"] == len(errors) - 1 and stats["p90"] < 1e-6
    row = {"set": "sift", "method": "raw", "held_out": stats}
    empty = {"images": 0, "points": 0, "track_length": None, "reprojection_error": None}
    result = {
        "cpu": {"model_name": "cpu", "amx": False},
        "wall_s": 1.0,
        "quick": True,
        "methods": [],
        "multiview": {
            "images": [],
            "photos": "photos",
            "notes": [],
            "rows": [{**row, "known_pose": empty, "from_scratch": empty}],
        },
    }
    assert f"| sift | raw | {stats['n']} | 1 |" in bench.markdown(result)


def test_held_out_leaves_out_views_that_meet_at_a_small_angle(bench):
    """A held-out view whose other views stand close together (rays meeting at 0.5 deg, less than COLMAP's
    1.5) has no depth to score against: 0.2 px of noise in one of them gave the far view 11 px (and such a
    point scored 2e9 px in a real run: a row's mean 112,433 px). Each close view held out, the far view gives
    the depth and the error is that view's own noise."""
    points = np.array([[0.1, -0.2, 0.0], [-0.3, 0.1, 0.2], [0.2, 0.3, -0.1]])
    # Three views 0.05 m apart at 6 m (0.48 deg between the outer two), one 30 deg away.
    centres = [[-0.025, 0.0, -6.0], [0.0, 0.01, -6.0], [0.025, 0.0, -6.0], [3.0, 0.0, -5.2]]
    rec = synthetic_model(4, points, centres)
    for k in range(len(points)):  # the noise of a good detection, in a close view
        rec.images[1].points2D[k].xy = rec.images[1].points2D[k].xy + np.array([0.2, 0.0])
    errors = bench.held_out_errors(rec)
    index = observation_index(rec)
    far = [e for (i, _), e in zip(index, errors) if i == 4]
    close = [e for (i, _), e in zip(index, errors) if i != 4]
    assert not np.any(np.isfinite(far))  # the close views meet at 0.48 deg: no depth
    assert np.all(np.isfinite(close)) and max(close) < 0.25  # the far view fixes the depth
    assert bench.held_out_stats(errors)["behind"] == len(points)


def test_held_out_skips_short_tracks(bench, cube_points):
    rec = synthetic_model(2, cube_points)  # 2-view tracks: nothing to triangulate from when one is held out
    assert len(bench.held_out_errors(rec)) == 0
    assert bench.held_out_stats(np.zeros(0))["median"] is None


def test_stereo_scores_shares_and_classes(bench):
    truth = np.array([[10.0, 10.0]] * 6)
    start = truth + [[0.4, 0], [0.4, 0], [2.0, 0], [2.0, 0], [0.0, 0.3], [0.0, 0.3]]
    # ends: 1.2 px (0.8 worse), 0.5 px (0.1 worse: not counted), 0.2 px (1.8 better), 1.8 px (0.2 better:
    # not counted), 0.3 px (same), 1.0 px (0.7 worse)
    end = truth + [[1.2, 0], [0.5, 0], [0.0, 0.2], [1.8, 0], [0.0, 0.3], [0.0, -1.0]]
    classes = np.array(
        ["smooth", "smooth", "discontinuous", "discontinuous", "invalid-in-patch", "smooth"], dtype=object
    )
    scores = bench.stereo_scores(start, end, truth, classes)
    assert scores["all"]["n"] == 6
    assert scores["all"]["worse"] == pytest.approx(2 / 6)
    assert scores["all"]["better"] == pytest.approx(1 / 6)
    assert scores["all"]["median"] == pytest.approx(np.median([1.2, 0.5, 0.2, 1.8, 0.3, 1.0]))
    assert scores["smooth"]["n"] == 3 and scores["smooth"]["worse"] == pytest.approx(2 / 3)
    assert scores["smooth"]["better"] == 0.0
    assert scores["discontinuous"]["n"] == 2 and scores["discontinuous"]["better"] == pytest.approx(0.5)
    assert scores["discontinuous"]["p90"] == pytest.approx(np.percentile([0.2, 1.8], 90))
    assert scores["invalid-in-patch"]["n"] == 1 and scores["invalid-in-patch"]["worse"] == 0.0


def test_patch_classes_from_a_disparity_map(bench):
    disparity = np.full((60, 80), 10.0, np.float32)
    disparity[:, 40:] = 16.0  # a 6 px depth step at column 40
    disparity[50:, 10:13] = np.inf  # occluded pixels
    xy = np.array(
        [
            [20.5, 20.5],  # far from both: smooth
            [36.5, 20.5],  # patch columns 31..41 cross the step: discontinuous
            [34.4, 20.5],  # columns 29..39: just left of the step, smooth
            [11.5, 45.5],  # rows 40..50 reach the inf pixels
            [2.5, 2.5],
        ]
    )  # patch cut at the border, all valid: smooth
    expected = ["smooth", "discontinuous", "smooth", "invalid-in-patch", "smooth"]
    assert list(bench.patch_classes(disparity, xy)) == expected
    disparity[:, 40:] = 14.9  # a 4.9 px step is not a discontinuity
    assert bench.patch_classes(disparity, xy[1:2])[0] == "smooth"


def test_disparity_at_does_not_mix_across_an_edge(bench):
    disparity = np.tile(0.5 * np.arange(10, dtype=np.float32), (5, 1))  # a smooth ramp, 0.5 px per column
    disparity[:, 6:] += 20.0  # a depth edge between columns 5 and 6
    disparity[0, 0] = np.inf
    xy = np.array([[2.75, 2.5], [6.0, 2.5], [0.5, 0.5], [1.0, 1.0]])
    # ramp: pixel centre of column c is at x = c + 0.5, so x = 2.75 is column 2.25 -> 1.125; at the edge
    # x = 6.0 lies in column 6 (23); the inf pixel has no truth; a bilinear sample touching the inf pixel
    # falls back to the keypoint's own pixel (row 1, column 1: 0.5).
    values = bench.disparity_at(disparity, xy)
    assert values[0] == pytest.approx(1.125)
    assert values[1] == pytest.approx(23.0)
    assert np.isnan(values[2])
    assert values[3] == pytest.approx(0.5)


def test_variant_parsing(bench):
    assert bench.parse_variant("maxshift1=max_shift=1") == ("maxshift1", {"max_shift": 1})
    assert bench.parse_variant("c=min_confidence=0.2,passes=2,reference-mode=snap") == (
        "c",
        {"min_confidence": 0.2, "passes": 2, "reference_mode": "snap"},
    )
    with pytest.raises(bench.XRefineError, match="not a refine option"):
        bench.parse_variant("bad=nope=1")
    with pytest.raises(bench.XRefineError, match="expected NAME"):
        bench.parse_variant("justaname")
