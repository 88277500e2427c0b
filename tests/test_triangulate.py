"""Known-pose triangulation of ground-truth correspondences lands on the laser scan (ETH3D protocol)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from eval_eth3d.evaluate import evaluate
from eval_eth3d.inputs import load_reconstruction, load_scans
from xrefine_sfm import XRefineError
from xrefine_sfm import triangulate as tri
from xrefine_sfm.synthetic.ground_truth import SceneGroundTruth


def ground_truth_database(scene_dir, path, noise_px: float = 0.0, seed: int = 0) -> SceneGroundTruth:
    """Keypoints on a grid in every image and their exact correspondences in the other images as matches."""
    gt = SceneGroundTruth.load(scene_dir)
    model = tri.load_model(scene_dir / "dslr_calibration_undistorted")
    tri.create_database_from_model(model, path)
    ids = {im.name: im.image_id for im in model.images.values()}
    names = sorted(ids)
    rng = np.random.default_rng(seed)
    cam = model.cameras[next(iter(model.cameras))]
    grid = np.stack(np.meshgrid(np.arange(8, cam.width - 8, 12.0), np.arange(8, cam.height - 8, 12.0)), -1)
    grid = grid.reshape(-1, 2) + 0.37  # sub-pixel positions
    keypoints = {n: [grid.copy()] for n in names}
    pending = []
    for a_i, a in enumerate(names):
        for b in names[a_i + 1:]:
            xy_b, valid = gt.correspondences(a, grid, b)
            src = np.flatnonzero(valid)
            start = sum(len(k) for k in keypoints[b])
            keypoints[b].append(xy_b[src] + rng.normal(0, noise_px, (len(src), 2)))
            pending.append((a, b, np.c_[src, start + np.arange(len(src))]))
    with pycolmap.Database.open(path) as db:
        for n in names:
            db.write_keypoints(ids[n], np.concatenate(keypoints[n]).astype(np.float32))
        for a, b, m in pending:
            db.write_matches(ids[a], ids[b], m.astype(np.uint32))
    return gt


@pytest.mark.slow
def test_ground_truth_correspondences_triangulate_onto_the_scan(synthetic_scene_small, tmp_path):
    db = tmp_path / "gt.db"
    ground_truth_database(synthetic_scene_small, db)
    before = db.read_bytes()
    summary = tri.main(synthetic_scene_small / "dslr_calibration_undistorted", db,
                       synthetic_scene_small / "images", tmp_path / "tri", verification="known-pose")
    assert summary.num_points3D > 1000 and summary.mean_reprojection_error < 0.05
    result = evaluate(load_reconstruction(tmp_path / "tri" / "reconstruction.ply"),
                      load_scans(synthetic_scene_small / "dslr_scan_eval" / "scan_alignment.mlp"))
    assert result.accuracies[0] >= 0.99  # at 1 cm
    # The input model is read, not changed; the output is a real binary model with the same poses.
    rec = pycolmap.Reconstruction(tmp_path / "tri")
    ref = pycolmap.Reconstruction(synthetic_scene_small / "dslr_calibration_undistorted")
    for image_id, image in ref.images.items():
        np.testing.assert_allclose(rec.image(image_id).cam_from_world().matrix(),
                                   image.cam_from_world().matrix(), atol=1e-12)
    assert ref.num_points3D() == 0
    assert db.read_bytes() == before  # the user's database is only read


@pytest.mark.slow
def test_known_pose_verification_rejects_wrong_matches(synthetic_scene_small, tmp_path):
    """Matches displaced by 20 px off the epipolar geometry fail the 4 px known-pose check."""
    db = tmp_path / "gt.db"
    ground_truth_database(synthetic_scene_small, db)
    with pycolmap.Database.open(db) as d:
        pair_ids, matches = d.read_all_matches()
        i, j = pycolmap.pair_id_to_image_pair(pair_ids[0])
        kp = d.read_keypoints(j)
        bad = matches[0][: len(matches[0]) // 2, 1]
        kp[bad] += np.float32([20, -20])
        d.update_keypoints(j, kp)
    model = tri.load_model(synthetic_scene_small / "dslr_calibration_undistorted")
    work = tmp_path / "verified.db"
    tri.prepare_database(model, db, work, "known-pose", tmp_path)
    with pycolmap.Database.open(work) as d:
        inliers = d.read_two_view_geometry(i, j).inlier_matches
    kept = set(map(int, inliers[:, 1]))
    assert not kept & set(map(int, bad))
    assert len(kept) >= len(matches[0]) - len(bad) - 2


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(XRefineError, match="reference model folder not found"):
        tri.load_model(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(XRefineError, match="empty: not a COLMAP model"):
        tri.load_model(tmp_path / "empty")
    with pytest.raises(XRefineError, match="nope.db: database not found"):
        tri.main(tmp_path / "empty", tmp_path / "nope.db", tmp_path, tmp_path / "out")
