"""pipelines/bench_gates.py: the gating rules on constructed network outputs, and the forward-backward run of
the shipped weights on an image pair with a known sub-pixel shift."""

from __future__ import annotations

import cv2
import numpy as np
import pytest


@pytest.fixture(scope="module")
def bench_gates(load_pipeline):
    return load_pipeline("bench_gates")


def constructed_pass(bench_gates):
    """Five members starting at (10, 10): moves of 0.5, 1.2, 1.8, 3.0 and 0.3 px to the right, backward
    disagreements of 0.1, 0.45, 0.8, 0.1 and 0.0 px, patch similarities 0.95, 0.85, 0.3, 0.6 and 0.99, the
    last one pushed outside its image."""
    start = np.full((5, 2), 10.0)
    moves = np.array([0.5, 1.2, 1.8, 3.0, 0.3])
    back = np.c_[[0.1, 0.45, 0.8, 0.1, 0.0], np.zeros(5)]
    return bench_gates.Pass(
        start=start,
        placed=start + np.c_[moves, np.zeros(5)],
        inside=np.array([True, True, True, True, False]),
        confidence=np.array([0.9, 0.1, 0.5, 0.3, 0.9]),
        back=back,
        similarity=np.array([0.95, 0.85, 0.3, 0.6, 0.99]),
    )


def test_gates_keep_the_members_their_rule_distrusts(bench_gates):
    accepts = bench_gates.gate_accepts(constructed_pass(bench_gates), uncertainty=0.71)
    moved = {name: accept.tolist() for name, (_, accept) in accepts.items()}
    assert set(moved) == set(bench_gates.gate_names())
    assert moved["raw"] == [False] * 5
    assert moved["none"] == [True, True, True, True, False]
    assert moved["max_shift=1.5"] == [True, True, False, False, False]
    assert moved["min_confidence=0.4"] == [True, False, True, False, False]
    assert moved["fb=0.25"] == [True, False, False, True, False]
    assert moved["fb=0.5"] == [True, True, False, True, False]
    assert moved["scaled=1"] == [True, False, False, False, False]  # 0.71 px
    assert moved["scaled=1|fb=0.25"] == [True, False, False, True, False]
    assert moved["fb=0.5+max_shift=2"] == [True, True, False, False, False]
    assert moved["sym+similarity=0.5"] == [True, True, False, True, False]
    assert moved["sym+similarity=0.9"] == [True, False, False, False, False]


def test_symmetric_estimate_splits_the_two_directions(bench_gates):
    """A member placed e off the truth, whose swapped run moves the reference by e, lands e/2 off; the sym
    gates judge the shift of that estimate."""
    run = constructed_pass(bench_gates)
    sym = bench_gates.symmetric(run)
    np.testing.assert_allclose(sym - run.placed, -0.5 * run.back)
    proposed, accept = bench_gates.gate_accepts(run, uncertainty=0.71)["sym+max_shift=1"]
    np.testing.assert_allclose(proposed, sym)
    assert accept.tolist() == [True, True, False, False, False]  # 1.2 - 0.225 moves, 1.8 - 0.4 does not


def test_gated_positions_and_paired_change(bench_gates):
    run = constructed_pass(bench_gates)
    proposed, accept = bench_gates.gate_accepts(run, uncertainty=0.71)["max_shift=1"]
    end = bench_gates.gated_positions(run.start, proposed, accept)
    np.testing.assert_allclose(end[:, 0], [10.5, 10, 10, 10, 10])
    change, se = bench_gates.paired_change(np.array([1.0, 2.0, 3.0]), np.array([1.5, 2.5, 3.5]))
    assert change == pytest.approx(0.5) and se == pytest.approx(0.0)


def test_forward_backward_on_a_known_shift(bench_gates):
    """The member image is the reference image moved by (0.3, -0.4) px: refined members get closer to the
    truth than their pixel-grid starts, the swapped run agrees on true pairs and disagrees on unrelated ones."""
    from skimage.data import immunohistochemistry

    image = cv2.resize(immunohistochemistry(), (256, 256), interpolation=cv2.INTER_AREA)
    shift = np.array([0.3, -0.4])
    moved = cv2.warpAffine(
        image, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (256, 256), flags=cv2.INTER_CUBIC
    )
    rng = np.random.default_rng(0)
    ref = rng.uniform(20, 236, (200, 2))
    truth = ref + shift
    start = np.floor(truth) + 0.5
    model = bench_gates.load_weights(bench_gates.DEFAULT_WEIGHTS)
    options = bench_gates.InferenceOptions(threads=1)
    run = bench_gates.run_pairs(model, image, moved, ref, start, options)
    start_error = np.median(np.linalg.norm(start - truth, axis=1))
    placed_error = np.median(np.linalg.norm(run.placed - truth, axis=1))
    assert placed_error < 0.5 * start_error
    assert np.median(np.linalg.norm(bench_gates.symmetric(run) - truth, axis=1)) < placed_error
    unrelated = bench_gates.run_pairs(model, image, moved, ref, rng.uniform(20, 236, (200, 2)), options)
    agree, disagree = np.hypot(*run.back.T), np.hypot(*unrelated.back.T)
    assert np.median(agree) < 0.35
    assert np.mean(disagree > 0.5) > np.mean(agree > 0.5) + 0.3
