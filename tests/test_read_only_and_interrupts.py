"""Crashes and refusals of issue 36 (items 9-11): a WAL database in a read-only folder, Ctrl-C during
eval-eth3d, tracebacks where a one-line error belongs. Each in its own process, as a user runs it."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import pytest
from test_outputs_never_inputs import fingerprint
from test_refine_safety_writes import cli, unprivileged
from test_triangulate import three_view_scene

REPO = Path(__file__).parents[1]


def read_only_wal_folder(database: Path) -> None:
    """The database in WAL mode, as COLMAP leaves it, with the empty -wal file a reader leaves, and its
    folder made read-only: SQLite cannot create the -shm file it needs to read the WAL."""
    conn = sqlite3.connect(database)
    assert conn.execute("PRAGMA journal_mode=WAL").fetchone()[0] == "wal"
    conn.close()
    Path(f"{database}-shm").unlink(missing_ok=True)
    Path(f"{database}-wal").write_bytes(b"")
    os.chmod(database.parent, 0o555)


@pytest.mark.parametrize("extra", [["--dry-run"], ["--output", "OUT"]])
def test_a_wal_database_in_a_read_only_folder_is_read(grid_db, tmp_path, read_db, extra):
    """Item 11: 'cannot read the database: unable to open database file' for --output and --dry-run."""
    database = grid_db.database
    read_only_wal_folder(database)
    try:
        before = fingerprint(database.parent)
        extra = [str(tmp_path / "out.db") if e == "OUT" else e for e in extra]
        done = unprivileged(cli(database, grid_db.image_dir, *extra))
        assert done.returncode == 0, done.stderr
        assert fingerprint(database.parent) == before
    finally:
        os.chmod(database.parent, 0o755)
    if "--output" in extra:
        assert len(read_db(tmp_path / "out.db").keypoints) == len(grid_db.keypoints)


def test_triangulate_reads_a_wal_database_in_a_read_only_folder(tmp_path):
    model_dir, database, image_dir = three_view_scene(tmp_path / "scene")
    read_only_wal_folder(database)
    try:
        before = fingerprint(database.parent)
        done = unprivileged(
            [sys.executable, "-m", "xrefine_sfm", "triangulate", "--reference-model", str(model_dir)]
            + ["--database", str(database), "--image-path", str(image_dir), "--output", str(tmp_path / "out")]
            + ["--verification", "none", "--quiet"]
        )
        assert done.returncode == 0, done.stderr
        assert fingerprint(database.parent) == before
    finally:
        os.chmod(database.parent, 0o755)


def test_a_read_only_run_leaves_no_side_files(grid_db, tmp_path):
    """Reading a WAL database nobody has open used to leave its -wal and -shm files behind (read-only
    connections do not remove them), which broke the next read once the folder was made read-only."""
    conn = sqlite3.connect(grid_db.database)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.close()
    before = fingerprint(grid_db.database.parent)
    done = subprocess.run(
        cli(grid_db.database, grid_db.image_dir, "--dry-run"), capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert fingerprint(grid_db.database.parent) == before
