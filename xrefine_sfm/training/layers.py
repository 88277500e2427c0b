"""Occlusion pairs: foreground shapes over a photo warp that move against it between the two views.

Why: on real photographs refinement fails at depth discontinuities (the motorcycle stereo pair of
``pipelines/bench_real.py``: 77 % of its SIFT keypoints have 5 px or more of disparity inside their 11x11
patch, and most members made worse sit there), while the rendered rooms and facades and the single-plane
photo warps have almost none, so the network learned to align the patch's dominant texture. Here a patch
near an outline shows two textures that move apart by ``LAYER_SHIFT`` px; the target follows the layer of
the reference's pixel, and a background point hidden in the other view has no target (it is dropped, as an
occluded correspondence of a rendered scene is).

The shapes are polygons (stars, and thin bars like poles and railings): a homography keeps a polygon a
polygon, so each view's outline is exact, and it is drawn antialiased (``SUPERSAMPLE`` x ``SUPERSAMPLE``
coverage) as a camera would record it.
"""

from __future__ import annotations

import cv2
import numpy as np

from .homography import (
    VIEW_SIZE,
    apply_homography,
    detected_view_pair,
    random_photo,
    random_view,
    random_views,
    warp,
)
from .pairs import ViewPair, in_bounds
from .photometric import PhotoChange, apply

LAYER_SHIFT = (2.0, 16.0)  # px: how far the foreground moves against the background between the views
SHAPES = (3, 8)  # foreground shapes per pair (inclusive range)
SUPERSAMPLE = 4
BOUNDARY_MARGIN = 1.0  # px: points this close to an outline lie on it (their pixel straddles both layers)
OUTLINE_SPREAD = 7.0  # px: random references lie this far from an outline at most (the patch's half-diagonal)
FOREGROUND_MIN_SIDE = 900  # px: the foreground photo covers the whole view whatever its rotation


