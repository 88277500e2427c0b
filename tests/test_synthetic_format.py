"""The synthetic scenes are laid out exactly like ETH3D's training scenes, and their calibration is the one
that rendered them. Files are parsed here independently of the generator's own readers."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pycolmap

PLY_HEADER = re.compile(
    rb"ply\nformat binary_little_endian 1\.0\nelement vertex (\d+)\n"
    rb"property float x\nproperty float y\nproperty float z\nend_header\n"
)


def _meta(scene: Path) -> dict:
    return json.loads((scene / "ground_truth" / "scene.json").read_text())


def _mlp_entries(scene: Path) -> list[tuple[str, str, np.ndarray]]:
    """(label, filename, matrix) per MLMesh, checking the 4-lines-of-4 layout MeshLab writes."""
    text = (scene / "dslr_scan_eval" / "scan_alignment.mlp").read_text()
    assert text.count("<MeshGroup>") == 1 and "<MeshLabProject>" in text
    entries = []
    for label, filename, body in re.findall(
        r'<MLMesh label="([^"]+)" filename="([^"]+)">\s*<MLMatrix44>\n(.*?)</MLMatrix44>', text, re.S
    ):
        rows = [line.split() for line in body.strip().splitlines()]
        assert [len(r) for r in rows] == [4, 4, 4, 4]
        assert [float(v) for v in rows[3]] == [0, 0, 0, 1]
        entries.append((label, filename, np.array(rows, float)))
    return entries


def test_folders_and_files_are_those_of_an_eth3d_scene(synthetic_scene):
    scene = synthetic_scene
    jpgs = sorted((scene / "images" / "dslr_images_undistorted").iterdir())
    assert len(jpgs) == _meta(scene)["num_images"]
    assert all(re.fullmatch(r"DSC_\d{4}\.JPG", p.name) for p in jpgs)
    calibration = scene / "dslr_calibration_undistorted"
    assert sorted(p.name for p in calibration.iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]

    lines = (calibration / "images.txt").read_text().split("\n")
    assert lines[0] == "# Image list with two lines of data per image:"
    data = [line for line in lines if not line.startswith("#")][:-1]  # the file ends with a newline
    assert len(data) == 2 * len(jpgs)
    assert all(line == "" for line in data[1::2])  # empty POINTS2D lines
    assert [line.split()[9] for line in data[0::2]] == [f"dslr_images_undistorted/{p.name}" for p in jpgs]
    points3d = (calibration / "points3D.txt").read_text().splitlines()
    assert points3d and all(line.startswith("#") for line in points3d)

    scans = sorted(p.name for p in (scene / "dslr_scan_eval").glob("*.ply"))
    assert 1 <= len(scans) <= 4
    assert scans == [f"scan{k}.ply" for k in range(1, len(scans) + 1)]
    assert [(label, name) for label, name, _ in _mlp_entries(scene)] == [(Path(n).stem, n) for n in scans]
    assert sorted(p.name for p in (scene / "ground_truth").iterdir()) == ["depth", "mesh.ply", "scene.json"]


def test_scans_are_binary_float_xyz_ply(synthetic_scene):
    for path in sorted((synthetic_scene / "dslr_scan_eval").glob("*.ply")):
        data = path.read_bytes()
        header = PLY_HEADER.match(data)
        assert header is not None, path
        assert len(data) - header.end() == 12 * int(header.group(1))
        points = np.frombuffer(data[header.end() :], "<f4").reshape(-1, 3)
        assert len(points) > 1000 and np.isfinite(points).all()


def test_scanner_frames_are_rigid_and_differ_from_the_world_frame(synthetic_scene):
    for _, _, matrix in _mlp_entries(synthetic_scene):
        R, t = matrix[:3, :3], matrix[:3, 3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0
        angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        assert angle > 1.0 and np.linalg.norm(t) > 0.1


def test_calibration_loads_with_the_cameras_and_poses_that_rendered_it(synthetic_scene):
    meta = _meta(synthetic_scene)
    rec = pycolmap.Reconstruction(synthetic_scene / "dslr_calibration_undistorted")
    assert list(rec.cameras) == [meta["camera"]["camera_id"]]
    camera = rec.cameras[meta["camera"]["camera_id"]]
    assert camera.model == pycolmap.CameraModelId.PINHOLE
    assert (camera.width, camera.height) == (meta["width"], meta["height"])
    assert abs(camera.width * 2 / 3 - camera.height) <= 0.5  # a DSLR's 3:2
    np.testing.assert_allclose(camera.params, meta["camera"]["params"], rtol=0, atol=1e-9)
    assert 0.8 * camera.width < camera.params[0] < 1.0 * camera.width
    assert sorted(rec.images) == [im["image_id"] for im in meta["images"]]
    for record in meta["images"]:
        image = rec.images[record["image_id"]]
        assert image.name == record["name"] and image.camera_id == meta["camera"]["camera_id"]
        w, x, y, z = record["qvec"]
        expected = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([x, y, z, w])), np.array(record["tvec"]))
        np.testing.assert_allclose(image.cam_from_world().matrix(), expected.matrix(), rtol=0, atol=1e-9)
        jpg = cv2.imread(str(synthetic_scene / "images" / image.name))
        assert jpg.shape == (camera.height, camera.width, 3)
    centres = np.array([rec.images[i].projection_center() for i in rec.images])
    assert np.min(np.linalg.norm(centres[1:] - centres[:-1], axis=1)) > 0.1  # the photographer moves
