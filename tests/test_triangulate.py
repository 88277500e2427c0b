"""Known-pose triangulation of ground-truth correspondences lands on the laser scan (ETH3D protocol)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from eval_eth3d.evaluate import evaluate
from eval_eth3d.inputs import load_reconstruction, load_scans
from xrefine_sfm import XRefineError
from xrefine_sfm.colmap.database import create_database_from_reconstruction
from xrefine_sfm.sfm import triangulation as tri
from xrefine_sfm.synthetic.ground_truth import SceneGroundTruth


def ground_truth_database(scene_dir, path, noise_px: float = 0.0, seed: int = 0) -> SceneGroundTruth:
    """Keypoints on a grid in every image and their exact correspondences in the other images as matches."""
    gt = SceneGroundTruth.load(scene_dir)
    model = tri.read_reconstruction(scene_dir / "dslr_calibration_undistorted")
    create_database_from_reconstruction(model, path)
    ids = {im.name: im.image_id for im in model.images.values()}
    names = sorted(ids)
    rng = np.random.default_rng(seed)
    cam = model.cameras[next(iter(model.cameras))]
    grid = np.stack(np.meshgrid(np.arange(8, cam.width - 8, 12.0), np.arange(8, cam.height - 8, 12.0)), -1)
    grid = grid.reshape(-1, 2) + 0.37  # sub-pixel positions
    keypoints = {n: [grid.copy()] for n in names}
    pending = []
    for a_i, a in enumerate(names):
        for b in names[a_i + 1 :]:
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
    summary = tri.main(
        synthetic_scene_small / "dslr_calibration_undistorted",
        db,
        synthetic_scene_small / "images",
        tmp_path / "tri",
        verification="known-pose",
    )
    assert summary.num_points3D > 1000 and summary.mean_reprojection_error < 0.05
    result = evaluate(
        load_reconstruction(tmp_path / "tri" / "reconstruction.ply"),
        load_scans(synthetic_scene_small / "dslr_scan_eval" / "scan_alignment.mlp"),
    )
    assert result.accuracies[0] >= 0.99  # at 1 cm
    # The input model is read, not changed; the output is a real binary model with the same poses.
    rec = pycolmap.Reconstruction(tmp_path / "tri")
    ref = pycolmap.Reconstruction(synthetic_scene_small / "dslr_calibration_undistorted")
    for image_id, image in ref.images.items():
        np.testing.assert_allclose(
            rec.image(image_id).cam_from_world().matrix(), image.cam_from_world().matrix(), atol=1e-12
        )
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
    model = tri.read_reconstruction(synthetic_scene_small / "dslr_calibration_undistorted")
    work = tmp_path / "verified.db"
    tri.prepare_database(model, db, work, "known-pose", tmp_path)
    with pycolmap.Database.open(work) as d:
        inliers = d.read_two_view_geometry(i, j).inlier_matches
    kept = set(map(int, inliers[:, 1]))
    assert not kept & set(map(int, bad))
    assert len(kept) >= len(matches[0]) - len(bad) - 2


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(XRefineError, match="reference model folder not found"):
        tri.read_reconstruction(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(XRefineError, match="empty: not a COLMAP model"):
        tri.read_reconstruction(tmp_path / "empty")
    with pytest.raises(XRefineError, match="nope.db: database not found"):
        tri.main(tmp_path / "empty", tmp_path / "nope.db", tmp_path, tmp_path / "out")


# --- inputs and outputs checked before any work (a tiny two-view scene of exact projections) ----------------

WIDTH, HEIGHT, FOCAL = 640, 480, 500.0
NAMES = ("a.png", "b.png", "c.png")


def three_view_scene(folder, database_names=NAMES, model_names=NAMES):
    """A text model of three posed cameras in a row 0.5 m apart and a database whose keypoints are the exact
    projections of 200 points 4-6 m in front, matched one to one in every pair (three views, because COLMAP
    ignores two-view tracks); triangulates without verification in well under a second."""
    model_dir, image_dir = folder / "model", folder / "images"
    model_dir.mkdir(parents=True)
    image_dir.mkdir()
    principal = np.array([WIDTH / 2, HEIGHT / 2])
    camera_line = f"1 PINHOLE {WIDTH} {HEIGHT} {FOCAL} {FOCAL} {principal[0]} {principal[1]}\n"
    (model_dir / "cameras.txt").write_text(camera_line)
    centres = [np.array([0.5 * k, 0, 0]) for k in range(len(model_names))]
    (model_dir / "images.txt").write_text(
        "".join(
            f"{k + 1} 1 0 0 0 {-c[0]} 0 0 1 {name}\n\n"
            for k, (c, name) in enumerate(zip(centres, model_names))
        )
    )
    (model_dir / "points3D.txt").write_text("")
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-1, 2, 200), rng.uniform(-1, 1, 200), rng.uniform(4, 6, 200)]
    keypoints = {
        k + 1: (FOCAL * (points - c)[:, :2] / points[:, 2:] + principal).astype(np.float32)
        for k, c in enumerate(centres)
    }
    keypoints.update({k + 1: keypoints[1] for k in range(len(centres), len(database_names))})
    from xrefine_sfm.colmap.database import create_database

    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, FOCAL, WIDTH, HEIGHT)
    database = folder / "database.db"
    one_to_one = np.c_[np.arange(200), np.arange(200)]
    create_database(
        database,
        [camera],
        [(k + 1, n, 1) for k, n in enumerate(database_names)],
        keypoints,
        matches={(i, j): one_to_one for i in keypoints for j in keypoints if i < j},
    )
    return model_dir, database, image_dir


def run_cli(model_dir, database, image_dir, output, *extra):
    """``xrefine-sfm triangulate`` in its own process, as a user runs it."""
    import subprocess
    import sys
    from pathlib import Path

    command = [
        sys.executable,
        "-m",
        "xrefine_sfm",
        "triangulate",
        "--reference-model",
        str(model_dir),
        "--database",
        str(database),
        "--image-path",
        str(image_dir),
        "--output",
        str(output),
        "--verification",
        "none",
        *extra,
    ]
    return subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=Path(__file__).parents[1])


def error_line(done) -> str:
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    return lines[0]


def test_output_that_is_a_file_is_refused_untouched(tmp_path):
    model_dir, database, image_dir = three_view_scene(tmp_path)
    output = tmp_path / "model.bin"
    output.write_bytes(b"not yours")
    done = run_cli(model_dir, database, image_dir, output)
    expected = f"xrefine-sfm triangulate: error: {output}: --output exists and is not a folder"
    assert error_line(done) == expected
    assert output.read_bytes() == b"not yours"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["database.db", "images", "model", "model.bin"]


def test_no_image_name_in_common_is_an_error_and_writes_nothing(tmp_path):
    model_dir, database, image_dir = three_view_scene(tmp_path, database_names=[f"x/{n}" for n in NAMES])
    done = run_cli(model_dir, database, image_dir, tmp_path / "out")
    assert error_line(done) == (
        f"xrefine-sfm triangulate: error: {database}: none of its 3 image names is "
        "in the "
        f"reference model {model_dir} (database: 'x/a.png', 'x/b.png', ...; model: "
        "'a.png', 'b.png', ...)"
    )
    assert not (tmp_path / "out").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left behind


def test_some_names_in_common_warns_with_the_counts(tmp_path):
    model_dir, database, image_dir = three_view_scene(tmp_path, database_names=(*NAMES, "d.png"))
    done = run_cli(model_dir, database, image_dir, tmp_path / "out")
    assert done.returncode == 0, done.stderr
    assert (
        f"{database}: 3 of its 4 image names are in the reference model (model images without "
        "keypoints: 0; database images ignored: 1)"
    ) in done.stderr
    assert pycolmap.Reconstruction(tmp_path / "out").num_points3D() == 200


def test_missing_parent_and_previous_model_are_refused_before_any_work(tmp_path):
    model_dir, database, image_dir = three_view_scene(tmp_path)
    with pytest.raises(XRefineError, match=r"nowhere/out: the folder .*nowhere does not exist"):
        tri.main(model_dir, database, image_dir, tmp_path / "nowhere" / "out", verification="none")
    output = tmp_path / "out"
    first = tri.main(model_dir, database, image_dir, output, verification="none")
    assert first.num_points3D == 200
    (output / "notes.txt").write_text("mine")
    stamps = {p.name: p.stat().st_mtime_ns for p in output.iterdir()}
    with pytest.raises(XRefineError, match=r"out: --output is not empty \(a previous model\?\); pass "):
        tri.main(model_dir, database, image_dir, output, verification="none")
    assert {p.name: p.stat().st_mtime_ns for p in output.iterdir()} == stamps
    again = tri.main(model_dir, database, image_dir, output, verification="none", overwrite=True)
    assert again == first and (output / "notes.txt").read_text() == "mine"
    assert sorted(stamps) == sorted(p.name for p in output.iterdir())  # the same files, replaced in place
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(tri.STAGING_SUFFIX)]
