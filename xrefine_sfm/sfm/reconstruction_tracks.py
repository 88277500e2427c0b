"""Tracks from an existing reconstruction, and the reconstruction updated with the refined keypoints.

A COLMAP model's 3D points already say which keypoints show the same scene point, better than a database's
match graph (they passed triangulation and bundle adjustment). ``read_observations`` takes them from a model
whose 2D points are the database's keypoints (same image names, same order, as COLMAP writes them), and
checks that they are. ``refine.refine_database`` turns them into ``Tracks`` with ``RefineOptions.tracks_from``;
``refinement.along_reconstruction.main`` then writes the refined 2D points, optionally re-triangulated and
bundle-adjusted, to a new model.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pycolmap

from .. import XRefineError, logger
from ..colmap.database import DatabaseContents
from ..refinement.tracks import Tracks
from .triangulation import read_reconstruction

MATCH_TOLERANCE_PX = 1e-3  # model 2D point vs database keypoint: float32 keypoints written as float64


NORMAL_NEIGHBOURS = 16  # 3D points whose plane gives a point's surface normal (frontal references)
GEOMETRY_STRATEGIES = ("frontal", "highest-resolution")  # need the view geometry of every observation


@dataclass
class ModelObservations:
    """The observations of a model's 3D points, in database image ids; one entry per (3D point, image)."""

    image_id: np.ndarray  # [N] int64 database image id
    keypoint: np.ndarray  # [N] int64 keypoint index (= the model's point2D index)
    point3D_id: np.ndarray  # [N] int64
    error: np.ndarray  # [N] float64 reprojection error in pixels
    pixels_per_metre: (
        np.ndarray
    )  # [N] float64 focal length / depth of the point, full-resolution pixels (or NaN)
    cos_incidence: (
        np.ndarray
    )  # [N] float64 |cos| of the angle between viewing ray and surface normal (or NaN)

    @property
    def image_ids(self) -> set[int]:
        return set(self.image_id.tolist())

    def subset(self, index: np.ndarray) -> ModelObservations:
        return ModelObservations(*(getattr(self, f.name)[index] for f in fields(self)))

    def tracks(self, skipped: set[int], min_length: int) -> tuple[Tracks, ModelObservations]:
        """Tracks of the points over the images not in ``skipped``, and the observations in node order."""
        kept = self.subset(~np.isin(self.image_id, list(skipped)))
        tracks = Tracks.from_labels(
            kept.image_id, kept.keypoint, kept.point3D_id, np.zeros(len(kept.image_id), np.int64), min_length
        )
        tracks.degree = tracks.lengths[tracks.track] - 1  # every observation corresponds to all the others
        stride = (
            int(kept.keypoint.max(initial=0)) + 1
        )  # (image, keypoint) -> one integer; the pairs are unique
        key = kept.image_id * stride + kept.keypoint
        order = np.argsort(key)
        node = order[np.searchsorted(key[order], tracks.image_id.astype(np.int64) * stride + tracks.keypoint)]
        return tracks, kept.subset(node)

    def reference_cost(self, strategy: str, working_scale: np.ndarray) -> np.ndarray:
        """[N] cost of each observation as a reference under a model strategy (lower is better);
        ``working_scale`` [N] is each node's working / full resolution."""
        if strategy == "lowest-error":
            return self.error
        if strategy == "frontal":
            return -self.cos_incidence
        if strategy == "highest-resolution":
            return -self.pixels_per_metre * working_scale
        raise ValueError(f"{strategy!r} is not a model reference strategy")


