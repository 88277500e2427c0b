"""From two views with exact correspondences to patch-pair samples: the definition of the training targets.

Only the integer pixels under the keypoints reach the network (patches at trunc(kp), deltas from
floor(kp) + 0.5), so every target is a function of those pixels alone and training sees no label noise:

- **second-only head** (the reference stays fixed): the target of the member is the true correspondence of
  the reference's *pixel centre* floor(ref) + 0.5. At inference the delta therefore aligns the member with
  that pixel centre; adding the reference's sub-pixel offset (times the local Jacobian, ~identity) aligns it
  with the sub-pixel reference. ``gt2_exact`` (correspondence of the sub-pixel reference) is stored too,
  for metrics and for training with the exact reference as the target instead (``--reference-target exact``).
- **two-view head** (both move): the targets are the two ends of the *midpoint correspondence*: g1 is the
  midpoint of the pixel centre in image 1 and the back-projection of the pixel centre in image 2, g2 its
  exact correspondence. The two refined keypoints then correspond exactly, and each moves half way, which
  is the best estimate when both keypoints are equally noisy.

Member keypoints are either the true correspondence plus Gaussian noise (the paper's 1.5 px per axis by
default; both keypoints for the two-view head) or a real detection, picked one of two ways (``MemberRule``):
- ``matched``: the detection its descriptor matches (mutual nearest neighbour filtered as the pipeline
  filters that detector: ratio test for SIFT, similarity for XFeat), as a real pipeline pairs them; it
  counts when it lies within the detection radius of the true correspondence.
- ``nearest``: the image-2 detection nearest the true correspondence (mutual, within the radius), which
  also pairs neighbouring features that no descriptor would match (the weights up to v3 were trained on these).
The detections are SIFT's unless ``MemberRule.detector`` names another detector of ``features.DETECTORS``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import XRefineError
from ..network.patches import extract_patches, extract_patches_bilinear
from ..sfm.features import DETECTORS
from .keypoints import NOISE_SIGMA, gaussian_noise, nearest_detections, quantise, random_positions
from .samples import KINDS, SampleSet

Correspondence = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # xy [N, 2] -> (xy [N, 2], valid [N])

JACOBIAN_STEP = 0.5  # px, central differences
MAX_TARGET = 6.0  # px per axis: beyond the network's reach (~3.4 px), such samples only add noise
# px: how far a detection may lie from the true correspondence to count as a match. COLMAP's RANSAC keeps
# matches up to 4 px off (its default max_error), so refinement meets such errors and must be trained on them.
DETECTION_RADIUS = 4.0
RGB_TO_GRAY = np.array([0.299, 0.587, 0.114])


@dataclass
class ViewPair:
    """Two gray uint8 views, their detections and exact correspondences in both directions."""

    gray1: np.ndarray
    gray2: np.ndarray
    forward: Correspondence  # view 1 -> view 2
    backward: Correspondence  # view 2 -> view 1
    detections1: np.ndarray  # [K, 2] detections (COLMAP convention)
    detections2: np.ndarray
    detection_matches: np.ndarray  # [M, 2] indices into detections1, detections2 of their descriptor matches
    source: str  # "scene", "photo" or "real" (tracks of a reconstruction, ``tracks``)
    # where the random reference keypoints are drawn, (rng, count) -> [count, 2]; None: uniform over view 1
    random_references: Callable[[np.random.Generator, int], np.ndarray] | None = None
    essential: np.ndarray | None = None  # 3x3, None for views without a pose (photo warps)
    intrinsics1: np.ndarray | None = None  # (fx, fy, cx, cy)
    intrinsics2: np.ndarray | None = None


@dataclass(frozen=True)
class SampleCounts:
    """Samples drawn per ordered view pair, by where the reference keypoints come from."""

    random: int = 512
    sift: int = 512
    detected: int = 1024


@dataclass(frozen=True)
class MemberRule:
    """How members are made (see the module docstring): which image-2 detection serves as the member of a
    ``detected`` sample, and how far the noisy members of the other samples stray from the truth."""

    members: str = "matched"  # one of MEMBER_RULES
    radius: float = DETECTION_RADIUS  # px from the true correspondence
    noise: float = NOISE_SIGMA  # px per axis, the Gaussian noise of random and sift samples
    # whose keypoints and descriptor matches the sift and detected samples use (features.DETECTORS); the kind
    # names stay "sift"/"detected" whichever it is, and the cache's config.json records it
    detector: str = "sift"

    def __post_init__(self) -> None:
        if self.members not in MEMBER_RULES:
            raise ValueError(f"detected members {self.members!r}: expected one of {', '.join(MEMBER_RULES)}")
        if self.detector not in DETECTORS:
            raise XRefineError(f"--detector {self.detector}: expected one of {', '.join(DETECTORS)}")
        if not self.noise > 0:
            raise XRefineError(f"--member-noise {self.noise}: must be a positive standard deviation (px)")


MEMBER_RULES = ("matched", "nearest")


def to_gray_u8(rgb: np.ndarray) -> np.ndarray:
    """The network's RGB->gray weights, rounded to uint8 for a compact cache."""
    if rgb.ndim == 2:
        return rgb
    return np.clip(np.rint(rgb[..., :3].astype(np.float64) @ RGB_TO_GRAY), 0, 255).astype(np.uint8)


