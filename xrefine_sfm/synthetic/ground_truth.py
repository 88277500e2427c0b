"""Exact geometric ground truth of a synthetic scene: projection, back-projection and correspondences.

Poses and intrinsics come from the scene's COLMAP calibration (what a pipeline reads), the surface from
ground_truth/mesh.ply (the very mesh that was rendered). Back-projection casts the exact ray through a
sub-pixel position and finishes the hit in float64, so correspondences are exact to ~1e-9 px; they are
the reference for every accuracy test and benchmark of keypoint refinement.
Pixel convention: COLMAP's, the top-left pixel's centre is (0.5, 0.5).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap  # xrefine_sfm/__init__.py has imported cv2 first, as it must be

from .. import XRefineError
from .cameras import PinholeCamera, rotate
from .eth3d_format import read_mlp, read_ply
from .generate import CALIBRATION_DIR, GROUND_TRUTH_DIR, SCAN_DIR
from .raycast import MeshRaycaster

# A point is seen when the first hit towards it lies within 10 um per metre of it: hits are exact to ~1e-9,
# and looser tolerances accept points tucked just behind an edge, whose correspondences do not round-trip.
DEFAULT_OCCLUSION_REL_TOL = 1e-5


class SceneGroundTruth:
    """The geometry behind a synthetic scene folder, answering queries per image name."""

    def __init__(
        self, scene_dir: Path, reconstruction: pycolmap.Reconstruction, meta: dict, raycaster: MeshRaycaster
    ):
        self.scene_dir = scene_dir
        self.reconstruction = reconstruction
        self.meta = meta
        self.raycaster = raycaster
        self._views: dict[str, tuple[PinholeCamera, np.ndarray, np.ndarray]] = {}
        for image_id in sorted(reconstruction.images):
            image = reconstruction.images[image_id]
            cam = reconstruction.cameras[image.camera_id]
            if cam.model != pycolmap.CameraModelId.PINHOLE:
                raise XRefineError(
                    f"{scene_dir / CALIBRATION_DIR}: camera {image.camera_id} is {cam.model.name}, "
                    "expected PINHOLE"
                )
            fx, fy, cx, cy = (float(v) for v in cam.params)
            rigid = image.cam_from_world()
            self._views[image.name] = (
                PinholeCamera(cam.width, cam.height, fx, fy, cx, cy),
                np.asarray(rigid.rotation.matrix(), np.float64),
                np.asarray(rigid.translation, np.float64),
            )
        self.image_names: list[str] = list(self._views)

    @classmethod
    def load(cls, scene_dir: str | Path) -> SceneGroundTruth:
        scene_dir = Path(scene_dir)
        for required in (CALIBRATION_DIR, f"{GROUND_TRUTH_DIR}/scene.json", f"{GROUND_TRUTH_DIR}/mesh.ply"):
            if not (scene_dir / required).exists():
                raise XRefineError(
                    f"{scene_dir / required}: missing; is {scene_dir} a synthetic scene (xrefine-sfm synth)?"
                )
        reconstruction = pycolmap.Reconstruction(scene_dir / CALIBRATION_DIR)
        meta = json.loads((scene_dir / GROUND_TRUTH_DIR / "scene.json").read_text())
        vertices, triangles = read_ply(scene_dir / GROUND_TRUTH_DIR / "mesh.ply")
        return cls(scene_dir, reconstruction, meta, MeshRaycaster(vertices, triangles))

    def camera(self, image_name: str) -> PinholeCamera:
        return self._view(image_name)[0]

    def cam_from_world(self, image_name: str) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) with x_cam = R x_world + t, float64."""
        _, R, t = self._view(image_name)
        return R, t

    def center(self, image_name: str) -> np.ndarray:
        _, R, t = self._view(image_name)
        return -R.T @ t

    def project(self, image_name: str, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel positions (N, 2) and camera z-depths (N,) of world points."""
        camera, R, t = self._view(image_name)
        return camera.project(rotate(R, np.asarray(points_world, np.float64)) + t)

    def unproject(self, image_name: str, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) where the rays through pixel positions xy (N, 2) first meet the mesh,
        and whether they do (NaN where not)."""
        camera, R, t = self._view(image_name)
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        directions = rotate(R.T, camera.pixel_rays(xy[:, 0], xy[:, 1]))
        center = -R.T @ t
        depth, _ = self.raycaster.intersect(center, directions)
        valid = np.isfinite(depth) & (depth > 0)
        points = np.where(valid[:, None], center + depth[:, None] * directions, np.nan)
        return points, valid

    def correspondences(
        self, src_name: str, xy: np.ndarray, dst_name: str, rel_tol: float = DEFAULT_OCCLUSION_REL_TOL
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where the surface seen at src pixel positions xy (N, 2) appears in dst; valid only where it lies
        inside dst and is not occluded there (the ray from dst meets the surface within rel_tol x distance)."""
        points, valid = self.unproject(src_name, xy)
        dst_camera = self.camera(dst_name)
        xy_dst, depth = self.project(dst_name, np.where(valid[:, None], points, 0.0))
        valid &= (depth > 0) & dst_camera.contains(np.nan_to_num(xy_dst, nan=-1.0))
        idx = np.flatnonzero(valid)
        valid[idx] = self.raycaster.visible(self.center(dst_name), points[idx], abs_tol=0.0, rel_tol=rel_tol)
        return np.where(valid[:, None], xy_dst, np.nan), valid

    def depth_map(self, image_name: str) -> np.ndarray:
        """The rendered z-depth map (H, W) float32 at pixel centres (inf where no surface)."""
        self._view(image_name)
        stem = Path(image_name).stem
        return np.load(self.scene_dir / GROUND_TRUTH_DIR / "depth" / f"{stem}.npy")

    def scan_points(self) -> list[np.ndarray]:
        """Each laser scan's points (N, 3) in the world frame, via the .mlp's global_T_scan."""
        clouds = []
        for path, matrix in read_mlp(self.scene_dir / SCAN_DIR / "scan_alignment.mlp"):
            local, _ = read_ply(path)
            clouds.append(rotate(matrix[:3, :3], local) + matrix[:3, 3])
        return clouds

    def _view(self, image_name: str) -> tuple[PinholeCamera, np.ndarray, np.ndarray]:
        try:
            return self._views[image_name]
        except KeyError:
            raise XRefineError(f"{self.scene_dir / CALIBRATION_DIR}: no image named {image_name!r}") from None