def read_observations(
    model_dir: Path, contents: DatabaseContents, view_geometry: bool = True
) -> ModelObservations:
    """The observations of ``model_dir``'s 3D points, checked against the database's keypoints.

    Every 2D point of every registered image must be the database keypoint with the same index (within
    ``MATCH_TOLERANCE_PX``), found by image name; otherwise refining would move keypoints the model does not
    mean. A keypoint observed twice by one 3D point (possible after merges) keeps its lowest-error observation.
    Without ``view_geometry`` (needed only by ``GEOMETRY_STRATEGIES``) the normals are not estimated and the
    view geometry is NaN.
    """
    model_dir = Path(model_dir)
    model = read_reconstruction(model_dir)
    db_id = {im.name: im.image_id for im in contents.images}
    columns: list[list[np.ndarray]] = [[], [], [], []]
    for image in sorted(model.images.values(), key=lambda im: im.image_id):
        if not image.has_pose or image.num_points3D == 0:
            continue
        if image.name not in db_id:
            raise XRefineError(f"{model_dir}: image {image.name} of the model is not in the database")
        keypoints = contents.keypoints.get(db_id[image.name], np.zeros((0, 2), np.float32))
        xy = np.array([p.xy for p in image.points2D], np.float64).reshape(-1, 2)
        if len(xy) > len(keypoints):
            raise XRefineError(
                f"{model_dir}: image {image.name} has {len(xy)} 2D points but the database "
                f"{len(keypoints)} keypoints: the model was not made from this database"
            )
        distance = np.abs(xy - keypoints[: len(xy), :2].astype(np.float64)).max(axis=1, initial=0.0)
        if (distance > MATCH_TOLERANCE_PX).any():
            first = int(np.argmax(distance > MATCH_TOLERANCE_PX))
            raise XRefineError(
                f"{model_dir}: image {image.name}: 2D point {first} is {distance[first]:.3g} px from "
                "the database keypoint with that index: the model was not made from this database"
            )
        observed = np.array([k for k, p in enumerate(image.points2D) if p.has_point3D()], np.int64)
        point_ids = np.array([image.points2D[k].point3D_id for k in observed], np.int64)
        columns[0].append(np.full(len(observed), db_id[image.name], np.int64))
        columns[1].append(observed)
        columns[2].append(point_ids)
        columns[3].append(_reprojection_errors(model, image, xy[observed], point_ids))
    image_id, keypoint, point3D_id, error = (np.concatenate(c) if c else np.zeros(0) for c in columns)
    unique = _lowest_error_per_point_and_image(image_id.astype(np.int64), point3D_id.astype(np.int64), error)
    if len(unique) < len(image_id):
        logger.warning(
            "%s: %d observations repeat a 3D point in one image; the lowest-error one is kept",
            model_dir,
            len(image_id) - len(unique),
        )
    logger.info(
        "%s: %d observations of %d 3D points in %d images",
        model_dir,
        len(unique),
        len(np.unique(point3D_id)),
        len(np.unique(image_id)),
    )
    image_id, point3D_id = image_id[unique].astype(np.int64), point3D_id[unique].astype(np.int64)
    by_db_id = {db_id[im.name]: im for im in model.images.values() if im.name in db_id}
    resolution, incidence = (
        _view_geometry(model, by_db_id, image_id, point3D_id)
        if view_geometry
        else (np.full(len(image_id), np.nan), np.full(len(image_id), np.nan))
    )
    return ModelObservations(
        image_id,
        keypoint[unique].astype(np.int64),
        point3D_id,
        error[unique].astype(np.float64),
        resolution,
        incidence,
    )


def _reprojection_errors(
    model: pycolmap.Reconstruction, image: pycolmap.Image, xy: np.ndarray, point_ids: np.ndarray
) -> np.ndarray:
    """[K] pixel distance between ``xy`` and the projections of the 3D points ``point_ids`` into ``image``."""
    if not len(point_ids):
        return np.zeros(0)
    world = np.array([model.points3D[int(i)].xyz for i in point_ids])
    cam = (image.cam_from_world().matrix() @ np.c_[world, np.ones(len(world))].T).T
    projected = np.asarray(model.cameras[image.camera_id].img_from_cam(cam), np.float64)
    error = np.hypot(*(projected - xy).T)
    return np.where(cam[:, 2] > 0, error, np.inf)  # behind the camera: never a good reference