def jacobian(
    forward: Correspondence, xy: np.ndarray, step: float = JACOBIAN_STEP
) -> tuple[np.ndarray, np.ndarray]:
    """Local 2x2 Jacobian of the correspondence at xy (central differences) and where it is defined."""
    cols, valid = [], np.ones(len(xy), bool)
    for axis in range(2):
        d = np.zeros(2)
        d[axis] = step
        plus, v1 = forward(xy + d)
        minus, v2 = forward(xy - d)
        valid &= v1 & v2
        cols.append((plus - minus) / (2 * step))
    return np.stack(cols, axis=-1), valid


def in_bounds(xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Finite and within [0, width) x [0, height)."""
    with np.errstate(invalid="ignore"):
        return (
            np.isfinite(xy).all(1)
            & (xy[:, 0] >= 0)
            & (xy[:, 0] < size[0])
            & (xy[:, 1] >= 0)
            & (xy[:, 1] < size[1])
        )


def inside(xy: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Within the image: there trunc equals floor, so the patch centre and the delta base agree."""
    h, w = image.shape[:2]
    return in_bounds(xy, (w, h))


def reference_keypoints(
    view: ViewPair, rng: np.random.Generator, counts: SampleCounts, rule: MemberRule
) -> list[tuple[str, np.ndarray, np.ndarray | None]]:
    """(kind name suffix, image-1 keypoints, their paired image-2 detections or None) per keypoint source."""
    h, w = view.gray1.shape[:2]
    if view.random_references is None:
        uniform = random_positions(rng, w, h, counts.random)
    else:
        uniform = view.random_references(rng, counts.random)
    sift = view.detections1[rng.permutation(len(view.detections1))[: counts.sift]]
    if rule.members == "matched":
        chosen = view.detection_matches[rng.permutation(len(view.detection_matches))[: counts.detected]]
        detected = view.detections1[chosen[:, 0]], view.detections2[chosen[:, 1]]
    else:
        detected = view.detections1[rng.permutation(len(view.detections1))[: counts.detected]], None
    return [("random", uniform, None), ("sift", sift, None), ("detected", *detected)]


def member_keypoints(
    view: ViewPair,
    kind: str,
    truth2: np.ndarray,
    rng: np.random.Generator,
    rule: MemberRule,
    paired: np.ndarray | None,
) -> np.ndarray:
    """Image-2 keypoints for true correspondences ``truth2``: noisy copies or detections (NaN: none)."""
    if kind != "detected":
        return truth2 + gaussian_noise(rng, truth2.shape, rule.noise)
    if paired is not None:
        near = np.linalg.norm(paired - truth2, axis=1) <= rule.radius  # False where the truth is NaN
        return np.where(near[:, None], paired, np.nan)
    if len(view.detections2) == 0:
        return np.full_like(truth2, np.nan)
    index = nearest_detections(truth2, view.detections2, rule.radius)
    return np.where((index >= 0)[:, None], view.detections2[np.maximum(index, 0)], np.nan)


def second_only_targets(
    view: ViewPair,
    kind: str,
    ref: np.ndarray,
    paired: np.ndarray | None,
    rng: np.random.Generator,
    rule: MemberRule,
) -> dict:
    anchor = quantise(ref)
    truth2, valid = view.forward(anchor)
    exact2, valid_exact = view.forward(ref)
    jac, valid_jac = jacobian(view.forward, anchor)
    member = member_keypoints(view, kind, exact2, rng, rule, paired)
    keep = valid & valid_exact & valid_jac & inside(member, view.gray2)
    base2 = quantise(member)
    return dict(
        keep=keep,
        kp1=ref,
        kp2=member,
        base1=anchor,
        base2=base2,
        gt1=np.zeros_like(ref),
        gt2=truth2 - base2,
        gt2_exact=exact2 - base2,
        jacobian=jac,
    )


def two_view_targets(
    view: ViewPair,
    kind: str,
    points: np.ndarray,
    paired: np.ndarray | None,
    rng: np.random.Generator,
    rule: MemberRule,
) -> dict:
    truth2, valid = view.forward(points)
    kp1 = points + gaussian_noise(rng, points.shape, rule.noise) if kind != "detected" else points
    kp2 = member_keypoints(view, kind, truth2, rng, rule, paired)
    keep = valid & inside(kp1, view.gray1) & inside(kp2, view.gray2)
    base1, base2 = quantise(kp1), quantise(kp2)
    back, valid_back = view.backward(np.where(keep[:, None], base2, 0.0))
    mid1 = 0.5 * (base1 + np.nan_to_num(back))
    mid2, valid_mid = view.forward(mid1)
    jac, valid_jac = jacobian(view.forward, mid1)
    keep &= valid_back & valid_mid & valid_jac
    return dict(
        keep=keep,
        kp1=kp1,
        kp2=kp2,
        base1=base1,
        base2=base2,
        gt1=mid1 - base1,
        gt2=mid2 - base2,
        gt2_exact=mid2 - base2,
        jacobian=jac,
    )


def build_samples(
    view: ViewPair,
    head: str,
    rng: np.random.Generator,
    counts: SampleCounts = SampleCounts(),
    rule: MemberRule = MemberRule(),
) -> SampleSet:
    """All samples of one ordered view pair for ``head`` ("second" or "two-view")."""
    has_pose = view.essential is not None
    parts = []
    for kind, ref, paired in reference_keypoints(view, rng, counts, rule):
        if len(ref) == 0:
            continue
        t = (second_only_targets if head == "second" else two_view_targets)(
            view, kind, ref, paired, rng, rule
        )
        keep = t["keep"] & (np.abs(t["gt2"]) <= MAX_TARGET).all(1) & (np.abs(t["gt1"]) <= MAX_TARGET).all(1)
        idx = np.flatnonzero(keep)
        if len(idx) == 0:
            continue
        f32 = {
            k: np.asarray(t[k][idx], np.float32)
            for k in ("base1", "base2", "gt1", "gt2", "gt2_exact", "jacobian")
        }
        parts.append(
            SampleSet(
                patch1=extract_patches(view.gray1, t["kp1"][idx])[:, 0],
                patch2=extract_patches(view.gray2, t["kp2"][idx])[:, 0],
                patch1_exact=np.rint(255 * extract_patches_bilinear(view.gray1, t["kp1"][idx])[:, 0]).astype(
                    np.uint8
                ),
                offset1=(t["kp1"][idx] - t["base1"][idx]).astype(np.float32),
                offset2=(t["kp2"][idx] - t["base2"][idx]).astype(np.float32),
                pair=np.full(len(idx), -1, np.int32),
                kind=np.full(len(idx), KINDS.index(f"{view.source}-{kind}"), np.uint8),
                essential=np.zeros((0, 3, 3)),
                intrinsics1=np.zeros((0, 4)),
                intrinsics2=np.zeros((0, 4)),
                **f32,
            )
        )
    joined = SampleSet.concatenate(parts)
    if has_pose:  # one pose for the whole view pair: row 0 of its pair table
        joined.pair[:] = 0
        joined.essential = view.essential[None].astype(np.float64)
        joined.intrinsics1 = np.asarray(view.intrinsics1, np.float64)[None]
        joined.intrinsics2 = np.asarray(view.intrinsics2, np.float64)[None]
    return joined
