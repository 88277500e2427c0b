"""The laser scans, depth maps and calibration of a synthetic scene describe one and the same surface.

Scans are read here with their .mlp matrices (as the ETH3D evaluator does), the mesh with open3d, poses with
pycolmap: none of the generator's own readers is used.
"""

from __future__ import annotations

import re

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import open3d as o3d
import pycolmap


def _scans_world(scene) -> list[tuple[np.ndarray, np.ndarray]]:
    """(scanner position, points) per scan, in the world frame through the .mlp's global_T_scan."""
    text = (scene / "dslr_scan_eval" / "scan_alignment.mlp").read_text()
    clouds = []
    for filename, body in re.findall(r'filename="([^"]+)">\s*<MLMatrix44>(.*?)</MLMatrix44>', text, re.S):
        matrix = np.array(body.split(), float).reshape(4, 4)
        data = (scene / "dslr_scan_eval" / filename).read_bytes()
        local = np.frombuffer(data[data.index(b"end_header\n") + 11 :], "<f4").reshape(-1, 3).astype(float)
        clouds.append((matrix[:3, 3], local @ matrix[:3, :3].T + matrix[:3, 3]))
    return clouds


def _mesh_scene(scene) -> o3d.t.geometry.RaycastingScene:
    mesh = o3d.io.read_triangle_mesh(str(scene / "ground_truth" / "mesh.ply"))
    raycasting = o3d.t.geometry.RaycastingScene()
    raycasting.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return raycasting


def _views(scene):
    """(camera, R, t, depth map) per image, in image-id order."""
    rec = pycolmap.Reconstruction(scene / "dslr_calibration_undistorted")
    for image_id in sorted(rec.images):
        image = rec.images[image_id]
        rigid = image.cam_from_world()
        depth = np.load(scene / "ground_truth" / "depth" / image.name.split("/")[-1].replace(".JPG", ".npy"))
        yield rec.cameras[image.camera_id], rigid.rotation.matrix(), np.asarray(rigid.translation), depth


def _interpolate_depth(depth: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear interpolation of inverse depth between the 4 pixel centres around xy (exact on planes), and
    those 4 depths. xy must lie between the first and last pixel centres."""
    u, v = xy[:, 0] - 0.5, xy[:, 1] - 0.5
    i = np.minimum(np.floor(u).astype(int), depth.shape[1] - 2)
    j = np.minimum(np.floor(v).astype(int), depth.shape[0] - 2)
    fu, fv = u - i, v - j
    corners = np.stack([depth[j, i], depth[j, i + 1], depth[j + 1, i], depth[j + 1, i + 1]], 1).astype(float)
    weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)
    return 1.0 / np.sum(weights / corners, axis=1), corners


def _first_hits(raycasting, origin: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Ray parameter of the first surface on the rays origin + t (target - origin): 1 at the target."""
    rays = np.concatenate([np.broadcast_to(origin, targets.shape), targets - origin], 1).astype(np.float32)
    return raycasting.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)


def test_scan_points_are_what_each_scanner_sees_first(synthetic_scene):
    """Every scan point is where the laser ray from its station (the origin of its frame) first meets the mesh."""
    raycasting = _mesh_scene(synthetic_scene)
    for origin, cloud in _scans_world(synthetic_scene):
        ranges = np.linalg.norm(cloud - origin, axis=1)
        assert ranges.min() > 0.2
        t = _first_hits(raycasting, origin, cloud)
        assert np.max(np.abs(t - 1.0) * ranges) < 1e-4


def test_scan_points_project_onto_the_depth_of_the_images_that_see_them(synthetic_scene):
    points = np.concatenate([cloud for _, cloud in _scans_world(synthetic_scene)])
    seen_by = np.zeros(len(points), int)
    errors, in_front, in_frame = [], 0, 0
    for camera, R, t, depth in _views(synthetic_scene):
        cam = points @ R.T + t
        fx, fy, cx, cy = camera.params
        xy = np.stack([fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy], 1)
        inside = (
            (cam[:, 2] > 0)
            & (xy[:, 0] >= 0.5)
            & (xy[:, 1] >= 0.5)
            & (xy[:, 0] <= camera.width - 0.5)
            & (xy[:, 1] <= camera.height - 0.5)
        )
        z = cam[inside, 2]
        interpolated, corners = _interpolate_depth(depth, xy[inside])
        # Seen: on one of the surfaces around the projection (at silhouettes the 4 depths straddle two).
        seen = (z >= corners.min(1) - 0.01) & (z <= corners.max(1) + 0.01)
        seen_by[np.flatnonzero(inside)[seen]] += 1
        smooth = seen & (np.ptp(corners, axis=1) < 0.05)
        errors.append(np.abs(z - interpolated)[smooth])
        in_front += int(np.sum(z < corners.min(1) - 0.01))
        in_frame += int(inside.sum())
    errors = np.concatenate(errors)
    assert np.mean(seen_by >= 2) > 0.98  # ETH3D keeps the scan points seen by at least two images
    assert np.median(errors) < 2e-4 and np.percentile(errors, 95) < 2e-3
    assert in_front <= 1e-4 * in_frame  # no scan point floats in front of what the images show


def test_depth_maps_hold_the_z_depth_of_the_mesh_at_pixel_centres(synthetic_scene):
    raycasting = _mesh_scene(synthetic_scene)
    for camera, R, t, depth in _views(synthetic_scene):
        assert depth.shape == (camera.height, camera.width) and depth.dtype == np.float32
        assert np.nanmin(depth) > 0.3  # no camera is inside or next to an object
        v, u = np.mgrid[0 : camera.height, 0 : camera.width]
        fx, fy, cx, cy = camera.params
        ray = np.stack([(u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, np.ones(u.shape)], -1).reshape(-1, 3)
        center = -R.T @ t
        rays = np.concatenate([np.broadcast_to(center, ray.shape), ray @ R], 1).astype(np.float32)
        t_hit = raycasting.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(depth.shape)
        finite = np.isfinite(depth)
        assert np.array_equal(finite, np.isfinite(t_hit)) and finite.mean() > 0.5
        assert np.max(np.abs(t_hit[finite] - depth[finite]) / depth[finite]) < 1e-5


def test_a_closed_room_has_a_surface_behind_every_pixel(synthetic_scene_small):
    for _, _, _, depth in _views(synthetic_scene_small):
        assert np.isfinite(depth).all()
