"""Occlusion pairs (training/layers.py): outlines, coverage and the targets on both layers, checked against
whole-pixel translations we construct, where every correspondence is known without the code."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_training_data import texture, translation

from xrefine_sfm.training.cache import CacheConfig, build_cache, recorded_config
from xrefine_sfm.training.layers import (
    BOUNDARY_MARGIN,
    OUTLINE_SPREAD,
    SUPERSAMPLE,
    coverage,
    layered_view_pair,
    random_layered_pair,
    random_shape,
    signed_distance,
)
from xrefine_sfm.training.pairs import SampleCounts, build_samples
from xrefine_sfm.training.samples import KINDS, load_shards

SIZE = (256, 192)
BACK_SHIFT = np.array([3.0, -2.0])  # whole pixels, view 1 -> view 2
FRONT_SHIFT = np.array([10.0, 1.0])  # the foreground moves 7 px right and 3 down against the background
SQUARE = np.array([[80.0, 60.0], [160.0, 60.0], [160.0, 130.0], [80.0, 130.0]])  # view-1 coordinates


def test_signed_distance_of_a_square_and_a_union():
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    points = np.array([[5.0, 5.0], [12.0, 5.0], [5.0, -3.0], [1.0, 4.0], [13.0, 14.0]])
    np.testing.assert_allclose(signed_distance(points, [square]), [5.0, -2.0, -3.0, 1.0, -5.0])
    # a second square beside the first: the union's outside distance is the nearer one's
    other = square + [20.0, 0.0]
    np.testing.assert_allclose(
        signed_distance(np.array([[15.0, 5.0], [25.0, 5.0]]), [square, other]), [-5.0, 5.0]
    )


def test_coverage_is_the_covered_share_of_each_pixel():
    # COLMAP pixel j covers [j, j + 1): an edge at x = 2.5 covers half of column 2, all of columns 3-6
    square = np.array([[2.5, 1.0], [7.0, 1.0], [7.0, 5.0], [2.5, 5.0]])
    alpha = coverage([square], (10, 8))
    np.testing.assert_allclose(alpha[2, [1, 2, 3, 6, 7]], [0.0, 0.5, 1.0, 1.0, 0.0])
    np.testing.assert_allclose(alpha[[0, 1, 4, 5], 4], [0.0, 1.0, 1.0, 0.0])
    # random overlapping stars and bars: the same as testing every sub-pixel centre of the image
    rng, size, s = np.random.default_rng(0), (120, 90), SUPERSAMPLE
    for _ in range(3):
        shapes = [random_shape(rng, size) for _ in range(6)]
        ys, xs = np.mgrid[0 : size[1] * s, 0 : size[0] * s]
        centres = (np.stack([xs.ravel(), ys.ravel()], axis=1) + 0.5) / s
        brute = (signed_distance(centres, shapes) > 0).reshape(size[1], s, size[0], s).mean(axis=(1, 3))
        np.testing.assert_array_equal(coverage(shapes, size), brute)


@pytest.fixture(scope="module")
def two_layers():
    back, front = texture(seed=1), texture(seed=2)
    view = layered_view_pair(
        back,
        (np.eye(3), translation(BACK_SHIFT)),
        front,
        (np.eye(3), translation(FRONT_SHIFT)),
        [SQUARE],
        SIZE,
    )
    return back, front, view


def test_views_show_the_background_with_the_foreground_in_front(two_layers):
    back, front, view = two_layers
    # view 1: the front photo inside the square, the background outside (whole-pixel outlines: no blending)
    np.testing.assert_array_equal(view.gray1[60:130, 80:160], front[60:130, 80:160])
    np.testing.assert_array_equal(view.gray1[:60, :], back[:60, :256])
    # view 2: the square moved by the front's shift and drawn over the moved background
    np.testing.assert_array_equal(view.gray2[61:131, 90:170], front[60:130, 80:160])
    np.testing.assert_array_equal(view.gray2[150:190, 3:], back[152:192, :253])


def test_correspondences_follow_the_layer_of_the_point(two_layers):
    _, _, view = two_layers
    points = np.array(
        [
            [120.5, 95.5],  # on the foreground
            [40.5, 40.5],  # background, seen in both views
            [165.5, 95.5],  # background right of the square: covered in view 2 (the square moves right 7 px)
            [80.4, 95.5],  # on the outline (within the margin)
            [80.0 - BOUNDARY_MARGIN - 0.1, 20.5],  # background just clear of the margin, above the square
        ]
    )
    dst, valid = view.forward(points)
    np.testing.assert_array_equal(valid, [True, True, False, False, True])
    np.testing.assert_allclose(dst[0], points[0] + FRONT_SHIFT)
    np.testing.assert_allclose(dst[[1, 4]], points[[1, 4]] + BACK_SHIFT)
    back_again, valid_back = view.backward(dst[valid])
    assert valid_back.all()
    np.testing.assert_allclose(back_again, points[valid], atol=1e-9)
    # the background under the square in view 2's coordinates is hidden in view 1: no way back
    _, hidden = view.backward(np.array([[170.5, 95.5]]))
    assert not hidden.any()


def test_samples_straddle_both_layers_and_keep_exact_targets(two_layers):
    _, _, view = two_layers
    s = build_samples(
        view, "second", np.random.default_rng(3), SampleCounts(random=2000, sift=200, detected=200)
    )
    anchor = s.base1.astype(np.float64)
    depth = signed_distance(anchor, [SQUARE])
    shift = np.where((depth > 0)[:, None], FRONT_SHIFT, BACK_SHIFT)
    np.testing.assert_allclose(s.base2 + s.gt2, anchor + shift, atol=1e-4)
    assert (np.abs(depth) > BOUNDARY_MARGIN).all()
    # random references lie along the outline, so most 11x11 patches show both layers
    random = s.kind == KINDS.index("photo-random")
    assert (np.abs(depth[random]) <= OUTLINE_SPREAD + 1).all()
    near = np.abs(depth) < 5.5
    assert near.sum() > 500 and (depth[near] > 0).sum() > 150 and (depth[near] < 0).sum() > 150


def test_random_layered_pairs_have_valid_targets_and_a_second_layer():
    view = random_layered_pair(np.random.default_rng(5))
    points = np.random.default_rng(6).uniform((0, 0), (512, 384), (5000, 2))
    dst, valid = view.forward(points)
    assert 0.5 < valid.mean() < 1.0  # some points hidden, on outlines or out of view
    back, valid_back = view.backward(dst[valid])
    np.testing.assert_allclose(back[valid_back], points[valid][valid_back], atol=1e-6)
    motion = dst[valid] - points[valid]
    # two motions: the background's homography and the foreground's, 2-16 px apart
    assert np.ptp(np.linalg.norm(motion - np.median(motion, axis=0), axis=1)) > 2.0


def test_layered_pairs_are_a_cache_setting(tmp_path):
    config = CacheConfig(train_scenes=0, val_scenes=0, photo_pairs=0, layered_pairs=2)
    shards = build_cache(tmp_path, "second", config)
    assert [p.name for p in shards["train"]] == ["layers_000.npz"]
    assert len(load_shards(shards["train"])) > 500
    assert recorded_config(tmp_path, "second") == config
    # caches recorded before the setting existed read as having none
    path = tmp_path / "old" / "samples" / "second" / "config.json"
    path.parent.mkdir(parents=True)
    old = CacheConfig(train_scenes=0, val_scenes=0, photo_pairs=0).todict()
    del old["layered_pairs"]
    path.write_text(json.dumps(old))
    assert recorded_config(tmp_path / "old", "second").layered_pairs == 0
