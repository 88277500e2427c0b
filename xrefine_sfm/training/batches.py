"""Turning cached samples into training batches: gather by index, uint8 -> [0, 1] floats, augment."""

from __future__ import annotations

import numpy as np
import torch

from .augment import photometric_jitter, random_dihedral
from .losses import epipolar_normals
from .samples import KINDS, SampleSet

PATCH_FIELDS = ("patch1", "patch2", "patch1_exact")
VECTOR_FIELDS = ("base1", "base2", "offset1", "offset2", "gt1", "gt2", "gt2_exact", "jacobian")


def gather(samples: SampleSet, index: np.ndarray) -> dict[str, torch.Tensor]:
    """Tensors of the samples at ``index``: patches [B, 1, 11, 11] in [0, 1], vectors float32, pose per sample."""
    batch = {
        name: torch.from_numpy(getattr(samples, name)[index]).unsqueeze(1).float().div_(255.0)
        for name in PATCH_FIELDS
    }
    for name in VECTOR_FIELDS:
        batch[name] = torch.from_numpy(getattr(samples, name)[index].astype(np.float32))
    pair = samples.pair[index]
    row = np.maximum(pair, 0)
    batch["has_pose"] = torch.from_numpy(pair >= 0)
    if len(samples.essential):
        batch["essential"] = torch.from_numpy(samples.essential[row])
        batch["intrinsics1"] = torch.from_numpy(samples.intrinsics1[row])
        batch["intrinsics2"] = torch.from_numpy(samples.intrinsics2[row])
    return batch


def resample_references(
    batch: dict[str, torch.Tensor], rng: np.random.Generator, fraction: float
) -> dict[str, torch.Tensor]:
    """For a random ``fraction`` of the samples, the reference patch cut exactly at the sub-pixel reference
    (as ``refine``'s resample mode cuts it) and, to match, the correspondence of that exact reference as the
    target: the network then also learns the bilinear patches it is given at inference."""
    chosen = torch.from_numpy(rng.random(len(batch["patch1"])) < fraction)
    batch["patch1"] = torch.where(chosen.view(-1, 1, 1, 1), batch["patch1_exact"], batch["patch1"])
    batch["gt2"] = torch.where(chosen.view(-1, 1), batch["gt2_exact"], batch["gt2"])
    return batch


def add_epipolar_normals(
    batch: dict[str, torch.Tensor], samples: SampleSet, index: np.ndarray, kinds: tuple[str, ...]
) -> dict[str, torch.Tensor]:
    """``epipolar_normal`` [B, 2]: for the posed samples of ``kinds``, the unit normal of the epipolar line of
    the sub-pixel reference in image 2 (the end-point loss then counts only the error across it); zeros for
    the others, whose whole error counts."""
    chosen = (
        torch.from_numpy(np.isin(samples.kind[index], [KINDS.index(k) for k in kinds])) & batch["has_pose"]
    )
    normals = torch.zeros_like(batch["gt2"])
    if chosen.any():
        normals[chosen] = epipolar_normals(
            (batch["base1"] + batch["offset1"])[chosen],
            batch["essential"][chosen],
            batch["intrinsics1"][chosen],
            batch["intrinsics2"][chosen],
        )
    batch["epipolar_normal"] = normals
    return batch


def training_batch(
    samples: SampleSet,
    index: np.ndarray,
    rng: np.random.Generator,
    dihedral: bool,
    jitter: bool,
    resampled: float = 0.0,
    epipolar_kinds: tuple[str, ...] = (),
) -> dict[str, torch.Tensor]:
    batch = gather(samples, index)
    if epipolar_kinds:  # before the dihedral transforms, which turn the normals with the deltas
        batch = add_epipolar_normals(batch, samples, index, epipolar_kinds)
    if resampled > 0:  # no random draw otherwise: runs without it stay as they were
        batch = resample_references(batch, rng, resampled)
    if dihedral:
        batch = random_dihedral(batch, rng)
    if jitter:
        batch["patch1"] = photometric_jitter(batch["patch1"], rng)
        batch["patch2"] = photometric_jitter(batch["patch2"], rng)
    return batch
