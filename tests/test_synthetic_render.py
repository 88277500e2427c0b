"""The renderer is geometrically exact: a texture that is a linear ramp of its own texel coordinates shows,
in every pixel, the coordinates of the surface point under that pixel's centre (COLMAP convention: pixel
(i, j) covers [i, i+1) x [j, j+1)). A half-pixel or transposition slip would show as an error of >= 0.5."""

from __future__ import annotations

import numpy as np
import pytest

from xrefine_sfm.synthetic.cameras import PinholeCamera, Pose
from xrefine_sfm.synthetic.mesh import merge, plane_patch
from xrefine_sfm.synthetic.raycast import MeshRaycaster
from xrefine_sfm.synthetic.render import Shader, depth_map, render
from xrefine_sfm.synthetic.textures import GUTTER, Atlas, vertex_atlas_coordinates

CAMERA = PinholeCamera(64, 48, 40.0, 41.0, 31.3, 23.9)
TEXEL = 6.0 / 240.0  # the 6 m x 6 m plane spans 240 x 240 texels (an 8-bit ramp holds them)
PLANE_Z = 2.0


def _ramp_scene():
    plane = merge([plane_patch((-3.0, -3.0, PLANE_Z), (1, 0, 0), (0, 1, 0), 6.0, 6.0, "plaster")])
    y, x = np.mgrid[0:256, 0:256]
    image = np.stack([x, y, np.zeros_like(x)], -1).astype(np.uint8)  # texel (x, y) holds (x, y, 0)
    atlas = Atlas(image, np.array([[GUTTER, GUTTER]]), np.array([TEXEL]))
    shader = Shader.build(plane, vertex_atlas_coordinates(plane, atlas), image, lights=[], ambient=1.0)
    return MeshRaycaster(plane.vertices, plane.triangles), shader


def _expected_texel_coordinates(pose: Pose) -> np.ndarray:
    """Atlas coordinates of the plane point under every pixel centre, by ray-plane intersection."""
    v, u = np.mgrid[0 : CAMERA.height, 0 : CAMERA.width] + 0.5
    rays = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones(u.shape)], -1) @ pose.R
    points = pose.center + rays * ((PLANE_Z - pose.center[2]) / rays[..., 2:])
    texels = np.stack([(points[..., 0] + 3.0) / TEXEL, (points[..., 1] + 3.0) / TEXEL], -1)
    assert texels.min() > 1 and texels.max() < 239  # every pixel sees the plane only
    return GUTTER + texels - 0.5


@pytest.mark.parametrize("supersampling", [1, 3, 4])
def test_pixels_show_the_texture_under_their_centres(supersampling):
    raycaster, shader = _ramp_scene()
    poses = [
        Pose((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # fronto-parallel: the box filter is exact
        Pose.look_at((0.3, -0.2, 0.1), (0.1, 0.1, PLANE_Z), roll=0.1),
    ]  # tilted: second-order effects only
    for pose, tolerance in zip(poses, (1e-3, 5e-3)):
        image = render(raycaster, shader, CAMERA, pose, supersampling, sky=False) * 255.0
        expected = _expected_texel_coordinates(pose)
        np.testing.assert_allclose(image[..., :2], expected, rtol=0, atol=tolerance)


def test_depth_maps_are_z_depths_at_pixel_centres():
    raycaster, _ = _ramp_scene()
    np.testing.assert_array_equal(
        depth_map(raycaster, CAMERA, Pose((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))), PLANE_Z
    )
    pose = Pose.look_at((0.3, -0.2, 0.1), (0.1, 0.1, PLANE_Z), roll=0.1)
    v, u = np.mgrid[0 : CAMERA.height, 0 : CAMERA.width] + 0.5
    rays = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones(u.shape)], -1)
    world_dz = (rays @ pose.R)[..., 2]  # camera z = 1 along each ray
    np.testing.assert_allclose(
        depth_map(raycaster, CAMERA, pose), (PLANE_Z - pose.center[2]) / world_dz, rtol=1e-6
    )
