"""The per-source loss: real-photo samples under the epipolar loss, the others under the end-point loss.

The labels of real photos are the reference's ray at its track's bundle-adjusted depth, so a depth error moves
a label along the epipolar line only. Geometry here is two pinhole cameras we place ourselves: a depth error is
made by projecting the reference's ray at another depth.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xrefine_sfm import XRefineError
from xrefine_sfm.network.model import XRefineNet
from xrefine_sfm.training.init import initialise
from xrefine_sfm.training.losses import epipolar_normals
from xrefine_sfm.training.samples import KINDS, SampleSet
from xrefine_sfm.training.scenes import essential_matrix
from xrefine_sfm.training.trainer import TrainConfig, draw_batch, objective, train
from xrefine_sfm.training.validation import across_row

K = np.array([[800.0, 0, 320], [0, 780.0, 240], [0, 0, 1]])
ANGLE = np.radians(8.0)
R = np.array([[np.cos(ANGLE), 0, np.sin(ANGLE)], [0, 1, 0], [-np.sin(ANGLE), 0, np.cos(ANGLE)]])
T = np.array([-0.6, 0.1, 0.05])


def project(points: np.ndarray) -> np.ndarray:
    """Camera-1 points [N, 3] -> image-2 pixels [N, 2]."""
    cam2 = points @ R.T + T
    return (cam2[:, :2] / cam2[:, 2:]) * K.diagonal()[:2] + K[:2, 2]


def ray_points(pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Image-1 pixels [N, 2] at z-depths [N] -> camera-1 points."""
    rays = np.column_stack([(pixels - K[:2, 2]) / K.diagonal()[:2], np.ones(len(pixels))])
    return rays * depth[:, None]


def posed_samples(kinds: list[str], seed: int = 0) -> tuple[SampleSet, np.ndarray]:
    """Samples whose target is the reference's ray at depth 4-6 projected into image 2, and for each the image-2
    position of the same ray at a depth 30 % off (a track's depth error)."""
    rng = np.random.default_rng(seed)
    n = len(kinds)
    ref = rng.uniform([100, 80], [540, 400], (n, 2))
    depth = rng.uniform(4, 6, n)
    truth = project(ray_points(ref, depth))
    wrong_depth = project(ray_points(ref, 1.3 * depth))
    member = truth + rng.normal(0, 0.8, (n, 2))
    base1, base2 = np.floor(ref) + 0.5, np.floor(member) + 0.5
    vec = lambda a: a.astype(np.float32)  # noqa: E731
    samples = SampleSet(
        patch1=rng.integers(0, 256, (n, 11, 11), dtype=np.uint8),
        patch2=rng.integers(0, 256, (n, 11, 11), dtype=np.uint8),
        patch1_exact=rng.integers(0, 256, (n, 11, 11), dtype=np.uint8),
        base1=vec(base1),
        base2=vec(base2),
        offset1=vec(ref - base1),
        offset2=vec(member - base2),
        gt1=np.zeros((n, 2), np.float32),
        gt2=vec(truth - base2),
        gt2_exact=vec(truth - base2),
        jacobian=np.tile(np.eye(2, dtype=np.float32), (n, 1, 1)),
        pair=np.zeros(n, np.int32),
        kind=np.array([KINDS.index(k) for k in kinds], np.uint8),
        essential=essential_matrix(R, T)[None],
        intrinsics1=np.array([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]]),
        intrinsics2=np.array([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]]),
    )
    return samples, wrong_depth - truth


def moved(samples: SampleSet, shift: np.ndarray, where: np.ndarray) -> SampleSet:
    """The samples with the targets of ``where`` moved by ``shift``."""
    out = samples.subset(np.arange(len(samples)))
    out.gt2 = samples.gt2 + np.where(where[:, None], shift, 0).astype(np.float32)
    out.gt2_exact = samples.gt2_exact + np.where(where[:, None], shift, 0).astype(np.float32)
    return out


def loss_of(samples: SampleSet, config: TrainConfig, model: XRefineNet) -> float:
    batch = draw_batch(samples, np.arange(len(samples)), np.random.default_rng(7), config)
    with torch.no_grad():
        return objective(model, batch, config).item()


