"""The user's database is never corrupted or lost: backup, --output, dry run, a concurrent reader, a kill."""

from __future__ import annotations

import os
import sqlite3
import stat
import subprocess
import sys
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap
import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.colmap.database import create_database
from xrefine_sfm.refinement.engine import RefineOptions, refine_database


def same_keypoints(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if "xrefine-tmp" in p.name)


def test_in_place_keeps_a_backup_and_the_permissions(grid_db, default_model, read_db):
    db = grid_db.database
    os.chmod(db, 0o640)
    original = db.read_bytes()
    report = refine_database(db, grid_db.image_dir, options=RefineOptions(quiet=True), model=default_model)
    backup = Path(f"{db}.bak")
    assert report.backup == str(backup) and backup.read_bytes() == original
    assert not same_keypoints(read_db(db).keypoints, read_db(backup).keypoints)
    assert stat.S_IMODE(db.stat().st_mode) == 0o640
    assert leftovers(db.parent) == [] and not Path(f"{db}-wal").exists()
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)


def test_no_backup(grid_db, default_weights):
    report = refine_database(
        grid_db.database, grid_db.image_dir, backup=False, quiet=True, weights=default_weights, batch_size=100
    )
    assert report.keypoints_refined > 0 and report.backup is None
    assert files(grid_db.database.parent) == ["database.db"]


def test_output_leaves_the_input_untouched(grid_db, default_model, tmp_path, read_db):
    db = grid_db.database
    before = (db.read_bytes(), db.stat().st_mtime_ns)
    out = tmp_path / "refined.db"
    refine_database(db, grid_db.image_dir, out, RefineOptions(quiet=True), default_model)
    assert (db.read_bytes(), db.stat().st_mtime_ns) == before
    assert not Path(f"{db}.bak").exists() and leftovers(tmp_path) == [] and leftovers(db.parent) == []
    assert not same_keypoints(read_db(out).keypoints, grid_db.keypoints)
    with pytest.raises(XRefineError, match="is the --database input"):
        refine_database(db, grid_db.image_dir, db, RefineOptions(quiet=True), default_model)
    with pytest.raises(XRefineError, match="does not exist"):
        refine_database(
            db, grid_db.image_dir, tmp_path / "no" / "out.db", RefineOptions(quiet=True), default_model
        )


def test_dry_run_writes_nothing(grid_db, capsys):
    from xrefine_sfm.cli import main

    db = grid_db.database
    before = (db.read_bytes(), db.stat().st_mtime_ns, files(db.parent))
    assert (
        main(
            ["refine", "--database", str(db), "--image-path", str(grid_db.image_dir), "--dry-run", "--quiet"]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "tracks over 5 images" in printed and "dry run: nothing refined or written" in printed
    assert (db.read_bytes(), db.stat().st_mtime_ns, files(db.parent)) == before


def files(folder: Path) -> list[str]:
    """File names, without the empty -wal/-shm that SQLite leaves after a read-only reader of a WAL database."""
    return sorted(
        p.name
        for p in folder.iterdir()
        if not (p.name.endswith("-shm") or (p.name.endswith("-wal") and p.stat().st_size == 0))
    )


def test_an_open_reader_blocks_the_replacement_but_keeps_the_result(grid_db, default_model, read_db):
    """Another process with the database open would later apply its WAL to the replaced file."""
    db = grid_db.database
    original = db.read_bytes()
    code = (
        "import sqlite3, sys, time; c = sqlite3.connect(sys.argv[1]); c.execute('SELECT 1 FROM images')"
        ".fetchall(); print('open', flush=True); time.sleep(60)"
    )
    reader = subprocess.Popen([sys.executable, "-c", code, str(db)], stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout.readline().strip() == "open"
        with pytest.raises(XRefineError, match="another process has the database open") as error:
            refine_database(db, grid_db.image_dir, options=RefineOptions(quiet=True), model=default_model)
    finally:
        reader.kill()
        reader.wait()
    assert db.read_bytes() == original and not Path(f"{db}.bak").exists()
    kept = Path(str(error.value).rsplit(" at ", 1)[1])
    assert kept.exists() and not same_keypoints(read_db(kept).keypoints, grid_db.keypoints)


@pytest.mark.slow
def test_a_killed_run_leaves_the_old_or_the_new_database(grid_scene, default_weights, tmp_path, read_db):
    """SIGKILL at random moments of a run and right after the log says writing started: the database always
    opens and holds either the original or the completely refined keypoints (those of an uninterrupted run)."""

    def start(k: int):
        run = grid_scene.copy_to(tmp_path / f"run{k}")
        command = [
            sys.executable,
            "-m",
            "xrefine_sfm",
            "refine",
            "--database",
            str(run.database),
            "--image-path",
            str(run.image_dir),
            "--weights",
            str(default_weights),
        ]
        return run, subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)

    began = time.perf_counter()
    complete, proc = start(0)
    proc.communicate()
    full_run = time.perf_counter() - began
    assert proc.returncode == 0
    refined, original = read_db(complete.database).keypoints, grid_scene.keypoints
    assert not same_keypoints(refined, original)
    moments = [*np.random.default_rng(0).uniform(0.3, 1.0, 5) * full_run, "writing"]
    states = []
    for k, moment in enumerate(moments, start=1):
        run, proc = start(k)
        if moment == "writing":
            for line in proc.stderr:
                if "writing" in line:
                    break
        else:
            time.sleep(moment)
        proc.kill()
        proc.wait()
        with sqlite3.connect(f"file:{run.database}?mode=ro", uri=True) as conn:
            assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        now = read_db(run.database).keypoints
        state = "old" if same_keypoints(now, original) else "new" if same_keypoints(now, refined) else "mixed"
        assert state != "mixed", moment
        assert state == "old" or Path(f"{run.database}.bak").exists()
        states.append(state)
    assert "old" in states, states  # the kills did interrupt runs


def test_a_database_without_matches_is_copied_unchanged(grid_scene, default_model, tmp_path, read_db):
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, 500.0, 400, 300)
    db = tmp_path / "unmatched.db"
    create_database(db, [camera], [(i, n, 1) for i, n in grid_scene.names.items()], grid_scene.keypoints)
    report = refine_database(
        db, grid_scene.image_dir, tmp_path / "out.db", RefineOptions(quiet=True), default_model
    )
    assert report.num_tracks == 0 and report.keypoints_refined == 0 and report.shift_px_median is None
    assert same_keypoints(read_db(tmp_path / "out.db").keypoints, grid_scene.keypoints)
