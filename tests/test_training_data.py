"""The training data's targets, checked against geometry we construct (translations, poses), not the code."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xrefine_sfm.training.augment import dihedral_matrix, dihedral_patches, random_dihedral
from xrefine_sfm.training.homography import view_pair_from_homographies, warp
from xrefine_sfm.training.keypoints import detect, gaussian_noise, nearest_detections
from xrefine_sfm.training.losses import sampson_loss
from xrefine_sfm.training.pairs import MEMBER_RULES, MemberRule, SampleCounts, build_samples
from xrefine_sfm.training.samples import KINDS, SampleSet
from xrefine_sfm.training.scenes import overlapping_pairs, scene_view_pair

SHIFT = np.array([3.0, -2.0])


def texture(h: int = 260, w: int = 340, seed: int = 0) -> np.ndarray:
    import cv2

    noise = np.random.default_rng(seed).uniform(0, 255, (h, w)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 1.5) * 3 - 255, 0, 255).astype(np.uint8)


def translation(t) -> np.ndarray:
    return np.array([[1.0, 0, t[0]], [0, 1, t[1]], [0, 0, 1]])


@pytest.fixture(scope="module")
def shifted_pair():
    """View 1 = the photo itself, view 2 = the photo moved by SHIFT (whole pixels)."""
    photo = texture()
    return photo, view_pair_from_homographies(photo, np.eye(3), translation(SHIFT), size=(256, 192))


def test_warp_follows_the_pixel_centre_convention():
    # A linear ramp in COLMAP coordinates, I(x, y) = 2x + 3y, moved by a sub-pixel amount: cubic interpolation
    # reproduces it exactly, so view 2 at pixel centre c must read I(c - t).
    h, w = 40, 50
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    ramp = (2 * xs + 3 * ys).astype(np.float32)
    t = np.array([0.5, -0.25])
    moved = warp(ramp, translation(t), (w, h))
    inner = (slice(10, h - 10), slice(10, w - 10))  # the zero border reaches a few pixels into the spline
    np.testing.assert_allclose(moved[inner], (2 * (xs - t[0]) + 3 * (ys - t[1]))[inner], atol=3e-3)


def test_translation_pair_images_and_targets(shifted_pair):
    photo, view = shifted_pair
    # The rendered views themselves: view2[y, x] = view1[y + 2, x - 3] (pure geometry).
    np.testing.assert_array_equal(view.gray1, photo[:192, :256])
    np.testing.assert_array_equal(view.gray2[:190, 3:], view.gray1[2:192, :253])
    s = build_samples(
        view, "second", np.random.default_rng(1), SampleCounts(random=300, sift=100, detected=200)
    )
    assert len(s) > 300 and set(np.unique(s.kind)) >= {KINDS.index("photo-random"), KINDS.index("photo-sift")}
    # The member must land on the correspondence of the reference's pixel centre ...
    np.testing.assert_allclose(s.base2 + s.gt2, s.base1 + SHIFT, atol=1e-4)
    np.testing.assert_array_equal(s.gt1, 0)
    # ... and gt2_exact on that of the sub-pixel reference.
    np.testing.assert_allclose(s.base2 + s.gt2_exact, s.base1 + s.offset1 + SHIFT, atol=1e-4)
    np.testing.assert_allclose(s.jacobian, np.broadcast_to(np.eye(2), s.jacobian.shape), atol=1e-6)
    # Noisy members: the reference and member bases stay pixel centres, |noise| < 5 px per axis.
    assert np.all(np.abs(s.base1 % 1 - 0.5) < 1e-6) and np.all(np.abs(s.gt2) < 5.5)
    # The patches are the pixels around trunc(kp) in each view (interior samples).
    interior = ((s.base2 > 6) & (s.base2 < [250, 186]) & (s.base1 > 6) & (s.base1 < [250, 186])).all(1)
    for i in np.flatnonzero(interior)[:50]:
        x, y = np.floor(s.base2[i]).astype(int)
        np.testing.assert_array_equal(s.patch2[i], view.gray2[y - 5 : y + 6, x - 5 : x + 6])
        x, y = np.floor(s.base1[i]).astype(int)
        np.testing.assert_array_equal(s.patch1[i], view.gray1[y - 5 : y + 6, x - 5 : x + 6])
    # Where the member pixel is the reference pixel moved by the shift, both patches show the same texture.
    same = np.flatnonzero(np.all(np.abs(s.base2 - s.base1 - SHIFT) < 1e-4, axis=1) & interior)
    assert len(same) > 5
    np.testing.assert_array_equal(s.patch1[same], s.patch2[same])


def test_translation_pair_two_view_midpoint(shifted_pair):
    _, view = shifted_pair
    s = build_samples(
        view, "two-view", np.random.default_rng(2), SampleCounts(random=300, sift=100, detected=100)
    )
    assert len(s) > 200
    g1, g2 = s.base1 + s.gt1, s.base2 + s.gt2
    np.testing.assert_allclose(g2 - g1, np.broadcast_to(SHIFT, g1.shape), atol=1e-4)  # they correspond
    # and meet half way between the pixel centre in view 1 and the one in view 2 moved back.
    np.testing.assert_allclose(g1, 0.5 * (s.base1 + s.base2 - SHIFT), atol=1e-4)
    assert np.abs(s.offset1).max() <= 0.5 and np.abs(s.gt1).max() > 1.0  # both keypoints were perturbed


def test_scene_targets_satisfy_the_epipolar_geometry(synthetic_scene_small):
    from xrefine_sfm.synthetic import SceneGroundTruth

    gt = SceneGroundTruth.load(synthetic_scene_small)
    src, dst, _ = max(overlapping_pairs(gt), key=lambda p: p[2])
    view = scene_view_pair(gt, src, dst, {}, {})
    s = build_samples(
        view, "second", np.random.default_rng(3), SampleCounts(random=400, sift=200, detected=400)
    )
    assert len(s) > 300 and s.pair.min() == 0
    # Independent epipolar geometry from the two camera poses: x2^T E x1 = 0 in normalised coordinates.
    (R1, t1), (R2, t2) = gt.cam_from_world(src), gt.cam_from_world(dst)
    R, t = R2 @ R1.T, t2 - R2 @ R1.T @ t1
    E = np.cross(np.eye(3), t) @ R  # row i of np.cross(I, t) is e_i x t, i.e. the matrix is [t]x
    c1, c2 = gt.camera(src), gt.camera(dst)

    def normalised(xy, cam):
        return np.stack([(xy[:, 0] - cam.cx) / cam.fx, (xy[:, 1] - cam.cy) / cam.fy, np.ones(len(xy))], 1)

    x1, x2 = normalised(s.base1 + s.gt1, c1), normalised(s.base2 + s.gt2, c2)
    residual = np.abs(np.einsum("ni,ij,nj->n", x2, E, x1)) / np.linalg.norm((E @ x1.T)[:2], axis=0)
    assert np.median(residual) * c2.fx < 1e-3 and residual.max() * c2.fx < 0.05  # px from the epipolar line

    # The stored pose makes the Sampson loss vanish at the truth and not at the noisy members.
    def as_t(a):
        return torch.from_numpy(np.asarray(a, np.float64))

    args = (as_t(s.essential[s.pair]), as_t(s.intrinsics1[s.pair]), as_t(s.intrinsics2[s.pair]))
    assert sampson_loss(as_t(s.base1 + s.gt1), as_t(s.base2 + s.gt2), *args).item() < 1e-4
    noisy = s.kind == KINDS.index("scene-random")
    assert (
        sampson_loss(as_t(s.base1 + s.gt1)[noisy], as_t(s.base2)[noisy], *(a[noisy] for a in args)).item()
        > 0.2
    )
    # The Jacobian predicts the correspondence of a nearby point.
    d = np.array([0.3, -0.2])
    moved, valid = gt.correspondences(src, (s.base1 + d)[:200], dst)
    predicted = (s.base2 + s.gt2)[:200] + s.jacobian[:200] @ d
    assert np.median(np.linalg.norm(moved[valid] - predicted[valid], axis=1)) < 0.01


def detected_member_errors(gt, src: str, dst: str, view, rule: MemberRule) -> tuple[np.ndarray, np.ndarray]:
    """(members, distance of each member to the true match of its sub-pixel reference) of detected samples."""
    s = build_samples(
        view, "second", np.random.default_rng(5), SampleCounts(random=0, sift=0, detected=600), rule
    )
    assert set(np.unique(s.kind)) == {KINDS.index("scene-detected")}
    reference, member = s.base1 + s.offset1, s.base2 + s.offset2
    truth, valid = gt.correspondences(src, reference, dst)
    assert valid.all()
    return reference, member, np.linalg.norm(member - truth, axis=1)


def test_detected_members_lie_within_the_detection_radius(synthetic_scene_small):
    """Real detections as members: their error is what refinement must undo, up to the radius we accept."""
    from xrefine_sfm.synthetic import SceneGroundTruth

    gt = SceneGroundTruth.load(synthetic_scene_small)
    src, dst, _ = max(overlapping_pairs(gt), key=lambda p: p[2])
    view = scene_view_pair(gt, src, dst, {}, {})
    error = {}
    for members in MEMBER_RULES:
        for radius in (2.5, 4.0):
            *_, error[members, radius] = detected_member_errors(
                gt, src, dst, view, MemberRule(members, radius)
            )
            assert error[members, radius].max() <= radius + 1e-4
        # The wider radius keeps every match of the narrower one (same draws) and adds those 2.5-4 px off.
        np.testing.assert_array_equal(
            np.sort(error[members, 4.0][error[members, 4.0] <= 2.5]), np.sort(error[members, 2.5])
        )
    # The nearest detection also pairs neighbouring features that no descriptor would match: many more errors
    # beyond 2.5 px than real matches have.
    far = {m: (error[m, 4.0] > 2.5).sum() for m in MEMBER_RULES}
    assert far["nearest"] >= 5 and far["nearest"] > 3 * far["matched"]
    with pytest.raises(ValueError, match="detected members 'closest': expected one of matched, nearest"):
        MemberRule("closest")


def test_xfeat_detector_makes_the_detected_members_xfeat_matches(synthetic_scene_small):
    """--detector xfeat: detected samples pair XFeat keypoints that XFeat's matcher pairs (mutual nearest
    neighbours, cosine similarity >= 0.82, brute force here), within the detection radius of the truth."""
    from xrefine_sfm import XRefineError
    from xrefine_sfm.synthetic import SceneGroundTruth

    gt = SceneGroundTruth.load(synthetic_scene_small)
    src, dst, _ = max(overlapping_pairs(gt), key=lambda p: p[2])
    detections: dict = {}
    view = scene_view_pair(gt, src, dst, {}, detections, detector="xfeat")
    (kp1, desc1), (kp2, desc2) = detections[src], detections[dst]
    assert desc1.shape[1] == 64  # XFeat's descriptors, not SIFT's 128
    reference, member, error = detected_member_errors(gt, src, dst, view, MemberRule(detector="xfeat"))
    assert len(reference) > 100 and error.max() <= 4.0 + 1e-4
    similarity = desc1.astype(np.float64) @ desc2.T.astype(np.float64)
    for r, m in zip(reference, member):
        (i,), (j,) = np.flatnonzero(np.all(kp1 == r, axis=1)), np.flatnonzero(np.all(kp2 == m, axis=1))
        assert (
            similarity[i].argmax() == j and similarity[:, j].argmax() == i and similarity[i, j] >= 0.82 - 1e-6
        )
    with pytest.raises(XRefineError, match="--detector superpoint: expected one of sift, xfeat"):
        MemberRule(detector="superpoint")


def test_member_noise_sets_how_far_noisy_members_start(synthetic_scene_small):
    """--member-noise: the random and SIFT samples' members lie N(0, sigma) per axis from the exact truth,
    truncated at the patch radius (5 px) as ``gaussian_noise`` redraws."""
    from scipy.stats import truncnorm

    from xrefine_sfm import XRefineError
    from xrefine_sfm.synthetic import SceneGroundTruth

    gt = SceneGroundTruth.load(synthetic_scene_small)
    src, dst, _ = max(overlapping_pairs(gt), key=lambda p: p[2])
    view = scene_view_pair(gt, src, dst, {}, {})
    for sigma in (1.5, 2.5):
        s = build_samples(
            view,
            "second",
            np.random.default_rng(2),
            SampleCounts(random=600, sift=300, detected=0),
            MemberRule(noise=sigma),
        )
        member, truth = s.base2 + s.offset2, s.base2 + s.gt2_exact  # truth: the exact reference's match
        expected = truncnorm(-5.0 / sigma, 5.0 / sigma, scale=sigma).std()  # 1.47 and 2.20 px
        assert len(s) > 500 and abs((member - truth).std() - expected) < 0.05 * expected
    with pytest.raises(XRefineError, match=r"--member-noise 0.0: must be a positive standard deviation"):
        MemberRule(noise=0.0)


def test_matched_members_are_mutual_descriptor_matches(synthetic_scene_small):
    """``matched`` members are the detections a SIFT matcher pairs with the reference (brute force here)."""
    from xrefine_sfm.synthetic import SceneGroundTruth

    gt = SceneGroundTruth.load(synthetic_scene_small)
    src, dst, _ = max(overlapping_pairs(gt), key=lambda p: p[2])
    detections: dict = {}
    view = scene_view_pair(gt, src, dst, {}, detections)
    reference, member, _ = detected_member_errors(gt, src, dst, view, MemberRule("matched", 4.0))
    (kp1, desc1), (kp2, desc2) = detections[src], detections[dst]
    similarity = desc1.astype(np.float64) @ desc2.T.astype(np.float64)
    distance = np.sqrt(np.maximum(2 - 2 * similarity, 0))  # unit descriptors
    best2, best1 = distance.argmin(axis=1), distance.argmin(axis=0)
    second = np.sort(distance, axis=1)[:, 1]

    def is_match(i: int, j: int) -> bool:
        return best2[i] == j and best1[j] == i and distance[i, j] <= 0.8 * second[i] + 1e-6  # mutual + ratio

    assert len(reference) > 100
    for r, m in zip(reference, member):  # SIFT repeats a position for each orientation: any of them may match
        rows, cols = np.flatnonzero(np.all(kp1 == r, axis=1)), np.flatnonzero(np.all(kp2 == m, axis=1))
        assert any(is_match(i, j) for i in rows for j in cols)


def test_sift_keypoints_use_the_colmap_convention():
    h, w = 96, 128
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    for cx, cy in ((40.5, 50.5), (60.8, 40.3)):
        blob = 40 + 180 * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * 3.0**2))
        kp, desc = detect(np.clip(np.rint(blob), 0, 255).astype(np.uint8))
        assert desc.shape == (len(kp), 128)
        assert np.linalg.norm(kp - [cx, cy], axis=1).min() < 0.05


def test_gaussian_noise_and_nearest_detections():
    noise = gaussian_noise(np.random.default_rng(0), (200000, 2))
    assert abs(noise.std() - 1.5) < 0.02 and np.abs(noise).max() < 5.0 and abs(noise.mean()) < 0.01
    projected = np.array([[10.0, 10.0], [20.0, 20.0], [20.5, 20.0], [50.0, 50.0], [np.nan, 1.0]])
    detections = np.array([[11.0, 10.0], [20.2, 20.0], [80.0, 80.0]])
    # 0 -> 0; 1 and 2 both want detection 1, the nearer (1, at 0.2 px) wins; 3 has none within 2.5 px; NaN none.
    np.testing.assert_array_equal(nearest_detections(projected, detections, 2.5), [0, 1, -1, -1, -1])


def test_dihedral_transforms_move_patches_and_targets_together():
    for t in range(8):
        A = dihedral_matrix(t)
        patch = torch.zeros(1, 1, 11, 11)
        patch[0, 0, 5 + 1, 5 + 3] = 1.0  # bright pixel at offset (x, y) = (3, 1) from the centre
        moved = dihedral_patches(patch, t)
        y, x = np.argwhere(moved[0, 0].numpy() == 1.0)[0]
        np.testing.assert_array_equal([x - 5, y - 5], A @ [3, 1])
    n = 64
    rng = np.random.default_rng(0)
    offsets = rng.integers(-4, 5, (n, 2))
    patches = torch.zeros(n, 1, 11, 11)
    patches[torch.arange(n), 0, torch.from_numpy(5 + offsets[:, 1]), torch.from_numpy(5 + offsets[:, 0])] = (
        1.0
    )
    J = torch.from_numpy(rng.normal(size=(n, 2, 2))).float()
    d1 = torch.from_numpy(rng.normal(size=(n, 2))).float()
    vec = torch.from_numpy(offsets).float()
    batch = {
        "patch1": patches.clone(),
        "patch2": patches,
        "gt1": d1,
        "gt2": vec,
        "gt2_exact": vec,
        "offset1": d1,
        "offset2": d1,
        "jacobian": J,
    }
    out = random_dihedral(batch, np.random.default_rng(5))
    rows, cols = (
        out["patch2"][:, 0].flatten(1).argmax(1).div(11, rounding_mode="floor"),
        out["patch2"][:, 0].flatten(1).argmax(1) % 11,
    )
    np.testing.assert_array_equal(out["gt2"].numpy(), np.stack([cols - 5, rows - 5], 1))
    # Consistency of the Jacobian: a step A d1 in transformed view 1 maps to A (J d1) in transformed view 2.
    A = out["gt1"]  # transformed d1 = A d1
    lhs = torch.einsum("nij,nj->ni", out["jacobian"], A)
    rhs = torch.einsum("nij,nj->ni", J, d1)
    assert not torch.allclose(out["gt2"], vec)  # something was transformed
    np.testing.assert_allclose(lhs.norm(dim=1), rhs.norm(dim=1), rtol=1e-5)


def test_sample_set_round_trip_and_concatenation(tmp_path, shifted_pair):
    _, view = shifted_pair
    a = build_samples(view, "second", np.random.default_rng(0), SampleCounts(random=50, sift=0, detected=0))
    a.save(tmp_path / "a.npz")
    b = SampleSet.load(tmp_path / "a.npz")
    np.testing.assert_array_equal(a.patch2, b.patch2)
    np.testing.assert_array_equal(a.gt2, b.gt2)
    both = SampleSet.concatenate([b, b])
    assert len(both) == 2 * len(a) and np.all(both.pair == -1)


def test_exact_reference_patch_is_centred_on_the_sub_pixel_reference():
    """On a linear ramp I(x, y) = 10 + (x - 0.5) + 2 (y - 0.5) (integers at pixel centres; bilinear sampling
    reproduces it exactly), ``patch1_exact`` reads I at the sub-pixel reference + the patch grid, ``patch1``
    at the reference's pixel centre + the grid."""
    ramp = lambda x, y: 10 + (x - 0.5) + 2 * (y - 0.5)  # noqa: E731
    ys, xs = np.mgrid[0:80, 0:100] + 0.5
    view = view_pair_from_homographies(
        ramp(xs, ys).astype(np.uint8), np.eye(3), translation([1.0, 1.0]), size=(100, 80)
    )
    s = build_samples(view, "second", np.random.default_rng(3), SampleCounts(random=400, sift=0, detected=0))
    kp1 = s.base1 + s.offset1
    interior = ((kp1 > 15) & (kp1 < [85, 65])).all(1)  # away from the warp's zero border
    assert interior.sum() > 50 and (np.abs(s.offset1[interior]) > 0.05).any()  # sub-pixel references
    grid = np.arange(-5, 6)
    for i in np.flatnonzero(interior)[:40]:
        exact = ramp(kp1[i, 0] + grid[None, :], kp1[i, 1] + grid[:, None])
        pixel = ramp(s.base1[i, 0] + grid[None, :], s.base1[i, 1] + grid[:, None])
        assert np.abs(s.patch1_exact[i] - exact).max() <= 0.5 + 1e-4  # uint8 rounding only
        np.testing.assert_array_equal(s.patch1[i], pixel)
