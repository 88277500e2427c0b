"""The n-view path returns what the plain pairwise model returns for every (reference, member) pair."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xrefine_sfm.network.inference import InferenceOptions, refine_tracks
from xrefine_sfm.network.model import XRefineNet
from xrefine_sfm.network.patches import patches_to_tensor
from xrefine_sfm.network.weights import load_weights


def random_tracks(seed: int, num_tracks: int = 40, max_len: int = 9):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, max_len, num_tracks)
    member_track = np.repeat(np.arange(num_tracks), lengths)
    refs = rng.integers(0, 256, (num_tracks, 1, 11, 11), dtype=np.uint8)
    # Members resemble their reference (shifted + noise) so the attention is not degenerate.
    members = np.clip(
        np.roll(refs[member_track], 1, axis=-1).astype(int)
        + rng.integers(-20, 21, (len(member_track), 1, 11, 11)),
        0,
        255,
    ).astype(np.uint8)
    return refs, members, member_track


def pairwise(model, refs, members, member_track):
    dtype = next(model.parameters()).dtype
    with torch.inference_mode():
        _, d2 = model(patches_to_tensor(refs[member_track], dtype), patches_to_tensor(members, dtype))
    return d2.numpy()


@pytest.mark.parametrize("variant", ["small", "large"])
@pytest.mark.parametrize("batch_size", [7, 10_000])
def test_nview_equals_pairwise_random_weights(variant, batch_size):
    """In float64 the two computations agree to rounding, so any reuse error would show."""
    torch.manual_seed(0)
    model = XRefineNet(variant=variant, head="second").eval().double()
    for p in model.parameters():  # non-trivial positional encodings and biases
        torch.nn.init.normal_(p, std=0.2)
    refs, members, member_track = random_tracks(1)
    deltas, confidence = refine_tracks(
        model, refs, members, member_track, InferenceOptions(batch_size=batch_size)
    )
    expected = pairwise(model, refs, members, member_track)
    np.testing.assert_allclose(deltas, expected, atol=1e-5)  # deltas come back as float32
    assert np.abs(expected).max() > 0.1 and np.all((confidence >= 0) & (confidence <= 1))


@pytest.mark.parity
@pytest.mark.parametrize("key", ["small_aos", "large_aos"])
def test_nview_equals_pairwise_official(official_weights, key):
    model = load_weights(official_weights[key])
    refs, members, member_track = random_tracks(2, num_tracks=64, max_len=17)
    options = InferenceOptions(batch_size=100, precision="fp32")
    deltas, _ = refine_tracks(model, refs, members, member_track, options)
    np.testing.assert_allclose(deltas, pairwise(model, refs, members, member_track), atol=1e-5)
    assert np.abs(deltas).max() > 0.1  # the model really moved keypoints


@pytest.mark.parametrize(
    "key",
    [
        "shipped",
        pytest.param("small_aos", marks=pytest.mark.parity),
        pytest.param("large_aos", marks=pytest.mark.parity),
    ],
)
def test_bf16_encoder_stays_within_hundredths_of_a_pixel(request, key):
    """The low-precision path changes deltas by rounding only: median under 0.02 px, 99% under 0.1 px
    (measured on real image patches: 0.007 / 0.045 px small, 0.003 / 0.015 px large; on these random
    patches 0.005 / 0.021 px shipped, 0.007 / 0.037 px official small). The shipped default network is what
    ``--precision auto`` runs in bf16 on AMX CPUs; the official ones need the reference dir."""
    model = load_weights(
        request.getfixturevalue("default_weights")
        if key == "shipped"
        else request.getfixturevalue("official_weights")[key]
    )
    refs, members, member_track = random_tracks(3, num_tracks=64, max_len=17)
    exact, _ = refine_tracks(model, refs, members, member_track, InferenceOptions(precision="fp32"))
    low, _ = refine_tracks(model, refs, members, member_track, InferenceOptions(precision="bf16"))
    change = np.linalg.norm(low - exact, axis=1)
    assert 0 < np.median(change) < 0.02 and np.quantile(change, 0.99) < 0.1


def test_confidence_spans_flat_to_sharpest_attainable_score_map():
    """Scores are tanh-bounded: one cell at +1 and the rest at -1 is the sharpest map (confidence 1)."""
    from xrefine_sfm.network.model import RefinementOutput

    sharpest = torch.tensor([[1.0] + [-1.0] * 8]).softmax(-1)
    flat = torch.full((1, 9), 1 / 9)
    middle = torch.tensor([[0.5] + [-0.5] * 8]).softmax(-1)
    conf = RefinementOutput(delta=torch.zeros(3, 2), weights=torch.cat([flat, middle, sharpest])).confidence
    assert conf[0] == pytest.approx(0.0, abs=1e-6) and conf[2] == pytest.approx(1.0, abs=1e-5)
    assert 0.1 < conf[1] < 0.9
    assert XRefineNet("small").config.delta_scale == 5.0 and XRefineNet("large").config.delta_scale == 2.5
