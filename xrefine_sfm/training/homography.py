"""Photo warps: two homographic views of a bundled scikit-image photograph, with exact correspondences.

Cheap extra variety next to the rendered scenes: other textures, rotations, scale changes and
photometric changes between the views. Homographies map COLMAP pixel coordinates (pixel centres at +0.5).
Views are resampled with cubic B-splines (scipy), which reproduce smooth content without moving it:
OpenCV's warps quantise positions to 1/32 px and its bicubic kernel (a = -0.75) shifts content by up to
~0.05 px at fractional offsets, a bias the targets would inherit.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from .keypoints import descriptor_matches, detect
from .pairs import Correspondence, ViewPair, in_bounds, to_gray_u8
from .photometric import PhotoChange, apply

# Photographs bundled inside the scikit-image wheel (no download needed); all public domain or CC0.
PHOTO_NAMES = (
    "astronaut",
    "brick",
    "camera",
    "chelsea",
    "coffee",
    "coins",
    "grass",
    "gravel",
    "hubble_deep_field",
    "rocket",
    "text",
    "page",
    "moon",
    "immunohistochemistry",
    "retina",
    "cell",
    "clock",
)
VIEW_SIZE = (512, 384)  # (width, height) of both views
PHOTO_MIN_SIDE = 600  # photos are resampled so their shorter side is at least this, times a random scale


@cache
def load_photo(name: str) -> np.ndarray:
    """A bundled photograph as gray uint8."""
    import skimage.data

    return to_gray_u8(np.asarray(getattr(skimage.data, name)()))


def apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:3]


def warp(image: np.ndarray, H: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The view ``H`` maps ``image`` to (size = (width, height)); outside the photo is black.

    Pixel (i, j) of the view shows the photo at H^-1 (j + 0.5, i + 0.5), i.e. at array index (y - 0.5, x - 0.5).
    """
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w]
    centres = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
    src = apply_homography(np.linalg.inv(H), centres)
    out = map_coordinates(
        image.astype(np.float32), [src[:, 1] - 0.5, src[:, 0] - 0.5], order=3, mode="constant", cval=0.0
    ).reshape(h, w)
    if image.dtype == np.uint8:
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)
    return out.astype(image.dtype)


def random_view(
    rng: np.random.Generator,
    centre: np.ndarray,
    angle: float,
    scale: float,
    size: tuple[int, int] = VIEW_SIZE,
) -> np.ndarray:
    """Photo -> view homography: the photo point ``centre`` lands mid-view, rotated, scaled, in perspective."""
    c, s = np.cos(angle), np.sin(angle)
    to_origin = np.array([[1.0, 0, -centre[0]], [0, 1, -centre[1]], [0, 0, 1]])
    similarity = np.array([[scale * c, -scale * s, 0], [scale * s, scale * c, 0], [0, 0, 1]])
    tilt = np.array([[1.0, 0, 0], [0, 1, 0], [*rng.uniform(-6e-4, 6e-4, 2), 1]])
    to_view = np.array([[1.0, 0, size[0] / 2], [0, 1, size[1] / 2], [0, 0, 1]])
    return to_view @ tilt @ similarity @ to_origin


def view_pair_from_homographies(
    photo: np.ndarray,
    H1: np.ndarray,
    H2: np.ndarray,
    size: tuple[int, int] = VIEW_SIZE,
    change1: PhotoChange | None = None,
    change2: PhotoChange | None = None,
    rng: np.random.Generator | None = None,
    detector: str = "sift",
) -> ViewPair:
    """Two views ``H1``/``H2`` of ``photo`` (gray uint8), with ``detector``'s keypoints and matches; a point is
    valid where it shows the photo in both."""
    rng = rng or np.random.default_rng(0)
    h, w = photo.shape
    views = []
    for H, change in ((H1, change1), (H2, change2)):
        view = warp(photo, H, size)
        views.append(apply(view, change, rng) if change else view)

    def mapping(H_src: np.ndarray, H_dst: np.ndarray):
        def correspond(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            xy = np.asarray(xy, np.float64)
            dst = apply_homography(H_dst @ np.linalg.inv(H_src), xy)
            valid = (
                in_bounds(xy, size)
                & in_bounds(apply_homography(np.linalg.inv(H_src), xy), (w, h))
                & in_bounds(dst, size)
            )
            return np.where(valid[:, None], dst, np.nan), valid

        return correspond

    return detected_view_pair(views[0], views[1], mapping(H1, H2), mapping(H2, H1), detector)


def detected_view_pair(
    gray1: np.ndarray,
    gray2: np.ndarray,
    forward: Correspondence,
    backward: Correspondence,
    detector: str,
    random_references: Callable[[np.random.Generator, int], np.ndarray] | None = None,
) -> ViewPair:
    """Two warped views with their exact correspondences, plus ``detector``'s keypoints and matches."""
    (detections1, descriptors1), (detections2, descriptors2) = (
        detect(gray1, detector),
        detect(gray2, detector),
    )
    return ViewPair(
        gray1=gray1,
        gray2=gray2,
        forward=forward,
        backward=backward,
        detections1=detections1,
        detections2=detections2,
        detection_matches=descriptor_matches(descriptors1, descriptors2, detector),
        source="photo",
        random_references=random_references,
    )


def random_photo(rng: np.random.Generator) -> np.ndarray:
    """A random bundled photo, resampled so its short side is 0.8-1.6x ``PHOTO_MIN_SIDE``."""
    photo = load_photo(PHOTO_NAMES[int(rng.integers(len(PHOTO_NAMES)))])
    zoom = PHOTO_MIN_SIDE / min(photo.shape) * float(rng.uniform(0.8, 1.6))
    return cv2.resize(
        photo, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_AREA if zoom < 1 else cv2.INTER_CUBIC
    )


def random_views(
    rng: np.random.Generator, size: tuple[int, int] = VIEW_SIZE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random photo (``random_photo``) and two random related views of it (H1, H2)."""
    photo = random_photo(rng)
    h, w = photo.shape
    centre = rng.uniform((0.35 * w, 0.35 * h), (0.65 * w, 0.65 * h))
    angle, scale = float(rng.uniform(-np.pi, np.pi)), float(np.exp(rng.uniform(np.log(0.8), np.log(1.25))))
    H1 = random_view(rng, centre, angle, scale, size)
    H2 = random_view(
        rng,
        centre + rng.normal(0, 20, 2),
        angle + float(rng.uniform(-0.5, 0.5)),
        scale * float(np.exp(rng.uniform(-0.3, 0.3))),
        size,
    )
    return photo, H1, H2


def random_photo_pair(
    rng: np.random.Generator, size: tuple[int, int] = VIEW_SIZE, detector: str = "sift"
) -> ViewPair:
    """A random photo seen in two random related views."""
    photo, H1, H2 = random_views(rng, size)
    return view_pair_from_homographies(
        photo, H1, H2, size, PhotoChange.sample(rng), PhotoChange.sample(rng), rng, detector
    )
