"""On-the-fly augmentation of patch batches that keeps the targets exact.

- Dihedral transforms (the 8 rotations/reflections of the square) applied to *both* patches of a pair:
  the patch is symmetric about its centre pixel and the deltas are measured from that pixel's centre, so a
  transform A of the patches maps every delta d to A d and the local Jacobian J to A J A^-1.
- Brightness/contrast jitter per patch, which moves nothing.
"""

from __future__ import annotations

import numpy as np
import torch

FLIP_X = np.array([[-1.0, 0.0], [0.0, 1.0]])
FLIP_Y = np.array([[1.0, 0.0], [0.0, -1.0]])
SWAP = np.array([[0.0, 1.0], [1.0, 0.0]])
PATCH_KEYS = {"patch1", "patch2", "patch1_exact"}
# vectors in patch coordinates (the epipolar normals of ``batches.add_epipolar_normals`` turn with the deltas)
VECTOR_KEYS = {"gt1", "gt2", "gt2_exact", "offset1", "offset2", "epipolar_normal"}
GAIN_RANGE = (0.8, 1.25)
BIAS_RANGE = (-0.08, 0.08)


def dihedral_matrix(t: int) -> np.ndarray:
    """A for transform t in 0..7: bit 0 swaps x and y, bit 1 flips x, bit 2 flips y (in that order)."""
    A = np.eye(2)
    if t & 1:
        A = SWAP @ A
    if t & 2:
        A = FLIP_X @ A
    if t & 4:
        A = FLIP_Y @ A
    return A


def dihedral_patches(patches: torch.Tensor, t: int) -> torch.Tensor:
    """Apply transform t to [N, C, 11, 11] patches (rows are y, columns x)."""
    if t & 1:
        patches = patches.transpose(-1, -2)
    if t & 2:
        patches = patches.flip(-1)
    if t & 4:
        patches = patches.flip(-2)
    return patches


def random_dihedral(batch: dict[str, torch.Tensor], rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """Each sample gets its own random transform; patches, deltas and Jacobians follow it."""
    n = len(batch["patch1"])
    choice = rng.integers(0, 8, n)
    out = {k: v.clone() for k, v in batch.items()}
    for t in range(1, 8):
        idx = torch.from_numpy(np.flatnonzero(choice == t))
        if len(idx) == 0:
            continue
        A = torch.from_numpy(dihedral_matrix(t)).float()
        for key in PATCH_KEYS & batch.keys():
            out[key][idx] = dihedral_patches(batch[key][idx], t)
        for key in VECTOR_KEYS & batch.keys():
            out[key][idx] = batch[key][idx] @ A.T
        out["jacobian"][idx] = A @ batch["jacobian"][idx] @ A.T  # A^-1 = A^T for these
    return out


def photometric_jitter(patches: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """Random gain and bias per patch of [N, C, 11, 11] floats in [0, 1]."""
    n = len(patches)
    gain = torch.from_numpy(rng.uniform(*GAIN_RANGE, n)).float().view(n, 1, 1, 1)
    bias = torch.from_numpy(rng.uniform(*BIAS_RANGE, n)).float().view(n, 1, 1, 1)
    return (patches * gain + bias).clamp(0.0, 1.0)
