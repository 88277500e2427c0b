"""SceneGroundTruth answers exact projection, back-projection and correspondence queries.

References are the COLMAP calibration (pycolmap), open3d ray casts against ground_truth/mesh.ply and the
rendered depth maps; triangulation is written out here.
"""

from __future__ import annotations

import re

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import open3d as o3d
import pycolmap
import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.synthetic import SceneGroundTruth

pytestmark = pytest.mark.renders  # every test here renders or loads a rendered scene


@pytest.fixture(scope="module", params=["indoor", "outdoor"])
def gt(request) -> SceneGroundTruth:
    fixture = "synthetic_scene_small" if request.param == "indoor" else "synthetic_scene_outdoor"
    return SceneGroundTruth.load(request.getfixturevalue(fixture))


def _random_pixels(gt: SceneGroundTruth, name: str, n: int, seed: int = 0) -> np.ndarray:
    camera = gt.camera(name)
    return np.random.default_rng(seed).uniform((0, 0), (camera.width, camera.height), (n, 2))


def _colmap_view(gt: SceneGroundTruth, name: str):
    image = next(im for im in gt.reconstruction.images.values() if im.name == name)
    rigid = image.cam_from_world()
    K = gt.reconstruction.cameras[image.camera_id].calibration_matrix()
    return K, rigid.rotation.matrix(), np.asarray(rigid.translation)


def test_image_names_are_in_image_id_order(gt):
    rec = pycolmap.Reconstruction(gt.scene_dir / "dslr_calibration_undistorted")
    assert gt.image_names == [rec.images[i].name for i in sorted(rec.images)]


def test_project_uses_the_colmap_pixel_convention(gt):
    name = gt.image_names[0]
    K, R, t = _colmap_view(gt, name)
    points = np.random.default_rng(1).normal(0, 2, (50, 3)) + gt.center(gt.image_names[1])
    xy, depth = gt.project(name, points)
    cam = points @ R.T + t
    pixels = cam @ K.T
    np.testing.assert_allclose(xy, pixels[:, :2] / pixels[:, 2:], rtol=0, atol=1e-9)
    np.testing.assert_allclose(depth, cam[:, 2], rtol=0, atol=1e-12)
    # The optical axis passes through the principal point, i.e. (W/2, H/2) is the image centre.
    on_axis = gt.center(name) + 3.0 * R[2]
    np.testing.assert_allclose(gt.project(name, on_axis[None])[0][0], K[:2, 2], atol=1e-9)


def test_unproject_then_project_returns_the_pixel(gt):
    for name in gt.image_names:
        xy = _random_pixels(gt, name, 2000)
        points, valid = gt.unproject(name, xy)
        assert valid.mean() > 0.5
        back, depth = gt.project(name, points[valid])
        assert np.max(np.abs(back - xy[valid])) < 1e-9 and depth.min() > 0


def test_unproject_meets_the_first_surface_of_the_ray(gt):
    mesh = o3d.io.read_triangle_mesh(str(gt.scene_dir / "ground_truth" / "mesh.ply"))
    raycasting = o3d.t.geometry.RaycastingScene()
    raycasting.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    name = gt.image_names[2]
    xy = _random_pixels(gt, name, 5000, seed=3)
    points, valid = gt.unproject(name, xy)
    center = gt.center(name)
    rays = np.concatenate([np.broadcast_to(center, points.shape), points - center], 1)[valid]
    t_hit = raycasting.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    np.testing.assert_allclose(t_hit, 1.0, atol=1e-5)


def test_unproject_at_pixel_centres_gives_the_depth_maps(gt):
    name = gt.image_names[1]
    depth_map = gt.depth_map(name)
    rng = np.random.default_rng(2)
    v, u = rng.integers(0, depth_map.shape[0], 3000), rng.integers(0, depth_map.shape[1], 3000)
    points, valid = gt.unproject(name, np.stack([u + 0.5, v + 0.5], 1))
    np.testing.assert_array_equal(valid, np.isfinite(depth_map[v, u]))
    _, depth = gt.project(name, points[valid])
    np.testing.assert_allclose(depth, depth_map[v, u][valid], rtol=1e-6)