def random_shape(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """Vertices [V, 2] of a star-shaped polygon or a thin bar somewhere in a view of ``size``."""
    centre = rng.uniform((0.0, 0.0), size)
    if rng.random() < 0.4:  # a bar: 60-300 px long, 4-24 px wide
        half_length, half_width = rng.uniform(30, 150), rng.uniform(2, 12)
        angle = rng.uniform(0, np.pi)
        along = np.array([np.cos(angle), np.sin(angle)])
        across = np.array([-along[1], along[0]])
        corners = [(1, 1), (-1, 1), (-1, -1), (1, -1)]
        return np.array([centre + a * half_length * along + b * half_width * across for a, b in corners])
    count = int(rng.integers(5, 10))
    angles = np.sort(rng.uniform(0, 2 * np.pi, count))
    radii = rng.uniform(20, 90) * rng.uniform(0.45, 1.0, count)
    return centre + radii[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def signed_distance(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """Distance of each point [N, 2] to the outline of the union of ``polygons``: positive inside.

    Exact outside the union and inside a single polygon; where polygons overlap it is the largest depth
    into any one of them, which only matters within ``BOUNDARY_MARGIN``.
    """
    best = np.full(len(points), -np.inf)
    for polygon in polygons:
        a, b = polygon, np.roll(polygon, -1, axis=0)  # edges a -> b
        ab = b - a
        rel = points[:, None, :] - a[None]  # [N, V, 2]
        t = np.clip((rel * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
        distance = np.linalg.norm(rel - t[..., None] * ab, axis=-1).min(axis=1)
        # even-odd rule: edges that a ray to +x from the point crosses
        ya, yb = a[None, :, 1], b[None, :, 1]
        py = points[:, None, 1]
        straddles = (ya > py) != (yb > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[None, :, 0] + (py - ya) * ab[None, :, 0] / (yb - ya)
        inside_polygon = (straddles & (points[:, None, 0] < x_cross)).sum(axis=1) % 2 == 1
        best = np.maximum(best, np.where(inside_polygon, distance, -distance))
    return best


def near_outlines(rng: np.random.Generator, count: int, polygons: list[np.ndarray]) -> np.ndarray:
    """``count`` random points within ``OUTLINE_SPREAD`` px of the polygons' edges (uniform along their
    length and across), where patches straddle both layers; uniform points are what plain warps give."""
    starts = np.concatenate(polygons)
    edges = np.concatenate([np.roll(polygon, -1, axis=0) for polygon in polygons]) - starts
    lengths = np.linalg.norm(edges, axis=1)
    pick = rng.choice(len(edges), size=count, p=lengths / lengths.sum())
    normal = np.stack([-edges[pick, 1], edges[pick, 0]], axis=1) / lengths[pick, None]
    along, across = rng.uniform(0, 1, count), rng.uniform(-OUTLINE_SPREAD, OUTLINE_SPREAD, count)
    return starts[pick] + along[:, None] * edges[pick] + across[:, None] * normal


def coverage(polygons: list[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    """Antialiased mask [H, W] in [0, 1]: the share of each pixel's ``SUPERSAMPLE`` x ``SUPERSAMPLE``
    sub-pixel centres inside the polygons, by the same test as the correspondences. Only a band of pixels
    along the outlines is subsampled; cv2's filled polygons (off by at most a pixel there) give the rest."""
    w, h = size
    s = SUPERSAMPLE
    rough, outlines = np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8)
    for polygon in polygons:  # one at a time: cv2 fills overlaps of one call's polygons even-odd
        fixed = [np.rint((polygon - 0.5) * 16).astype(np.int32)]
        cv2.fillPoly(rough, fixed, 1, cv2.LINE_8, shift=4)
        cv2.polylines(outlines, fixed, True, 1, 3, cv2.LINE_8, shift=4)  # also spikes thinner than a pixel
    kernel = np.ones((5, 5), np.uint8)
    band = np.flatnonzero((cv2.dilate(rough, kernel) != cv2.erode(rough, kernel)) | (outlines > 0))
    alpha = rough.astype(np.float32).ravel()
    sub = (np.stack(np.meshgrid(np.arange(s), np.arange(s)), axis=-1).reshape(-1, 2) + 0.5) / s
    corners = np.stack([band % w, band // w], axis=1).astype(np.float64)
    covered = signed_distance((corners[:, None] + sub[None]).reshape(-1, 2), polygons) > 0
    alpha[band] = covered.reshape(len(band), s * s).mean(axis=1)
    return alpha.reshape(h, w)


def foreground_photo(rng: np.random.Generator) -> np.ndarray:
    """A bundled photo as the occluders' texture (at the background's range of resolutions, mirrored out to
    cover the view whatever its rotation), sometimes blurred smooth, with its own brightness."""
    photo = random_photo(rng)
    pad = [max(0, (FOREGROUND_MIN_SIDE - side + 1) // 2) for side in photo.shape]
    photo = cv2.copyMakeBorder(photo, pad[0], pad[0], pad[1], pad[1], cv2.BORDER_REFLECT).astype(np.float32)
    if rng.random() < 0.3:  # smooth surfaces occlude too
        photo = cv2.GaussianBlur(photo, (0, 0), float(rng.uniform(1.5, 4.0)))
    return np.clip(photo * float(rng.uniform(0.75, 1.33)), 0, 255).astype(np.uint8)


def foreground_motion(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    """View-2 motion of the foreground relative to the background's: a parallax shift of ``LAYER_SHIFT`` px
    in any direction and a slight scale change about ``centre``."""
    shift = rng.uniform(*LAYER_SHIFT)
    angle = rng.uniform(0, 2 * np.pi)
    scale = float(np.exp(rng.uniform(-0.05, 0.05)))
    about = np.array([[scale, 0, (1 - scale) * centre[0]], [0, scale, (1 - scale) * centre[1]], [0, 0, 1]])
    return np.array([[1.0, 0, shift * np.cos(angle)], [0, 1, shift * np.sin(angle)], [0, 0, 1]]) @ about


def layered_view_pair(
    background: np.ndarray,
    back_views: tuple[np.ndarray, np.ndarray],
    front: np.ndarray,
    front_views: tuple[np.ndarray, np.ndarray],
    shapes1: list[np.ndarray],
    size: tuple[int, int] = VIEW_SIZE,
    changes: tuple[PhotoChange, PhotoChange] | None = None,
    rng: np.random.Generator | None = None,
    detector: str = "sift",
) -> ViewPair:
    """Two views of ``background`` (photo -> view homographies ``back_views``) with the polygons ``shapes1``
    (view-1 coordinates) cut out of ``front`` (homographies ``front_views``) in front; exact correspondences
    on both layers, points on an outline or hidden in the other view invalid. Random references are drawn
    near the outlines."""
    rng = rng or np.random.default_rng(0)
    fh, fw = front.shape
    shapes = (shapes1, [apply_homography(front_views[1] @ np.linalg.inv(front_views[0]), s) for s in shapes1])
    views = []
    for k in range(2):
        alpha = coverage(shapes[k], size)
        seen = warp(background, back_views[k], size)
        mixed = alpha * warp(front, front_views[k], size) + (1 - alpha) * seen
        view = np.clip(np.rint(mixed), 0, 255).astype(np.uint8)
        views.append(apply(view, changes[k], rng) if changes else view)

    def mapping(src: int, dst: int):
        def correspond(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            xy = np.asarray(xy, np.float64)
            depth = signed_distance(xy, shapes[src])
            on_front, on_back = depth > BOUNDARY_MARGIN, depth < -BOUNDARY_MARGIN
            to_front = apply_homography(front_views[dst] @ np.linalg.inv(front_views[src]), xy)
            to_back = apply_homography(back_views[dst] @ np.linalg.inv(back_views[src]), xy)
            front_ok = in_bounds(apply_homography(np.linalg.inv(front_views[src]), xy), (fw, fh))
            back_on_photo = in_bounds(
                apply_homography(np.linalg.inv(back_views[src]), xy), background.shape[::-1]
            )
            back_ok = back_on_photo & (signed_distance(to_back, shapes[dst]) < -BOUNDARY_MARGIN)  # not hidden
            dst_xy = np.where(on_front[:, None], to_front, to_back)
            valid = (
                in_bounds(xy, size)
                & in_bounds(dst_xy, size)
                & np.where(on_front, front_ok, on_back & back_ok)
            )
            return np.where(valid[:, None], dst_xy, np.nan), valid

        return correspond

    def on_outlines(rng: np.random.Generator, count: int) -> np.ndarray:
        return near_outlines(rng, count, shapes1)

    return detected_view_pair(views[0], views[1], mapping(0, 1), mapping(1, 0), detector, on_outlines)


def random_layered_pair(
    rng: np.random.Generator, size: tuple[int, int] = VIEW_SIZE, detector: str = "sift"
) -> ViewPair:
    """A photo warp (``homography.random_views``) with foreground shapes of another photo in front, moving
    by a parallax of their own (``foreground_motion``)."""
    background, H1, H2 = random_views(rng, size)
    front = foreground_photo(rng)
    fh, fw = front.shape
    F1 = random_view(rng, np.array([fw / 2, fh / 2]), float(rng.uniform(-np.pi, np.pi)), 1.0, size)
    shapes1 = [random_shape(rng, size) for _ in range(int(rng.integers(SHAPES[0], SHAPES[1] + 1)))]
    F2 = foreground_motion(rng, np.mean(np.concatenate(shapes1), axis=0)) @ H2 @ np.linalg.inv(H1) @ F1
    changes = (PhotoChange.sample(rng), PhotoChange.sample(rng))
    return layered_view_pair(background, (H1, H2), front, (F1, F2), shapes1, size, changes, rng, detector)
