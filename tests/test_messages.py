"""Messages that told the wrong story, and small refusals (issue 36, items 10 and 'messages and
consistency'): each is one line that names the file and says what is wrong, exit 2, nothing written."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pytest
from test_bad_values import random_weights
from test_outputs_never_inputs import fingerprint, refused, triangulate_argv
from test_refine_safety_writes import cli, unprivileged
from test_triangulate import three_view_scene

REPO = Path(__file__).parents[1]


def test_threads_zero_is_refused_by_triangulate(capsys, tmp_path):
    model_dir, database, image_dir = three_view_scene(tmp_path)
    message = refused(
        capsys, triangulate_argv(model_dir, database, image_dir, tmp_path / "out", "--threads", 0)
    )
    assert message == "--threads 0: must be at least 1, or -1 for all cores"
    assert not (tmp_path / "out").exists()


def test_a_file_as_image_folder_is_named_a_file(capsys, tmp_path, grid_db):
    model_dir, database, _ = three_view_scene(tmp_path / "scene")
    photo = grid_db.image_dir / grid_db.names[1]
    message = refused(capsys, triangulate_argv(model_dir, database, photo, tmp_path / "out"))
    assert message == f"{photo}: is a file, not the folder of the images"
    message = refused(capsys, ["refine", "--database", grid_db.database, "--image-path", photo, "--quiet"])
    assert message == f"{photo}: is a file, not the folder of the images"


@pytest.mark.parametrize("kind", ["folder", "empty"])
def test_a_folder_or_empty_weights_file_is_named_so(capsys, grid_db, tmp_path, kind):
    weights = tmp_path / "w.pt"
    if kind == "folder":
        weights.mkdir()
    else:
        weights.write_bytes(b"")
    message = refused(
        capsys,
        ["refine", "--database", grid_db.database, "--image-path", grid_db.image_dir, "--weights", weights],
    )
    assert (
        message
        == {
            "folder": f"{weights}: is a folder, not a weights file (.pt of ours or an official .pth)",
            "empty": f"{weights}: the weights file is empty (0 bytes; an interrupted copy?)",
        }[kind]
    )


def test_average_weights_output_folder_is_refused(capsys, tmp_path):
    """--output existing_dir wrote existing_dir.pt beside it."""
    a, b = random_weights(tmp_path, "a", 1), random_weights(tmp_path, "b", 2)
    folder = tmp_path / "soups"
    folder.mkdir()
    before = fingerprint(tmp_path)
    message = refused(capsys, ["average-weights", a, b, "--output", folder])
    assert message == f"{folder}: --output is a folder; name the weights file, e.g. {folder / 'soup.pt'}"
    assert fingerprint(tmp_path) == before and not Path(f"{folder}.pt").exists()


def test_outputs_in_a_read_only_folder_are_one_line(tmp_path, grid_db):
    """refine-hloc --output RO/out.h5 and average-weights --output RO/s.pt gave tracebacks (OSError,
    RuntimeError); refine --output RO/out.db told to 'pass --output'."""
    a, b = random_weights(tmp_path, "a", 1), random_weights(tmp_path, "b", 2)
    read_only = tmp_path / "ro"
    read_only.mkdir()
    os.chmod(read_only, 0o555)
    try:
        for out, command in (
            (read_only / "s.pt", ["average-weights", str(a), str(b), "--output", str(read_only / "s.pt")]),
            (
                read_only / "out.db",
                cli(grid_db.database, grid_db.image_dir, "--output", read_only / "out.db")[3:],
            ),
            (
                read_only / "out.h5",
                ["refine-hloc", "--features", str(a), "--matches", str(b), "--pairs", str(a)]
                + ["--image-path", str(grid_db.image_dir), "--output", str(read_only / "out.h5")],
            ),
        ):
            done = unprivileged([sys.executable, "-m", "xrefine_sfm", *command])
            assert (done.returncode, done.stderr) == (
                2,
                f"xrefine-sfm {command[0]}: error: {out}: cannot write in the folder {read_only} (no permission)\n",
            )
        assert not list(read_only.iterdir())
    finally:
        os.chmod(read_only, 0o755)


def test_pending_changes_of_a_wal_database_in_a_read_only_folder_are_named(grid_db, tmp_path):
    """A -wal file with changes in a read-only folder cannot be read (SQLite needs a -shm file): the
    message says so, where it said 'the database is read-only; pass --output' to a run with --output."""
    database = grid_db.database
    writer = sqlite3.connect(database)
    writer.execute("PRAGMA journal_mode=WAL")
    writer.execute("PRAGMA wal_autocheckpoint=0")
    writer.execute("UPDATE images SET name = name")
    writer.commit()
    wal = Path(f"{database}-wal")
    saved = wal.read_bytes()
    writer.close()  # (removes the -wal after a checkpoint: put it back, as a killed COLMAP leaves it)
    wal.write_bytes(saved)
    Path(f"{database}-shm").unlink(missing_ok=True)
    os.chmod(database.parent, 0o555)
    try:
        done = unprivileged(cli(database, grid_db.image_dir, "--output", tmp_path / "out.db"))
    finally:
        os.chmod(database.parent, 0o755)
    assert done.returncode == 2 and done.stderr.strip() == (
        f"xrefine-sfm refine: error: {database}: cannot read it in the read-only folder {database.parent}: "
        f"its {wal.name} file holds changes that SQLite reads only with a -shm file it cannot create "
        f"there; copy the database with its {wal.name} to a folder you can write"
    )


@pytest.mark.parametrize("extra", [["--dry-run"], ["--output", "OUT"]])
def test_dry_runs_and_outputs_remove_stale_copies_too(grid_db, tmp_path, extra):
    """Only the next in-place run removed the database-sized copy a killed run leaves next to it."""
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    stale = grid_db.database.parent / f".{grid_db.database.name}.{ended.pid}.ab_12.xrefine-tmp"
    stale.write_bytes(b"x" * 100)
    extra = [str(tmp_path / "out.db") if e == "OUT" else e for e in extra]
    done = subprocess.run(cli(grid_db.database, grid_db.image_dir, *extra), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert not stale.exists() and f"removed {stale}, left by a run that ended" in done.stderr


@pytest.mark.parametrize("mode", ["DELETE", "WAL"])
def test_a_read_only_folder_is_named_as_the_folder(grid_db, mode):
    """In place, a writable database in a read-only folder: the folder is what cannot be written."""
    database = grid_db.database
    sqlite3.connect(database).execute(f"PRAGMA journal_mode={mode}").close()
    os.chmod(database.parent, 0o555)
    try:
        done = unprivileged(cli(database, grid_db.image_dir))
    finally:
        os.chmod(database.parent, 0o755)
    assert done.returncode == 2 and done.stderr.strip() == (
        f"xrefine-sfm refine: error: {database}: cannot write in the folder {database.parent} (no "
        "permission); pass --output to write elsewhere"
    )


def test_hloc_features_are_not_called_a_database(capsys, grid_scene, tmp_path):
    """An hloc features file without keypoints was 'the database has no keypoints'."""
    from hloc_files import write_hloc_arrays

    names = [grid_scene.names[i] for i in sorted(grid_scene.names)]
    empty = np.zeros((0, 2), np.float32)
    hloc = write_hloc_arrays(
        tmp_path,
        grid_scene.image_dir,
        {n: empty for n in names},
        {(names[0], names[1]): np.zeros((0, 2), int)},
    )
    message = refused(
        capsys,
        ["refine-hloc", "--features", hloc.features, "--matches", hloc.matches, "--pairs", hloc.pairs]
        + ["--image-path", grid_scene.image_dir, "--output", tmp_path / "out.h5", "--quiet"],
    )
    assert message == f"{hloc.features}: no keypoints (run feature extraction first)"
