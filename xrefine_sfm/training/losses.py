"""Training losses, in pixels.

- ``endpoint_loss``: Charbonnier penalty of the distance between refined keypoint and ground truth; near
  L2 below ``eps`` (smooth optimum) and L1 above (robust to the occasional bad target, median-seeking).
- ``sampson_loss``: the paper's truncated epipolar objective for data that has only poses: the Sampson
  distance of the refined match in normalised camera coordinates, divided by the squared threshold
  (threshold / mean focal length) and capped at 1 (MSAC-like). It cannot see motion along the epipolar line.
- ``endpoint_loss`` with ``normals``: only the error's component across the epipolar line counts
  (``epipolar_normals``), measured from the label. For labels whose error lies along that line (real photos
  labelled by a track's bundle-adjusted depth), it is the pose-only signal of the Sampson loss, and taken
  relative to the label it keeps the lens distortion that a pinhole Sampson distance would teach (the
  labels of the aerial sets lie 1.6-2.7 px median off their pinhole epipolar lines).
"""

from __future__ import annotations

import torch

CHARBONNIER_EPS = 0.25  # px
SAMPSON_THRESHOLD = 1.5  # px


def charbonnier(distance: torch.Tensor, eps: float = CHARBONNIER_EPS) -> torch.Tensor:
    """sqrt(d^2 + eps^2) - eps, zero at d = 0."""
    return torch.sqrt(distance * distance + eps * eps) - eps


def endpoint_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    eps: float = CHARBONNIER_EPS,
    normals: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean Charbonnier end-point error of [N, 2] predictions against [N, 2] targets; where a row of
    ``normals`` [N, 2] holds a unit vector, only the error's component along it counts (rows of zeros: all)."""
    error = pred - target
    distance = torch.linalg.vector_norm(error, dim=-1)
    if normals is not None:
        across = normals.abs().sum(-1) > 0
        distance = torch.where(across, (error * normals).sum(-1).abs(), distance)
    return charbonnier(distance, eps).mean()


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


def epipolar_normals(
    points1: torch.Tensor, essential: torch.Tensor, intrinsics1: torch.Tensor, intrinsics2: torch.Tensor
) -> torch.Tensor:
    """Unit normals [N, 2], in image-2 pixels, of the epipolar lines of image-1 pixel points [N, 2] (pinhole;
    lens distortion turns a line's direction by far less than it moves the line)."""
    line = torch.einsum("nij,nj->ni", essential.double(), normalise(points1.double(), intrinsics1.double()))
    # a x + b y + c = 0 in normalised coordinates, x = (u - cx) / fx: the pixel normal is (a / fx, b / fy)
    normal = line[:, :2] / intrinsics2[:, :2].double()
    return (normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True).clamp_min(1e-300)).float()