def test_correspondences_round_trip_exactly(gt):
    src, dst = gt.image_names[1], gt.image_names[2]
    xy = _random_pixels(gt, src, 5000, seed=4)
    xy_dst, valid = gt.correspondences(src, xy, dst)
    assert valid.mean() > 0.2
    back, valid_back = gt.correspondences(dst, xy_dst[valid], src)
    assert valid_back.mean() > 0.99
    assert np.max(np.abs(back[valid_back] - xy[valid][valid_back])) < 1e-7
    assert np.isnan(xy_dst[~valid]).all()


def test_correspondences_are_valid_exactly_where_dst_sees_the_point(gt):
    """Against dst's rendered depth map: valid points lie on dst's visible surface, rejected in-frame points
    lie behind it (occluded)."""
    src, dst = gt.image_names[0], gt.image_names[1]
    xy = _random_pixels(gt, src, 20000, seed=5)
    xy_dst, valid = gt.correspondences(src, xy, dst)
    points, on_surface = gt.unproject(src, xy)
    projected, depth = gt.project(dst, np.where(on_surface[:, None], points, 0))
    camera = gt.camera(dst)
    in_frame = (
        on_surface
        & (depth > 0)
        & (projected[:, 0] >= 0)
        & (projected[:, 1] >= 0)
        & (projected[:, 0] < camera.width)
        & (projected[:, 1] < camera.height)
    )
    assert not np.any(valid & ~in_frame)
    dst_depth = gt.depth_map(dst)[projected[in_frame, 1].astype(int), projected[in_frame, 0].astype(int)]
    relative = (depth[in_frame] - dst_depth) / dst_depth
    seen = valid[in_frame]
    assert np.mean(np.abs(relative[seen]) < 0.02) > 0.97  # nearest pixel centre: same surface, up to slope
    occluded = ~seen
    assert occluded.sum() > 10
    assert np.mean(relative[occluded] > 0.01) > 0.9  # something nearer covers the point in dst


def test_triangulated_correspondences_lie_on_the_surface(gt):
    """Linear triangulation from three views with the calibrated poses reproduces the surface point."""
    names = gt.image_names[1:4]
    xy0 = _random_pixels(gt, names[0], 3000, seed=6)
    tracks, valid = [xy0], np.ones(len(xy0), bool)
    for other in names[1:]:
        xy, ok = gt.correspondences(names[0], xy0, other)
        tracks.append(xy)
        valid &= ok
    assert valid.sum() > 100
    rows = []
    for name, xy in zip(names, tracks):
        K, R, t = _colmap_view(gt, name)
        P = K @ np.c_[R, t]
        rows += [xy[valid, :1] * P[2] - P[0], xy[valid, 1:] * P[2] - P[1]]
    A = np.stack(rows, 1)  # (N, 2 views, 4)
    X = np.linalg.svd(A)[2][:, -1]
    X = X[:, :3] / X[:, 3:]
    surface, _ = gt.unproject(names[0], xy0[valid])
    assert np.max(np.linalg.norm(X - surface, axis=1)) < 1e-6  # metres; far below 1 mm


def test_unknown_image_names_are_reported(gt):
    with pytest.raises(XRefineError, match="no image named 'DSC_0000.JPG'"):
        gt.project("DSC_0000.JPG", np.zeros((1, 3)))


def test_scan_points_are_the_scans_in_the_world_frame(gt):
    scan_dir = gt.scene_dir / "dslr_scan_eval"
    text = (scan_dir / "scan_alignment.mlp").read_text()
    matrices = [
        np.array(body.split(), float).reshape(4, 4)
        for body in re.findall(r"<MLMatrix44>(.*?)</MLMatrix44>", text, re.S)
    ]
    clouds = gt.scan_points()
    assert len(clouds) == len(matrices) > 0
    for k, (cloud, matrix) in enumerate(zip(clouds, matrices), start=1):
        data = (scan_dir / f"scan{k}.ply").read_bytes()
        local = np.frombuffer(data[data.index(b"end_header\n") + 11 :], "<f4").reshape(-1, 3).astype(float)
        np.testing.assert_allclose(cloud, local @ matrix[:3, :3].T + matrix[:3, 3], rtol=0, atol=1e-12)
