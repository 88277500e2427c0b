"""Validation on held-out scenes: end-point errors before and after refinement, in pixels.

Rows (validation uses held-out scenes; photo-warp samples count the same way where present):
- ``pixel``: pixel-quantised keypoints (reference and member at pixel centres, member a real detection);
  the truth is the correspondence of the reference's pixel centre.
- ``sift``: the same detections at their sub-pixel positions; the truth is the correspondence of the
  sub-pixel reference. ``engine`` adds the reference's sub-pixel offset (times the Jacobian) to the member.
- ``gauss``: random and SIFT positions with Gaussian member noise (the paper's synthetic matches; 1.5 px
  unless the cache was built with another ``--member-noise``, so compare such rows within one cache).
- ``resampled`` (second-only head): the sift row's detections with the reference patch cut by bilinear
  sampling at the sub-pixel reference, as ``refine``'s default reference mode runs; truth as in ``sift``.
- ``across`` (second-only head, real photos with poses): the resampled row's error across the epipolar line
  only, the part of a depth-based label that its track's depth error cannot move.
Second-only head: distance of the member to its truth. Two-view head: *match* error, how far the refined
pair is from corresponding, |(x2 - g2) - J (x1 - g1)|, which needs no choice of where the pair should meet.
"""

from __future__ import annotations

import numpy as np
import torch

from ..network.model import XRefineNet
from .batches import gather
from .losses import epipolar_normals
from .samples import DETECTED_KINDS, KINDS, REAL_KINDS, SampleSet

ROWS = {
    "pixel": DETECTED_KINDS,
    "sift": DETECTED_KINDS,
    "gauss": ("scene-random", "scene-sift", "photo-random", "photo-sift", "real-sift"),
}
EVAL_BATCH = 4096


@torch.no_grad()
def predict(
    model: XRefineNet, samples: SampleSet, batch_size: int = EVAL_BATCH, first: str = "patch1"
) -> tuple[np.ndarray, np.ndarray]:
    """Deltas (d1, d2) [N, 2] of the model for every sample; ``first`` names the first patch's field."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    d1, d2 = [], []
    for start in range(0, len(samples), batch_size):
        batch = gather(samples, np.arange(start, min(start + batch_size, len(samples))))
        a, b = model(batch[first].to(device), batch["patch2"].to(device))
        d1.append(a.cpu().numpy())
        d2.append(b.cpu().numpy())
    model.train(was_training)
    if not d1:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(d1).astype(np.float64), np.concatenate(d2).astype(np.float64)


def match_error(samples: SampleSet, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """|(x2 - g2) - J (x1 - g1)| for positions given as deltas from the bases."""
    r1 = x1 - samples.gt1
    r2 = x2 - samples.gt2
    return np.linalg.norm(r2 - np.einsum("nij,nj->ni", samples.jacobian, r1), axis=1)


def errors(samples: SampleSet, head: str, d1: np.ndarray, d2: np.ndarray, row: str) -> dict[str, np.ndarray]:
    """Per-sample errors of one row: 'before', 'after' (and 'engine' for the sift row of the second-only head)."""
    zero = np.zeros_like(d2)
    if head == "two-view":
        if row == "pixel":
            return {"before": match_error(samples, zero, zero), "after": match_error(samples, d1, d2)}
        return {
            "before": match_error(samples, samples.offset1, samples.offset2),
            "after": match_error(samples, d1, d2),
        }
    if row == "pixel":
        return {
            "before": np.linalg.norm(samples.gt2, axis=1),
            "after": np.linalg.norm(d2 - samples.gt2, axis=1),
        }
    engine = d2 + np.einsum("nij,nj->ni", samples.jacobian, samples.offset1)
    return {
        "before": np.linalg.norm(samples.offset2 - samples.gt2_exact, axis=1),
        "after": np.linalg.norm(d2 - samples.gt2_exact, axis=1),
        "engine": np.linalg.norm(engine - samples.gt2_exact, axis=1),
    }


def across_row(samples: SampleSet, delta: np.ndarray) -> dict[str, float]:
    """``across``: the resampled row's error across the epipolar line, for the posed real-photo samples, whose
    labels a track's depth error moves along that line only; empty where there are none."""
    posed = np.flatnonzero(np.isin(samples.kind, [KINDS.index(k) for k in REAL_KINDS]) & (samples.pair >= 0))
    if not len(posed):
        return {}
    sub = samples.subset(posed)
    batch = gather(sub, np.arange(len(sub)))
    normals = epipolar_normals(
        batch["base1"] + batch["offset1"], batch["essential"], batch["intrinsics1"], batch["intrinsics2"]
    ).numpy()
    out = {}
    for stage, start in (("before", sub.offset2), ("after", delta[posed])):
        err = np.abs(((start - sub.gt2_exact) * normals).sum(1))
        out[f"across_{stage}_median"] = float(np.median(err))
        out[f"across_{stage}_p90"] = float(np.percentile(err, 90))
    return out


def summarise(model: XRefineNet, samples: SampleSet) -> dict[str, float]:
    """Flat dict ``<row>_<stage>_<median|p90>`` (px) plus ``score`` (lower is better, for model selection)."""
    d1, d2 = predict(model, samples)
    out: dict[str, float] = {}
    for row, kinds in ROWS.items():
        mask = np.isin(samples.kind, [KINDS.index(k) for k in kinds])
        if not mask.any():
            continue
        sub = samples.subset(np.flatnonzero(mask))
        for stage, err in errors(sub, model.head, d1[mask], d2[mask], row).items():
            out[f"{row}_{stage}_median"] = float(np.median(err))
            out[f"{row}_{stage}_p90"] = float(np.percentile(err, 90))
    detected = np.flatnonzero(np.isin(samples.kind, [KINDS.index(k) for k in ROWS["sift"]]))
    if model.head == "second" and len(detected):
        sub = samples.subset(detected)
        delta = predict(model, sub, first="patch1_exact")[1]
        err = np.linalg.norm(delta - sub.gt2_exact, axis=1)
        out["resampled_after_median"] = float(np.median(err))
        out["resampled_after_p90"] = float(np.percentile(err, 90))
        out.update(across_row(sub, delta))
    key = "pixel" if "pixel_after_median" in out else "gauss"
    out["score"] = 0.5 * (out[f"{key}_after_median"] + out[f"{key}_after_p90"])
    return out
