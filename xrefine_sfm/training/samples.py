"""The training cache's unit: a set of patch-pair samples with exact targets, stored as ``.npz`` shards.

Per sample (all positions in COLMAP's pixel convention, all deltas in pixels):
- ``patch1``, ``patch2``: uint8 [11, 11] gray patches, cut at trunc(keypoint) exactly as at inference.
- ``patch1_exact``: the first patch cut by bilinear sampling centred exactly on the sub-pixel keypoint
  (rounded to uint8), as ``refine``'s default reference mode cuts references; its target is ``gt2_exact``.
- ``base1``, ``base2``: the pixel centres floor(kp) + 0.5 the network's deltas are added to.
- ``offset1``, ``offset2``: keypoint - base, the sub-pixel part the network cannot see.
- ``gt1``, ``gt2``: where the refined keypoints must go, as deltas from the bases (see ``pairs``).
- ``gt2_exact``: second-only head: correspondence of the *sub-pixel* reference; equals ``gt2`` otherwise.
- ``jacobian``: d(image-2 position)/d(image-1 position) at the ground truth (2x2), for consistency metrics.
- ``pair``: row of the pair table (essential matrix, intrinsics) or -1 where no pose exists (photo warps).
- ``kind``: index into ``KINDS`` (where the keypoints came from).
Gray is stored instead of RGB: the network converts to gray first anyway, and it is a third of the bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .. import XRefineError

# real-*: tracks of a reconstruction of real photos (``tracks``); new kinds go at the end (shards store indices)
KINDS = (
    "scene-random",
    "scene-sift",
    "scene-detected",
    "photo-random",
    "photo-sift",
    "photo-detected",
    "real-sift",
    "real-detected",
)
DETECTED_KINDS = ("scene-detected", "photo-detected", "real-detected")  # members that are real detections
REAL_KINDS = ("real-sift", "real-detected")  # labelled by a reconstruction's depth (``tracks``), not exact
PER_SAMPLE = (
    "patch1",
    "patch2",
    "patch1_exact",
    "base1",
    "base2",
    "offset1",
    "offset2",
    "gt1",
    "gt2",
    "gt2_exact",
    "jacobian",
    "pair",
    "kind",
)


@dataclass
class SampleSet:
    patch1: np.ndarray  # [N, 11, 11] uint8
    patch2: np.ndarray
    patch1_exact: np.ndarray  # [N, 11, 11] uint8
    base1: np.ndarray  # [N, 2] float32
    base2: np.ndarray
    offset1: np.ndarray
    offset2: np.ndarray
    gt1: np.ndarray
    gt2: np.ndarray
    gt2_exact: np.ndarray
    jacobian: np.ndarray  # [N, 2, 2] float32
    pair: np.ndarray  # [N] int32
    kind: np.ndarray  # [N] uint8
    essential: np.ndarray  # [P, 3, 3] float64: x2^T E x1 = 0 in normalised camera coordinates
    intrinsics1: np.ndarray  # [P, 4] float64 (fx, fy, cx, cy)
    intrinsics2: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    def subset(self, index: np.ndarray) -> SampleSet:
        """The samples at ``index`` (the pair table is kept whole)."""
        return SampleSet(
            **{
                f.name: (getattr(self, f.name)[index] if f.name in PER_SAMPLE else getattr(self, f.name))
                for f in fields(self)
            }
        )

    def save(self, path: Path) -> None:
        """Write atomically, so an interrupted build never leaves a truncated shard behind."""
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **{f.name: getattr(self, f.name) for f in fields(self)})
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> SampleSet:
        with np.load(path) as data:
            return cls(**{f.name: data[f.name] for f in fields(cls)})

    @classmethod
    def concatenate(cls, sets: list[SampleSet]) -> SampleSet:
        """One set from many, renumbering each set's pair table rows."""
        if not sets:
            return empty()
        offset, pairs = 0, []
        for s in sets:
            pairs.append(np.where(s.pair >= 0, s.pair + offset, -1).astype(np.int32))
            offset += len(s.essential)
        joined = {
            name: np.concatenate([getattr(s, name) for s in sets]) for name in PER_SAMPLE if name != "pair"
        }
        return cls(
            **joined,
            pair=np.concatenate(pairs),
            essential=np.concatenate([s.essential for s in sets]),
            intrinsics1=np.concatenate([s.intrinsics1 for s in sets]),
            intrinsics2=np.concatenate([s.intrinsics2 for s in sets]),
        )


def empty() -> SampleSet:
    vec = np.zeros((0, 2), np.float32)
    patches = np.zeros((0, 11, 11), np.uint8)
    return SampleSet(
        patch1=patches,
        patch2=patches,
        patch1_exact=patches,
        base1=vec,
        base2=vec,
        offset1=vec,
        offset2=vec,
        gt1=vec,
        gt2=vec,
        gt2_exact=vec,
        jacobian=np.zeros((0, 2, 2), np.float32),
        pair=np.zeros(0, np.int32),
        kind=np.zeros(0, np.uint8),
        essential=np.zeros((0, 3, 3)),
        intrinsics1=np.zeros((0, 4)),
        intrinsics2=np.zeros((0, 4)),
    )


def in_plane_rotation_deg(jacobian: np.ndarray) -> np.ndarray:
    """|angle| in [0, 180] deg of the rotation in [N, 2, 2] Jacobians (that of their closest similarity): how
    far the member's view is turned against the reference's in the image plane."""
    return np.degrees(
        np.abs(np.arctan2(jacobian[:, 1, 0] - jacobian[:, 0, 1], jacobian[:, 0, 0] + jacobian[:, 1, 1]))
    )


def without_turned_real(samples: SampleSet, max_rotation_deg: float) -> SampleSet:
    """``samples`` less the real-photo ones (``REAL_KINDS``) whose views are turned more than
    ``max_rotation_deg`` against each other in the image plane. The network sees both patches upright, so a
    turned real pair teaches rotation rather than real texture; the synthetic samples are all kept."""
    real = np.isin(samples.kind, [KINDS.index(k) for k in REAL_KINDS])
    turned = in_plane_rotation_deg(samples.jacobian.astype(np.float64)) > max_rotation_deg
    return samples.subset(np.flatnonzero(~(real & turned)))


def load_shards(paths: list[Path]) -> SampleSet:
    return SampleSet.concatenate([SampleSet.load(p) for p in paths])


def mix(base: SampleSet, extras: list[SampleSet], share: float | None, seed: int = 0) -> SampleSet:
    """``base`` and ``extras`` as one set, the extras drawn down (seeded, without repeats) to ``share`` of
    the result, so that a large extra cache (e.g. real photos) does not outweigh the synthetic samples;
    ``share`` None keeps every sample. A share the extras cannot fill keeps them all."""
    extra = SampleSet.concatenate(extras)
    if share is not None:
        if not 0.0 <= share < 1.0:
            raise XRefineError(f"extra share must be in [0, 1), got {share}")
        wanted = round(share / (1.0 - share) * len(base))
        if wanted < len(extra):
            keep = np.random.default_rng(seed).permutation(len(extra))[:wanted]
            extra = extra.subset(np.sort(keep))
    return SampleSet.concatenate([base, extra])
