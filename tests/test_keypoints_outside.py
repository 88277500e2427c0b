"""Keypoints just outside their image (detector rounding, e.g. hloc's SIFT once imported): their patch
cannot be cut as the network was trained, so they are left unrefined, counted in the report and the run goes
on; keypoints far outside (a wrong camera size) stay an error (tests/test_refine_errors.py)."""

from __future__ import annotations

import json

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap

from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.colmap.database import DatabaseContents, ImageInfo
from xrefine_sfm.refinement.engine import RefineOptions, _build_tracks
from xrefine_sfm.sfm.reconstruction_tracks import ModelObservations


def set_keypoints(path, image_id: int, kps: np.ndarray) -> None:
    with pycolmap.Database.open(path) as db:
        db.update_keypoints(image_id, kps.astype(np.float32))


def matched(scene, image_id: int) -> np.ndarray:
    """Indices of the image's keypoints that have a match in the scene's database."""
    with pycolmap.Database.open(scene.database) as db:
        pair_ids, matches = db.read_all_matches()
    used = set()
    for pair_id, m in zip(pair_ids, matches):
        for column, i in enumerate(pycolmap.pair_id_to_image_pair(pair_id)):
            if i == image_id:
                used.update(np.asarray(m)[:, column].tolist())
    return np.array(sorted(used))


def test_refine_leaves_them_unrefined_and_counts_them(grid_db, default_weights, tmp_path, read_db, capsys):
    # 400x300 images: 0.5 px right of the image, exactly on its bottom edge (a pixel row that does not
    # exist), 0.25 px above it
    bad = {2: (400.5, 10.0), 3: (10.0, 300.0), 4: (120.0, -0.25)}
    picked = {}
    for image_id, xy in bad.items():
        kps = grid_db.keypoints[image_id].copy()
        picked[image_id] = int(matched(grid_db, image_id)[5])
        kps[picked[image_id], :2] = xy
        set_keypoints(grid_db.database, image_id, kps)
    before = read_db(grid_db.database).keypoints
    output, report = tmp_path / "out.db", tmp_path / "report.json"
    code = cli_main(
        [
            "refine",
            "--database",
            str(grid_db.database),
            "--image-path",
            str(grid_db.image_dir),
            "--output",
            str(output),
            "--weights",
            str(default_weights),
            "--report",
            str(report),
            "--quiet",
            "--matches",
            "raw",
        ]
    )
    assert code == 0
    assert "3 matched keypoints outside their image left unrefined" in capsys.readouterr().out
    data = json.loads(report.read_text())
    assert data["keypoints_outside"] == 3 and data["keypoints_refined"] > 100
    after = read_db(output).keypoints
    for image_id, k in picked.items():
        np.testing.assert_array_equal(after[image_id][k], before[image_id][k])


def test_tracks_from_a_model_leave_them_out():
    """The --tracks-from path: an observation outside its image takes no part in its point's track."""
    images = {
        1: ImageInfo(1, "a.png", 1, 100, 80),
        2: ImageInfo(2, "b.png", 1, 100, 80),
        3: ImageInfo(3, "c.png", 1, 100, 80),
    }
    keypoints = {
        1: np.array([[10, 10], [20, 20]], np.float32),
        2: np.array([[11, 10], [100.5, 20]], np.float32),
        3: np.array([[12, 10], [21, 80.0]], np.float32),
    }
    contents = DatabaseContents(list(images.values()), keypoints)
    n = 6
    observations = ModelObservations(
        image_id=np.array([1, 2, 3, 1, 2, 3]),
        keypoint=np.array([0, 0, 0, 1, 1, 1]),
        point3D_id=np.array([7, 7, 7, 8, 8, 8]),
        error=np.zeros(n),
        pixels_per_metre=np.full(n, np.nan),
        cos_incidence=np.full(n, np.nan),
    )
    tracks, _, outside = _build_tracks(
        contents, images, set(), RefineOptions(reference="lowest-error", tracks_from="model"), observations
    )
    assert outside == 2  # (100.5, 20) in image 2, (21, 80) on image 3's bottom edge
    assert tracks.num_tracks == 1 and tracks.image_id.tolist() == [1, 2, 3]  # point 8 keeps one observation
