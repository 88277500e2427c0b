"""Mutual nearest-neighbour matching with Lowe's ratio test (SIFT, as the ETH3D protocol matches it) or a
minimum similarity (XFeat, as its own matcher does).

Descriptors are L2-normalised, so the squared distance is 2 - 2 * cosine similarity. A match i -> j is
kept when j is i's nearest neighbour and i is j's, the nearest squared distance is at most ``ratio**2``
times the second nearest (when ``ratio`` is given), and the similarity is at least ``min_similarity`` (when given).
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

RATIO_THRESHOLD = 0.8


@torch.inference_mode()
def match_mutual_nn(
    desc0: np.ndarray,
    desc1: np.ndarray,
    ratio: float | None = RATIO_THRESHOLD,
    min_similarity: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Matches [M, 2] (uint32 indices into desc0, desc1) and their similarity scores [M]."""
    if len(desc0) == 0 or len(desc1) == 0:
        return np.zeros((0, 2), np.uint32), np.zeros(0, np.float32)
    for desc in (
        desc0,
        desc1,
    ):  # raw SIFT rows (norm ~512) would make every squared distance 0 and pass any ratio
        norms = np.linalg.norm(desc, axis=1)
        if not np.allclose(norms, 1.0, atol=1e-3):
            raise ValueError(
                f"descriptors must be L2-normalised (row norms {norms.min():.3g}-{norms.max():.3g})"
            )
    d0, d1 = torch.from_numpy(desc0).float(), torch.from_numpy(desc1).float()
    sim = d0 @ d1.T
    k = 2 if (ratio is not None and len(desc1) > 1) else 1
    top_sim, top_idx = sim.topk(k, dim=1)
    nn01 = top_idx[:, 0]
    keep = torch.ones(len(desc0), dtype=torch.bool)
    if k == 2:
        dist = (2 - 2 * top_sim).clamp_min(0)
        keep &= dist[:, 0] <= ratio**2 * dist[:, 1]
    if min_similarity is not None:
        keep &= top_sim[:, 0] >= min_similarity
    nn10 = sim.argmax(dim=0)
    keep &= nn10[nn01] == torch.arange(len(desc0))
    idx0 = torch.nonzero(keep).squeeze(1)
    matches = torch.stack([idx0, nn01[idx0]], dim=1).numpy().astype(np.uint32)
    return matches, top_sim[idx0, 0].numpy().astype(np.float32)


def exhaustive_pairs(names: list[str]) -> list[tuple[str, str]]:
    """Every unordered pair of the sorted image list, as the ETH3D triangulation protocol uses."""
    return list(itertools.combinations(names, 2))
