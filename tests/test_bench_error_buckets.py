"""The error-bucket diagnosis (pipelines/bench_error_buckets.py): bucketing by hand, match and track errors
against keypoints placed at known offsets from the rendered truth, and a real run whose point counts must
add up to the runner's own evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval_eth3d.accuracy import PointLabel
from xrefine_sfm import XRefineError
from xrefine_sfm.synthetic import SceneGroundTruth


@pytest.fixture(scope="module")
def buckets(load_pipeline):
    return load_pipeline("bench_error_buckets")


@pytest.fixture(scope="module")
def truth(synthetic_scene_small):
    return SceneGroundTruth.load(synthetic_scene_small)


def test_buckets_are_half_open_with_an_open_top_and_a_no_truth_bucket(buckets):
    values = np.array([0.0, 0.99, 1.0, 2.5, 3.0, 8.0, 40.0, np.inf])
    assert buckets.bucket_index(values, [1, 3, 8]).tolist() == [0, 0, 1, 1, 2, 3, 3, 4]
    assert buckets.bucket_names([1, 3, 8]) == ["0-1 px", "1-3 px", "3-8 px", "8+ px"]

    before = np.array([0.5, 0.7, 1.5, 2.0, 9.0])
    after = {"none": before, "x": np.array([0.1, 1.3, 0.2, 0.9, 9.5])}
    table = buckets.match_table(before, after, [1, 3, 8])
    assert table["counts"] == [2, 2, 0, 1]
    assert table["before_median"][:2] == [pytest.approx(0.6), pytest.approx(1.75)]
    assert np.isnan(table["before_median"][2]) and table["all_before_median"] == pytest.approx(1.5)
    x = table["methods"]["x"]
    assert (
        x["bucket_median"][:2] == [pytest.approx(0.7), pytest.approx(0.55)] and x["bucket_median"][3] == 9.5
    )
    assert x["bucket_within_1px"][:2] == [0.5, 1.0] and np.isnan(x["bucket_within_1px"][2])
    assert x["within_1px"] == pytest.approx(3 / 5) and x["median"] == pytest.approx(0.9)

    A, I, U = PointLabel.ACCURATE, PointLabel.INACCURATE, PointLabel.UNOBSERVED
    labels = np.array([[A, A], [I, A], [U, U], [I, I], [A, A]], np.uint8)  # two tolerances
    points = buckets.point_table(np.array([0.5, 0.8, 0.2, 5.0, np.inf]), labels, [1, 3])
    assert points["points"] == [3, 0, 1, 1]  # 0-1, 1-3, 3+, no truth
    assert points["accurate"][0] == [1, 2] and points["observed"][0] == [2, 2]
    assert points["share_accurate"][0] == [0.5, 1.0] and points["share_accurate"][2] == [0.0, 0.0]
    assert all(np.isnan(points["share_accurate"][1]))
    assert points["total_accurate"] == [2, 3] and points["total_share_accurate"] == [0.5, 0.75]


def visible_in_all(truth, names, xy):
    """Pixels of names[0] whose truth is visible in every other view, and those correspondences."""
    keep, targets = np.ones(len(xy), bool), []
    for name in names[1:]:
        target, ok = truth.correspondences(names[0], xy, name)
        keep &= ok
        targets.append(target)
    return xy[keep], [t[keep] for t in targets]


def test_match_and_track_errors_recover_offsets_put_on_the_truth(buckets, truth):
    names = dict(zip((1, 2, 3), truth.image_names[:3]))
    grid = np.stack(np.meshgrid(np.arange(20, 460, 37.3), np.arange(20, 300, 29.1)), -1).reshape(-1, 2)
    xy1, (xy2, xy3) = visible_in_all(truth, list(names.values()), grid)
    assert len(xy1) >= 5
    offset = np.array([3.0, -4.0])  # 5 px
    raw = {1: xy1, 2: xy2.copy(), 3: xy3 + offset}
    raw[2][0] += [1.2, 0.0]  # one member of image 2 off by 1.2 px
    n = len(xy1)
    pairs = [
        (1, 2, np.stack([np.arange(n), np.arange(n)], 1)),
        (1, 3, np.stack([np.arange(n), np.arange(n)], 1)),
    ]
    errors, valid = buckets.match_errors(truth, names, pairs, raw)
    assert valid.all()
    np.testing.assert_allclose(errors[:n], [1.2] + [0.0] * (n - 1), atol=1e-4)
    np.testing.assert_allclose(errors[n:], 5.0, atol=1e-4)
    moved = {1: raw[1], 2: raw[2], 3: raw[3] - offset}  # "refined" third view: back on the truth
    after, _ = buckets.match_errors(truth, names, pairs, moved)
    np.testing.assert_allclose(after[n:], 0.0, atol=1e-4)
    hidden = {**raw, 1: raw[1] - 1000.0}  # the first keypoints outside their image: no truth
    errors, valid = buckets.match_errors(truth, names, pairs, hidden)
    assert not valid.any() and np.isinf(errors).all()

    tracks = [
        [(3, 1), (1, 1), (2, 1)],  # element order must not matter: 5 px from views 1 and 2 to view 3
        [(1, 0), (2, 0)],  # 1.2 px
        [(2, 2), (1, 2)],  # exact
        [(1, 3), (2, 3)],
    ]
    outside = {**raw, 1: raw[1].copy()}
    outside[1][3] = [-50.0, -50.0]  # outside the image: no truth
    worst = buckets.track_worst_errors(truth, names, outside, tracks)
    np.testing.assert_allclose(worst[:3], [5.0, 1.2, 0.0], atol=1e-3)
    assert worst[3] == np.inf


@pytest.mark.slow
def test_a_real_run_adds_up_to_the_runner_evaluation(buckets, load_pipeline, synthetic_scene_small, tmp_path):
    runner = load_pipeline("bench_weights_eth3d")
    scene_root = tmp_path / "scenes"
    scene_root.mkdir()
    (scene_root / "indoor_11").symlink_to(synthetic_scene_small)
    scenes = runner.render(scene_root, 11, 1, images=5, width=480, quiet=True)
    run = tmp_path / "run"
    runner.main(scenes, run, {"ours": "xrefine_small_second"}, None, quiet=True)

    out = tmp_path / "buckets"
    summary = buckets.main([run], scene_root, out, quiet=True)
    assert list(summary["points"]["methods"]) == ["none", "ours"]  # raw first
    matches = summary["matches"]
    raw, ours = matches["methods"]["none"], matches["methods"]["ours"]
    np.testing.assert_array_equal(raw["bucket_median"], matches["before_median"])  # raw = before
    assert raw["bucket_within_1px"][0] == 1.0 and raw["bucket_within_1px"][1] == 0.0
    assert sum(matches["counts"]) > 100
    assert ours["bucket_median"][1] < 0.8 * matches["before_median"][1]  # 1-2 px matches are pulled in
    for method in ("none", "ours"):
        evaluation = json.loads((run / "indoor_11" / "sift" / method / "results.json").read_text())[
            "evaluation"
        ]
        points = summary["points"]["methods"][method]
        assert points["total_points"] == evaluation["num_reconstruction_points"]
        assert points["total_accurate"] == list(evaluation["num_accurate"])
        assert sum(points["points"]) == points["total_points"]
    for name in ("buckets.json", "buckets.md", "buckets.png"):
        assert (out / name).stat().st_size > 0
    assert "| ours | " in (out / "buckets.md").read_text()

    with pytest.raises(XRefineError, match=r"indoor_11/sift: no run of mine \(found: none, ours\)"):
        buckets.main([run], scene_root, out, methods=["none", "mine"], quiet=True)
    with pytest.raises(XRefineError, match=r"no <scene>/xfeat/matches.db"):
        buckets.main([run], scene_root, out, features="xfeat", quiet=True)
    with pytest.raises(XRefineError, match=r"is .* a synthetic scene"):
        buckets.main([run], tmp_path, out, quiet=True)