def _view_geometry(
    model: pycolmap.Reconstruction,
    images: dict[int, pycolmap.Image],
    image_id: np.ndarray,
    point3D_id: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per observation (``images`` by database id): focal length / depth (pixels per metre at the point) and
    |cos| of the angle between the viewing ray and the surface normal, estimated as the normal of the plane
    through the point's ``NORMAL_NEIGHBOURS`` nearest 3D points (unoriented, so the sign does not matter)."""
    if not len(point3D_id):
        return np.zeros(0), np.zeros(0)
    import open3d as o3d

    ids = np.array(sorted(model.points3D), np.int64)
    cloud = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.array([model.points3D[int(i)].xyz for i in ids]))
    )
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(NORMAL_NEIGHBOURS))
    row = np.searchsorted(ids, point3D_id)
    xyz, normal = np.asarray(cloud.points)[row], np.asarray(cloud.normals)[row]
    unique, view = np.unique(image_id, return_inverse=True)
    depth_row = np.array([images[int(i)].cam_from_world().matrix()[2] for i in unique])[view]
    centre = np.array([images[int(i)].projection_center() for i in unique])[view]
    focal = np.array([model.cameras[images[int(i)].camera_id].mean_focal_length() for i in unique])[view]
    depth = (depth_row[:, :3] * xyz).sum(axis=1) + depth_row[:, 3]
    ray = xyz - centre
    cos = np.abs((ray * normal).sum(axis=1)) / np.linalg.norm(ray, axis=1)
    return np.where(depth > 0, focal / np.maximum(depth, 1e-12), 0.0), cos


def _lowest_error_per_point_and_image(
    image_id: np.ndarray, point3D_id: np.ndarray, error: np.ndarray
) -> np.ndarray:
    """Indices keeping one observation per (3D point, image): the one with the lowest error."""
    order = np.lexsort((error, image_id, point3D_id))
    pair = np.c_[point3D_id[order], image_id[order]]
    first = np.r_[True, (pair[1:] != pair[:-1]).any(axis=1)] if len(order) else np.zeros(0, bool)
    return np.sort(order[first])


def update_points2D(model: pycolmap.Reconstruction, keypoints_by_name: dict[str, np.ndarray]) -> int:
    """Set every 2D point of the model to the keypoint with its index; returns how many 2D points moved."""
    moved = 0
    for image in model.images.values():
        keypoints = keypoints_by_name.get(image.name)
        if keypoints is None:
            continue
        for k, point in enumerate(image.points2D):
            new = keypoints[k, :2].astype(np.float64)
            if not np.array_equal(point.xy, new):
                point.xy = new
                moved += 1
    return moved


def retriangulate_tracks(model: pycolmap.Reconstruction) -> int:
    """Re-estimate every 3D point from its own observations (linear multi-view, poses as in the model);
    the tracks stay as they are. Points that cannot be triangulated are deleted; returns how many."""
    deleted = 0
    for point_id in list(model.point3D_ids()):
        elements = model.points3D[point_id].track.elements
        cams, rays = [], []
        for element in elements:
            image = model.images[element.image_id]
            xy = image.points2D[element.point2D_idx].xy
            cams.append(image.cam_from_world().matrix())
            rays.append(np.r_[model.cameras[image.camera_id].cam_from_img(xy[None])[0], 1.0])
        rays = np.array(rays)
        xyz = pycolmap.triangulate_multi_view_point(cams, rays / np.linalg.norm(rays, axis=1, keepdims=True))
        if xyz is None or not np.isfinite(xyz).all():
            model.delete_point3D(point_id)
            deleted += 1
            continue
        model.points3D[point_id].xyz = np.asarray(xyz, np.float64).ravel()
    model.update_point_3d_errors()
    return deleted


def bundle_adjust(model: pycolmap.Reconstruction, refine_poses: bool) -> None:
    """Bundle adjustment of the points, and of the poses when ``refine_poses`` (intrinsics stay fixed).

    With free poses the gauge is fixed by two cameras' poses, so the model stays in its (e.g. ground-truth)
    frame and scale, and camera positions can be compared with the input's.
    """
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = False
    options.refine_sensor_from_rig = False
    options.refine_rig_from_world = refine_poses
    options.print_summary = False
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in model.reg_image_ids():
        config.add_image(image_id)
    if refine_poses:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(options, config, model).solve()
    model.update_point_3d_errors()
