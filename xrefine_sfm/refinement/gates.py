"""The rules that keep a member where it was when the network's move is not to be trusted.

Measured on real photographs (``pipelines/bench_real.py``, ``pipelines/bench_gates.py``; docs/refinement.md):

- ``scale_change_ok``: a member detected at a very different scale from its reference sees other content in
  the same 11x11 pixels (the training views differ by at most about 1.35x in scale:
  training/homography.py), so its patch is cut at the reference's scale instead (``engine._patch_grids``).
  On the Sacre Coeur photos, members more than 2x finer than their reference ended 0.45 px worse on
  average on plain patches (held-out reprojection), while those within sqrt(2) improved.
- ``patch_similarity``: after refinement the member's patch should look like the reference's. Where it does
  not (an occlusion boundary, a textureless or specular patch, a large change of viewpoint), the network
  had nothing consistent to align: on the real stereo pair two thirds of the members whose refined patch
  correlated below 0.5 ended more than 0.5 px worse, against 3 % of those above 0.98.
- ``gate_members``: the confidence and shift limits, and the two above, for one set of placed members.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .refine_options import RefineOptions

FLAT_VARIANCE = 1e-6  # a patch (grey values in [0, 1]) with less variance than this per pixel is flat


def patch_similarity(reference: np.ndarray, member: np.ndarray) -> np.ndarray:
    """[M] zero-mean normalised cross-correlation of paired patches [M, C, H, W] (-1 .. 1).

    Invariant to gain and offset of the grey values, so a change of exposure between the views does not
    lower it. A flat patch (no texture to align) scores 0.
    """
    size = int(np.prod(reference.shape[1:]))
    a = reference.reshape(len(reference), size).astype(np.float64)
    b = member.reshape(len(member), size).astype(np.float64)
    a -= a.mean(axis=1, keepdims=True)
    b -= b.mean(axis=1, keepdims=True)
    energy = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    flat = energy <= FLAT_VARIANCE * a.shape[1]
    return np.where(flat, 0.0, (a * b).sum(axis=1) / np.where(flat, 1.0, energy))


def scale_change_ok(scale: np.ndarray, reference_scale: np.ndarray, max_change: float) -> np.ndarray:
    """[M] bool: the member's detection scale is within a factor ``max_change`` of its reference's (True
    where either scale is unknown, NaN, or ``max_change`` is 0: the check is off)."""
    if not max_change:
        return np.ones(len(scale), bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        change = np.abs(np.log(np.asarray(scale, np.float64) / np.asarray(reference_scale, np.float64)))
    return ~(change > np.log(max_change))  # NaN compares False: unknown scales pass


def gate_members(
    placed: np.ndarray,
    member_xy: np.ndarray,
    confidence: np.ndarray,
    options: RefineOptions,
    similarity: np.ndarray | None = None,
) -> np.ndarray:
    """[M] bool: the members allowed to move from ``member_xy`` to ``placed`` (working pixels): confidence
    at least ``min_confidence``, a shift of at most ``max_shift`` and, where the swapped run measured it,
    a patch similarity of at least ``min_similarity``."""
    accept = confidence >= options.min_confidence
    if options.max_shift is not None:
        accept &= np.hypot(*(placed - member_xy).T) <= options.max_shift
    if similarity is not None:
        accept &= similarity >= options.min_similarity
    return accept
