"""pipelines/bench_fusion.py's track consistency error, on a rendered scene whose geometry we control: keypoints
placed at the exact projections of surface points, then one of them moved by a known amount."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from xrefine_sfm.refinement.tracks import Tracks
from xrefine_sfm.synthetic import SceneGroundTruth

SHIFT = np.array([0.7, -0.4])  # px, the one keypoint moved off its truth


@pytest.fixture(scope="module")
def bench_fusion(load_pipeline):
    pipelines = str(Path(__file__).resolve().parents[1] / "pipelines")
    sys.path.insert(0, pipelines)  # bench_fusion imports bench_accuracy, its neighbour
    try:
        yield load_pipeline("bench_fusion")
    finally:
        sys.path.remove(pipelines)


def exact_tracks(gt: SceneGroundTruth, names: list[str]):
    """Surface points seen from the first view at 6 px spacing, projected into every view: tracks of 3 views
    (0, 1, 2) for even points, of 2 (0, 1) for odd ones, where each projection is valid in all three."""
    camera = gt.camera(names[0])
    grid = np.stack(
        np.meshgrid(np.arange(20, camera.width - 20, 6.0), np.arange(20, camera.height - 20, 6.0))
    )
    points, valid = gt.unproject(names[0], grid.reshape(2, -1).T)
    for name in names[1:3]:
        xy, _ = gt.correspondences(names[0], grid.reshape(2, -1).T, name)
        valid &= np.isfinite(xy).all(axis=1)
    points = points[valid][:40]
    keypoints = {i + 1: gt.project(name, points)[0] for i, name in enumerate(names[:3])}
    image_id, keypoint, label = [], [], []
    for p in range(len(points)):
        views = (1, 2, 3) if p % 2 == 0 else (1, 2)
        image_id += views
        keypoint += [p] * len(views)
        label += [p] * len(views)
    tracks = Tracks.from_labels(
        image_id=np.array(image_id),
        keypoint=np.array(keypoint),
        label=np.array(label),
        degree=np.ones(len(label)),
    )
    return tracks, keypoints, len(points)


def test_pair_errors_are_zero_at_the_truth_and_the_shift_where_one_keypoint_moved(
    bench_fusion, synthetic_scene_small
):
    gt = SceneGroundTruth.load(synthetic_scene_small)
    names = gt.image_names
    tracks, keypoints, num = exact_tracks(gt, names)
    image_names = {i + 1: name for i, name in enumerate(names[:3])}
    errors, lengths = bench_fusion.pair_errors(gt, image_names, tracks, keypoints)
    assert len(errors) == (num + 1) // 2 * 6 + num // 2 * 2  # every ordered pair, all valid
    assert errors.max() < 1e-3
    assert sorted(np.unique(lengths).tolist()) == [2, 3] and (lengths == 3).sum() == (num + 1) // 2 * 6

    moved = {i: xy.copy() for i, xy in keypoints.items()}
    moved[2][0] += SHIFT  # view 2's keypoint of point 0, a track of 3
    errors, lengths = bench_fusion.pair_errors(gt, image_names, tracks, moved)
    off = np.flatnonzero(errors > 1e-3)
    assert len(off) == 4  # the four ordered pairs of that keypoint with the other two of its track
    assert np.sum(np.isclose(errors[off], np.hypot(*SHIFT), atol=1e-3)) == 2  # it is the pair's target
    assert (lengths[off] == 3).all()
    rows = bench_fusion.by_length(errors, lengths)
    assert set(rows) == {"2", "3"} and rows["2"]["p90"] < 1e-3
