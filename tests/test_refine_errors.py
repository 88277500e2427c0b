"""Bad input: one clear line naming the file, exit code 2, and the database untouched (bytes and mtime)."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap
import pytest

from xrefine_sfm.cli import main
from xrefine_sfm.colmap import database as database_module
from xrefine_sfm.colmap.database import create_database


def fingerprint(path: Path):
    return (path.read_bytes(), path.stat().st_mtime_ns) if path.is_file() else path.exists()


def refine_error(capsys, database: Path, image_dir: Path, *extra: str, weights: Path | None = None) -> str:
    """Run `xrefine-sfm refine`, expect the one-line error, check nothing was written; return the message."""
    before = fingerprint(database)
    siblings = set(database.parent.iterdir()) if database.parent.exists() else set()
    args = ["refine", "--database", str(database), "--image-path", str(image_dir), "--quiet", *extra]
    if weights is not None:
        args += ["--weights", str(weights)]
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("xrefine-sfm refine: error: "), err
    assert fingerprint(database) == before
    left = {p for p in set(database.parent.iterdir()) - siblings if not p.name.endswith(("-wal", "-shm"))}
    assert not left, left  # no working copy, no backup
    return err[0]


@pytest.fixture
def weights(default_weights) -> Path:
    return default_weights


def empty_database(path: Path, with_images: bool) -> Path:
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, 500.0, 400, 300)
    images = [(1, "a.png", 1), (2, "b.png", 1)] if with_images else []
    create_database(path, [camera], images, {})
    return path


def set_keypoints(path: Path, image_id: int, kps: np.ndarray) -> None:
    with pycolmap.Database.open(path) as db:
        db.update_keypoints(image_id, kps.astype(np.float32))


def test_not_a_colmap_database(capsys, tmp_path, grid_scene, weights):
    junk = tmp_path / "junk.db"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    assert "not a COLMAP database" in refine_error(capsys, junk, grid_scene.image_dir, weights=weights)
    foreign = tmp_path / "foreign.db"
    with sqlite3.connect(foreign) as conn:
        conn.execute("CREATE TABLE images (x)")
    message = refine_error(capsys, foreign, grid_scene.image_dir, weights=weights)
    assert str(foreign) in message and "no tables cameras, keypoints, matches" in message
    missing = tmp_path / "missing.db"
    assert f"{missing}: database not found" in refine_error(
        capsys, missing, grid_scene.image_dir, weights=weights
    )
    assert not missing.exists()
    assert "not a file" in refine_error(capsys, tmp_path, grid_scene.image_dir, weights=weights)


def test_no_images_or_no_keypoints(capsys, tmp_path, grid_scene, weights):
    no_images = empty_database(tmp_path / "no_images.db", with_images=False)
    assert f"{no_images}: no images" in refine_error(capsys, no_images, grid_scene.image_dir, weights=weights)
    no_keypoints = empty_database(tmp_path / "no_keypoints.db", with_images=True)
    assert f"{no_keypoints}: no keypoints" in refine_error(
        capsys, no_keypoints, grid_scene.image_dir, weights=weights
    )


@pytest.mark.parametrize(
    "bad, expected",
    [
        ((np.nan, 10.0), "not a finite number"),
        ((460.0, 10.0), "far outside the 400x300 image"),
        ((10.0, -30.0), "far outside the 400x300 image"),
    ],
)
def test_keypoints_nan_or_outside(capsys, grid_db, weights, bad, expected):
    kps = grid_db.keypoints[2].copy()
    kps[7] = bad
    set_keypoints(grid_db.database, 2, kps)
    message = refine_error(capsys, grid_db.database, grid_db.image_dir, weights=weights)
    assert (
        str(grid_db.database) in message
        and "keypoint 7 of image 'view_02.png'" in message
        and expected in message
    )


def test_missing_images_named(capsys, grid_db, tmp_path, weights):
    images = tmp_path / "some_images"
    images.mkdir()
    for name in list(grid_db.names.values())[2:]:
        (images / name).symlink_to(grid_db.image_dir / name)
    message = refine_error(capsys, grid_db.database, images, weights=weights)
    assert f"{images}: 2 of 5 matched images are missing (e.g. view_01.png, view_02.png)" in message
    assert "--skip-missing" in message
    missing_folder = tmp_path / "nowhere"
    assert f"{missing_folder}: image folder not found" in refine_error(
        capsys, grid_db.database, missing_folder, weights=weights
    )


def test_skip_missing_refines_the_others(grid_db, tmp_path, default_model, read_db):
    from xrefine_sfm.refinement.engine import RefineOptions, refine_database

    images = tmp_path / "some_images"
    images.mkdir()
    for name in list(grid_db.names.values())[1:]:
        (images / name).symlink_to(grid_db.image_dir / name)
    report = refine_database(
        grid_db.database,
        images,
        tmp_path / "out.db",
        RefineOptions(skip_missing=True, quiet=True),
        default_model,
    )
    assert report.images_skipped == ["view_01.png"]
    old, new = grid_db.keypoints, read_db(tmp_path / "out.db").keypoints
    assert np.array_equal(old[1], new[1])
    assert all(np.any(old[i] != new[i]) for i in range(2, 6))
    assert report.track_length_histogram.keys() <= {2, 3, 4}  # no track can span all 5 views


def broken_images(grid_db, tmp_path, how: str) -> Path:
    images = tmp_path / f"images_{how}"
    images.mkdir()
    for name in grid_db.names.values():
        (images / name).symlink_to(grid_db.image_dir / name)
    target = images / grid_db.names[3]
    data = target.read_bytes()
    target.unlink()
    if how == "truncated":
        target.write_bytes(data[: len(data) // 2])
    elif how == "garbage":
        target.write_bytes(b"this is not an image")
    elif how == "resized":
        import cv2

        cv2.imwrite(str(target), np.zeros((300, 401, 3), np.uint8))
    return images


@pytest.mark.parametrize(
    "how, expected",
    [
        ("truncated", "cannot decode the image"),
        ("garbage", "cannot decode the image"),
        ("resized", "the image is 401x300 but its camera in the database says 400x300"),
    ],
)
def test_unreadable_or_wrong_size_images(capsys, grid_db, tmp_path, weights, how, expected):
    images = broken_images(grid_db, tmp_path, how)
    message = refine_error(capsys, grid_db.database, images, weights=weights)
    assert f"{images / 'view_03.png'}: {expected}" in message


def test_weights_missing_or_unknown(capsys, grid_db, tmp_path, monkeypatch):
    import xrefine_sfm.network.weights as weights_module

    monkeypatch.setattr(weights_module, "SHIPPED_DIR", tmp_path / "no_weights_shipped")
    message = refine_error(capsys, grid_db.database, grid_db.image_dir)
    assert "no weights given" in message and "_adjust_only_second_keypoint.pth" in message
    unknown = tmp_path / "nope.pth"
    assert f"{unknown}: weights not found" in refine_error(
        capsys, grid_db.database, grid_db.image_dir, weights=unknown
    )
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"junk")
    assert f"{junk}: not a readable torch checkpoint" in refine_error(
        capsys, grid_db.database, grid_db.image_dir, weights=junk
    )


def test_bad_options(capsys, grid_db, weights):
    assert "--min-track-length 1" in refine_error(
        capsys, grid_db.database, grid_db.image_dir, "--min-track-length", "1", weights=weights
    )
    assert "--max-edge 5" in refine_error(
        capsys, grid_db.database, grid_db.image_dir, "--max-edge", "5", weights=weights
    )


def hold_lock(path: Path, statement: str) -> subprocess.Popen:
    """Another process holding a lock on ``path`` until killed."""
    code = (
        "import sqlite3, sys, time; c = sqlite3.connect(sys.argv[1], isolation_level=None); "
        f"c.execute({statement!r}); c.execute('SELECT count(*) FROM images').fetchall(); "
        "print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_database_locked_by_another_writer(capsys, grid_db, tmp_path, weights, monkeypatch):
    monkeypatch.setattr(database_module, "LOCK_TIMEOUT_S", 0.2)
    writer = hold_lock(grid_db.database, "BEGIN IMMEDIATE")
    try:
        message = refine_error(capsys, grid_db.database, grid_db.image_dir, weights=weights)
        assert f"{grid_db.database}: the database is locked by another process" in message
    finally:
        writer.kill()
        writer.wait()
    # A rollback-journal database under an exclusive lock cannot even be read for --output.
    with sqlite3.connect(grid_db.database) as conn:
        conn.execute("PRAGMA journal_mode=DELETE")
    writer = hold_lock(grid_db.database, "BEGIN EXCLUSIVE")
    try:
        message = refine_error(
            capsys, grid_db.database, grid_db.image_dir, "--output", str(tmp_path / "out.db"), weights=weights
        )
        assert f"{grid_db.database}: the database is locked" in message
        assert not (tmp_path / "out.db").exists()
    finally:
        writer.kill()
        writer.wait()


def test_cli_exit_code_in_a_real_process(tmp_path, grid_scene):
    missing = tmp_path / "missing.db"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "xrefine_sfm",
            "refine",
            "--database",
            str(missing),
            "--image-path",
            str(grid_scene.image_dir),
            "--dry-run",
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert result.returncode == 2
    assert result.stderr.strip() == f"xrefine-sfm refine: error: {missing}: database not found"


def test_matches_beyond_the_keypoints(capsys, grid_db, weights):
    with pycolmap.Database.open(grid_db.database) as db:
        db.delete_two_view_geometry(1, 3)
        db.write_two_view_geometry(
            1,
            3,
            pycolmap.TwoViewGeometry(
                inlier_matches=np.array([[0, 99999]], np.uint32),
                config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
            ),
        )
    message = refine_error(capsys, grid_db.database, grid_db.image_dir, weights=weights)
    assert (
        f"{grid_db.database}: matches of images 1 and 3 refer to keypoint 99999 of image 3, which has"
        in message
    )