def test_epipolar_normals_cross_the_line_a_depth_error_moves_along():
    rng = np.random.default_rng(1)
    ref = rng.uniform([50, 50], [590, 430], (64, 2))
    near, far = project(ray_points(ref, np.full(64, 3.0))), project(ray_points(ref, np.full(64, 9.0)))
    along = (far - near) / np.linalg.norm(far - near, axis=1, keepdims=True)
    intrinsics = torch.tensor([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]]).double().expand(64, 4)
    normals = epipolar_normals(
        torch.from_numpy(ref),
        torch.from_numpy(essential_matrix(R, T)).expand(64, 3, 3),
        intrinsics,
        intrinsics,
    ).numpy()
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    assert np.abs((normals * along).sum(1)).max() < 1e-5  # perpendicular to where the depth moves the point


@pytest.mark.parametrize("augment", [False, True])
def test_epipolar_real_loss_ignores_depth_errors_of_real_labels_only(augment):
    kinds = ["real-detected", "real-sift", "scene-detected", "scene-sift"] * 16
    samples, depth_error = posed_samples(kinds)
    real = np.isin(samples.kind, [KINDS.index("real-detected"), KINDS.index("real-sift")])
    across = depth_error[:, ::-1] * np.array([1.0, -1.0])  # the same length, across the epipolar line
    torch.manual_seed(0)
    model = initialise(XRefineNet("small", "second"))
    epipolar = TrainConfig(real_loss="epipolar", augment=augment, resampled_references=0.5)
    epe = TrainConfig(augment=augment, resampled_references=0.5)
    base = loss_of(samples, epipolar, model)
    # real labels moved along the line (another depth): the epipolar loss does not see it, epe does
    assert loss_of(moved(samples, depth_error, real), epipolar, model) == pytest.approx(base, abs=1e-5)
    assert loss_of(moved(samples, depth_error, real), epe, model) > loss_of(samples, epe, model) + 1e-3
    # moved across the line, or synthetic labels moved along it: both count
    assert loss_of(moved(samples, across, real), epipolar, model) > base + 1e-3
    assert loss_of(moved(samples, depth_error, ~real), epipolar, model) > base + 1e-3


def test_epipolar_real_loss_equals_epe_without_real_samples():
    samples, _ = posed_samples(["scene-detected", "photo-detected"] * 32)
    samples.kind[-1] = KINDS.index("real-detected")  # one real sample, so the option is accepted
    torch.manual_seed(0)
    model = initialise(XRefineNet("small", "second"))
    synthetic = samples.subset(np.arange(len(samples) - 1))
    assert loss_of(synthetic, TrainConfig(real_loss="epipolar"), model) == pytest.approx(
        loss_of(synthetic, TrainConfig(), model), abs=1e-6
    )


@pytest.mark.parametrize(
    "config, message",
    [
        (TrainConfig(real_loss="sampson"), "--real-loss sampson: choose from epe, epipolar"),
        (TrainConfig(real_loss="epipolar", head="two-view"), "only for the second-only head"),
        (TrainConfig(real_loss="epipolar", loss="sampson"), "only for the second-only head with the epe"),
    ],
)
def test_bad_real_loss_settings_are_refused(config, message):
    with pytest.raises(XRefineError, match=message):
        config.validate()


def test_epipolar_real_loss_needs_real_samples(tmp_path):
    samples, _ = posed_samples(["scene-detected"] * 8)
    with pytest.raises(XRefineError, match="--real-loss epipolar: no posed samples from real photos"):
        train(TrainConfig(real_loss="epipolar", steps=1), samples, samples, tmp_path, quiet=True)


def test_validation_scores_the_error_across_the_epipolar_line_of_real_samples():
    samples, depth_error = posed_samples(["real-detected"] * 40 + ["scene-detected"] * 24)
    unit_across = depth_error[:, ::-1] * np.array([1.0, -1.0]) / np.linalg.norm(depth_error, axis=1)[:, None]
    off_by_depth = across_row(samples, samples.gt2_exact + depth_error)
    assert off_by_depth["across_after_median"] < 1e-4 and off_by_depth["across_after_p90"] < 1e-4
    off_across = across_row(samples, samples.gt2_exact + 0.7 * unit_across)
    assert off_across["across_after_median"] == pytest.approx(0.7, abs=1e-4)
    assert across_row(samples.subset(np.arange(40, 64)), samples.gt2_exact[40:]) == {}  # no real samples
