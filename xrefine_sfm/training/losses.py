"""Training losses, in pixels.

- ``endpoint_loss``: Charbonnier penalty of the distance between refined keypoint and ground truth; near
  L2 below ``eps`` (smooth optimum) and L1 above (robust to the occasional bad target, median-seeking).
- ``sampson_loss``: the paper's truncated epipolar objective for data that has only poses: the Sampson
  distance of the refined match in normalised camera coordinates, divided by the squared threshold
  (threshold / mean focal length) and capped at 1 (MSAC-like). It cannot see motion along the epipolar line.
"""

from __future__ import annotations

import torch

CHARBONNIER_EPS = 0.25  # px
SAMPSON_THRESHOLD = 1.5  # px


def charbonnier(distance: torch.Tensor, eps: float = CHARBONNIER_EPS) -> torch.Tensor:
    """sqrt(d^2 + eps^2) - eps, zero at d = 0."""
    return torch.sqrt(distance * distance + eps * eps) - eps


def endpoint_loss(pred: torch.Tensor, target: torch.Tensor, eps: float = CHARBONNIER_EPS) -> torch.Tensor:
    """Mean Charbonnier end-point error of [N, 2] predictions against [N, 2] targets."""
    return charbonnier(torch.linalg.vector_norm(pred - target, dim=-1), eps).mean()


def normalise(points: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Pixel points [N, 2] -> homogeneous normalised camera coordinates [N, 3]; intrinsics [N, 4] (fx, fy, cx, cy)."""
    x = (points[:, 0] - intrinsics[:, 2]) / intrinsics[:, 0]
    y = (points[:, 1] - intrinsics[:, 3]) / intrinsics[:, 1]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def sampson_distance(x1: torch.Tensor, x2: torch.Tensor, essential: torch.Tensor) -> torch.Tensor:
    """Squared Sampson distance of homogeneous normalised points x1, x2 [N, 3] under E [N, 3, 3] (x2^T E x1 = 0)."""
    Ex1 = torch.einsum("nij,nj->ni", essential, x1)
    Etx2 = torch.einsum("nji,nj->ni", essential, x2)
    numerator = (x2 * Ex1).sum(-1) ** 2
    denominator = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return numerator / denominator.clamp_min(1e-18)


def sampson_loss(
    points1: torch.Tensor,
    points2: torch.Tensor,
    essential: torch.Tensor,
    intrinsics1: torch.Tensor,
    intrinsics2: torch.Tensor,
    threshold: float = SAMPSON_THRESHOLD,
) -> torch.Tensor:
    """Mean truncated Sampson loss of refined pixel matches (points [N, 2], E [N, 3, 3], intrinsics [N, 4])."""
    # float64: the epipolar residual of a 1 px error is ~1e-3 of coordinates ~1, too close to float32 rounding.
    points1, points2, essential = points1.double(), points2.double(), essential.double()
    intrinsics1, intrinsics2 = intrinsics1.double(), intrinsics2.double()
    d = sampson_distance(normalise(points1, intrinsics1), normalise(points2, intrinsics2), essential)
    mean_focal = (intrinsics1[:, 0] + intrinsics1[:, 1] + intrinsics2[:, 0] + intrinsics2[:, 1]) / 4
    tau2 = (threshold / mean_focal) ** 2
    per_match = torch.where(d < tau2, d / tau2, torch.ones_like(d))
    return per_match.mean().float()
