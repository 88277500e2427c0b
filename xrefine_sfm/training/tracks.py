"""Training samples from a reconstruction of real photos: its tracks, labelled by their bundle-adjusted depth.

For an ordered pair of registered images (1, 2), every track seen in both that passes ``TrackRule`` gives a
reference (its detection in image 1) and a member (its detection in image 2). The label of the member is
where the reference's physical point appears in image 2: the reference's ray (the camera's own distortion
model undone) at the depth of the track's bundle-adjusted point, projected into image 2. The reference
itself is not moved to the point's projection: the second-only head keeps the reference fixed and must align
the member with what the reference shows. Away from the references (the pixel centre of a reference, the
Jacobian's half-pixel steps) the depth is that of the nearest reference of the pair, so the correspondence is
a function of position and the synthetic caches' sample builder (``pairs.build_samples``) makes the samples
unchanged: members as detected (on the pixel grid with the pixel-centre target), and the label plus the
caches' Gaussian noise. The pair's essential matrix and pinhole intrinsics come along for the Sampson loss,
which needs poses only (it ignores the lens distortion of non-pinhole cameras).

Filters (``TrackRule``): a track must have enough observations, every observation a small reprojection error
(a track that BA cannot fit is no label), and a large enough triangulation angle (a point seen from nearly one
direction has a poorly known depth, and its labels move along the epipolar line with it).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial import cKDTree
from tqdm import tqdm

from .. import XRefineError
from ..network.images import load_image
from .pairs import Correspondence, MemberRule, SampleCounts, ViewPair, build_samples, in_bounds, to_gray_u8
from .samples import SampleSet
from .scenes import essential_matrix

SOURCE = "real"  # the kind names of these samples: real-sift, real-detected


@dataclass(frozen=True)
class TrackRule:
    """Which tracks of a reconstruction label samples."""

    min_track_length: int = 3
    max_reprojection_px: float = 1.0  # every observation of the track
    min_triangulation_deg: float = 2.0  # the largest angle between two of the track's viewing rays

    def __post_init__(self) -> None:
        if self.min_track_length < 2:
            raise XRefineError(f"--min-track-length {self.min_track_length}: a track has at least 2 views")
        if not self.max_reprojection_px > 0:
            raise XRefineError(f"--max-reprojection {self.max_reprojection_px}: must be positive (px)")
        if not self.min_triangulation_deg >= 0:
            raise XRefineError(f"--min-triangulation-angle {self.min_triangulation_deg}: must be >= 0 (deg)")


@dataclass
class View:
    """A registered image: its camera, pose (x_cam = R x_world + t) and gray pixels."""

    name: str
    camera: pycolmap.Camera
    R: np.ndarray
    t: np.ndarray
    gray: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def size(self) -> tuple[int, int]:
        return self.camera.width, self.camera.height

    def intrinsics(self) -> np.ndarray:
        K = self.camera.calibration_matrix()
        return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def track_angle_deg(xyz: np.ndarray, centres: np.ndarray) -> float:
    """The largest angle between two rays from the camera centres to the point."""
    rays = xyz - centres
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cosine = np.clip(rays @ rays.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cosine.min())))


def good_tracks(
    model: pycolmap.Reconstruction, centres: dict[int, np.ndarray], rule: TrackRule
) -> tuple[dict[int, list[tuple[int, int]]], dict[str, int]]:
    """point3D id -> [(image id, point2D index)] of the tracks that pass ``rule``, and why the others failed."""
    kept: dict[int, list[tuple[int, int]]] = {}
    dropped = {"track_length": 0, "reprojection": 0, "triangulation_angle": 0}
    for point_id, point in model.points3D.items():
        elements = [(e.image_id, e.point2D_idx) for e in point.track.elements]
        if len(elements) < rule.min_track_length:
            dropped["track_length"] += 1
            continue
        worst = 0.0
        for image_id, index in elements:
            image = model.images[image_id]
            projected = model.cameras[image.camera_id].img_from_cam(image.cam_from_world() * point.xyz)
            worst = max(worst, float(np.linalg.norm(projected - image.points2D[index].xy)))
        if worst > rule.max_reprojection_px:
            dropped["reprojection"] += 1
            continue
        angle = track_angle_deg(point.xyz, np.array([centres[image_id] for image_id, _ in elements]))
        if angle < rule.min_triangulation_deg:
            dropped["triangulation_angle"] += 1
            continue
        kept[point_id] = elements
    return kept, dropped


def ray_transfer(view1: View, view2: View, keypoints1: np.ndarray, depths1: np.ndarray) -> Correspondence:
    """Image-1 positions -> image 2 through the scene at the z-depth of the nearest of ``keypoints1``."""
    tree = cKDTree(keypoints1)
    R = view2.R @ view1.R.T
    t = view2.t - R @ view1.t

    def correspond(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        finite = np.isfinite(xy).all(axis=1)
        xy = np.where(finite[:, None], xy, 0.0)
        depth = depths1[tree.query(xy)[1]]
        rays = view1.camera.cam_from_img(xy)
        points2 = (np.column_stack([rays, np.ones(len(xy))]) * depth[:, None]) @ R.T + t
        projected = view2.camera.img_from_cam(points2, check_cheirality=False)
        valid = finite & np.isfinite(rays).all(axis=1) & (points2[:, 2] > 0)
        valid &= in_bounds(np.where(valid[:, None], projected, np.nan), view2.size)
        return np.where(valid[:, None], projected, np.nan), valid

    return correspond


def pair_view(
    view1: View,
    view2: View,
    keypoints1: np.ndarray,
    keypoints2: np.ndarray,
    depths1: np.ndarray,
    depths2: np.ndarray,
) -> ViewPair:
    """Two registered images and the observations of their shared tracks (row k of both is one track)."""
    R = view2.R @ view1.R.T
    return ViewPair(
        gray1=view1.gray,
        gray2=view2.gray,
        forward=ray_transfer(view1, view2, keypoints1, depths1),
        backward=ray_transfer(view2, view1, keypoints2, depths2),
        detections1=keypoints1,
        detections2=keypoints2,
        detection_matches=np.repeat(np.arange(len(keypoints1))[:, None], 2, axis=1),
        source=SOURCE,
        essential=essential_matrix(R, view2.t - R @ view1.t),
        intrinsics1=view1.intrinsics(),
        intrinsics2=view2.intrinsics(),
    )


def load_views(model: pycolmap.Reconstruction, image_dir: Path) -> dict[int, View]:
    """Every registered image with its pose and its pixels as ``refine`` reads them, in gray."""
    views = {}
    for image_id in sorted(model.reg_image_ids()):
        image = model.images[image_id]
        camera = model.cameras[image.camera_id]
        pose = image.cam_from_world()
        size = (camera.width, camera.height)
        views[image_id] = View(
            image.name,
            camera,
            np.asarray(pose.rotation.matrix(), np.float64),
            np.asarray(pose.translation, np.float64),
            to_gray_u8(load_image(image_dir / image.name, size, size)),
        )
    return views


def track_samples(
    model: pycolmap.Reconstruction,
    image_dir: Path,
    set_name: str,
    head: str,
    rule: TrackRule,
    counts: SampleCounts,
    members: MemberRule,
    seed: int = 0,
    quiet: bool = True,
) -> tuple[SampleSet, list[tuple[str, str]], dict]:
    """Samples of every ordered image pair with shared good tracks, the image names of each pair-table row,
    and counts of tracks kept and dropped (by filter)."""
    if counts.random:
        raise XRefineError("samples from photos have no random references (no depth away from the tracks)")
    views = load_views(model, image_dir)
    kept, dropped = good_tracks(model, {k: v.centre for k, v in views.items()}, rule)
    # image id -> {point3D id: (x, y, depth in that camera)}
    seen: dict[int, dict[int, tuple[float, float, float]]] = {image_id: {} for image_id in views}
    for point_id, elements in kept.items():
        xyz = model.points3D[point_id].xyz
        for image_id, index in elements:
            view = views[image_id]
            x, y = model.images[image_id].points2D[index].xy
            seen[image_id][point_id] = (float(x), float(y), float((view.R @ xyz + view.t)[2]))
    rng = np.random.default_rng([seed, zlib.crc32(set_name.encode()), 0 if head == "second" else 1])
    sets, names = [], []
    ids = sorted(views)
    bar = tqdm(total=len(ids) * (len(ids) - 1), desc=f"{set_name} samples", disable=quiet, leave=False)
    for id1 in ids:
        for id2 in ids:
            if id1 == id2:
                continue
            bar.update(1)
            shared = sorted(seen[id1].keys() & seen[id2].keys())
            if not shared:
                continue
            obs1 = np.array([seen[id1][p] for p in shared])
            obs2 = np.array([seen[id2][p] for p in shared])
            view = pair_view(views[id1], views[id2], obs1[:, :2], obs2[:, :2], obs1[:, 2], obs2[:, 2])
            sets.append(build_samples(view, head, rng, counts, members))
            names.append((views[id1].name, views[id2].name))
    bar.close()
    summary = {"tracks": model.num_points3D(), "tracks_kept": len(kept), "dropped": dropped}
    return SampleSet.concatenate(sets), names, summary
