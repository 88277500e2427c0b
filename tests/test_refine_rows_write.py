"""`refine --write rows` (issue 35): a run in place that changes the keypoints rows in one SQLite transaction
instead of copying the whole file, keeping the rows it replaced in NAME.keypoints.bak.

Every promise of the whole-file write is checked again here: the original kept (restored byte for byte by
`restore-keypoints`), original-or-complete after a SIGKILL in the middle of the transaction (rollback journal
and WAL, with changed pages already in the file), other processes refused with the result kept, the journal
mode and schema kept. All runs use the shipped default weights and one thread."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from contextlib import closing
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pytest
from test_refine_safety_writes import refine  # `refine` on one thread, in this process

from xrefine_sfm import XRefineError
from xrefine_sfm.cli import main
from xrefine_sfm.colmap import atomic
from xrefine_sfm.colmap import database as database_module
from xrefine_sfm.colmap.atomic import DatabaseUpdate, restore_keypoints

RUN = {"time": "2026-01-01T00:00:00+00:00", "version": "test", "options": "{}", "keypoints_refined": 1}


def restore(capsys, database: Path, source: Path) -> tuple[int, list[str]]:
    capsys.readouterr()
    code = main(["restore-keypoints", "--database", str(database), "--from", str(source), "--quiet"])
    return code, capsys.readouterr().err.strip().splitlines()


def set_journal_mode(path: Path, mode: str) -> None:
    with closing(sqlite3.connect(path)) as conn:
        conn.execute(f"PRAGMA journal_mode={mode}")


def dump(path: Path) -> list[str]:
    """Every table's schema and rows as SQL (blobs byte for byte), read without changing the file."""
    with closing(sqlite3.connect(path)) as conn:
        return list(conn.iterdump())


def keypoint_rows(path: Path) -> dict[int, tuple]:
    with closing(sqlite3.connect(path)) as conn:
        return {r[0]: r[1:] for r in conn.execute("SELECT image_id, rows, cols, data FROM keypoints")}


def not_keypoints(lines: list[str]) -> list[str]:
    return [line for line in lines if 'INTO "keypoints"' not in line and "xrefine_runs" not in line]


def header_mode(path: Path) -> str:
    return "wal" if path.read_bytes()[18:20] == b"\x02\x02" else "rollback"


def others(folder: Path, name: str) -> list[str]:
    """Files next to the database but its own and SQLite's empty side files."""
    return sorted(
        p.name for p in folder.iterdir() if p.name != name and not p.name.endswith(("-shm", "-wal"))
    )


@pytest.mark.parametrize("mode", ["DELETE", "WAL"])
def test_rows_refines_in_place_and_the_backup_restores_the_original(capsys, grid_db, mode):
    db = grid_db.database
    set_journal_mode(db, mode)
    original, size, before = dump(db), db.stat().st_size, keypoint_rows(db)
    code, err, out = refine(capsys, db, grid_db.image_dir, "--write", "rows")
    assert code == 0, err
    backup = Path(f"{db}.keypoints.bak")
    assert others(db.parent, db.name) == [backup.name]  # no whole-file NAME.bak, no working copy left
    assert f"restore-keypoints --database {db} --from {backup}" in out
    refined = dump(db)
    assert not_keypoints(refined) == not_keypoints(original)  # descriptors, matches, ... bit-identical
    after = keypoint_rows(db)
    changed = [i for i in after if after[i] != before[i]]
    assert changed and all(after[i][:2] == before[i][:2] for i in after)  # as many keypoints, columns
    assert header_mode(db) == ("wal" if mode == "WAL" else "rollback")
    assert db.stat().st_size <= size + 2 * 4096  # rows overwritten in place; a page for the runs table
    with closing(sqlite3.connect(db)) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        assert conn.execute("SELECT count(*) FROM xrefine_runs").fetchone() == (1,)
    with closing(sqlite3.connect(backup)) as conn:  # only the rows this run replaced, and of them x, y
        stored = conn.execute("SELECT image_id, rows, data, length(xy) FROM keypoints").fetchall()
    assert sorted(i for i, *_ in stored) == sorted(changed)
    assert all(data is None and size == rows * 2 * 4 for _, rows, data, size in stored)
    assert restore(capsys, db, backup) == (0, [])
    assert dump(db) == original  # keypoints byte for byte, the run's record and table gone
    assert refine(capsys, db, grid_db.image_dir, "--write", "rows")[0] == 0  # not refused as refined


def test_auto_copies_small_databases_and_writes_rows_of_large_ones(capsys, grid_db, monkeypatch):
    db = grid_db.database
    assert refine(capsys, db, grid_db.image_dir)[0] == 0
    assert others(db.parent, db.name) == ["database.db.bak"]  # small: today's whole-file copy
    monkeypatch.setattr(atomic, "COPY_LIMIT_BYTES", db.stat().st_size - 1)
    assert refine(capsys, db, grid_db.image_dir, "--refine-again")[0] == 0
    assert others(db.parent, db.name) == ["database.db.bak", "database.db.keypoints.bak"]


def test_a_dry_run_with_rows_copies_nothing(capsys, grid_db, monkeypatch):
    def no_copy(*_):
        raise AssertionError("a copy was made")

    monkeypatch.setattr(atomic, "snapshot", no_copy)
    before = grid_db.database.read_bytes()
    code, err, out = refine(capsys, grid_db.database, grid_db.image_dir, "--write", "rows", "--dry-run")
    assert code == 0 and "dry run" in out, err
    assert grid_db.database.read_bytes() == before and others(grid_db.database.parent, "database.db") == []


def hold(path: Path, transaction: bool) -> subprocess.Popen:
    """Another process with the database open (idle, or inside a read transaction)."""
    begin = "c.execute('BEGIN'); " if transaction else ""
    code = (
        "import sqlite3, sys, time; c = sqlite3.connect(sys.argv[1], isolation_level=None); "
        f"{begin}c.execute('SELECT count(*) FROM images').fetchall(); print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


@pytest.mark.parametrize(("mode", "transaction"), [("WAL", False), ("WAL", True), ("DELETE", True)])
def test_another_process_with_the_database_open_is_refused_and_the_result_kept(
    capsys, grid_db, monkeypatch, mode, transaction
):
    monkeypatch.setattr(database_module, "LOCK_TIMEOUT_S", 0.3)
    db = grid_db.database
    set_journal_mode(db, mode)
    original = dump(db)
    reader = hold(db, transaction)
    try:
        code, err, _ = refine(capsys, db, grid_db.image_dir, "--write", "rows")
    finally:
        reader.kill()
        reader.wait()
    assert code == 2 and len(err) == 1 and "another process has the database open" in err[0], err
    kept = Path(f"{db}.refined-keypoints")
    assert f"the refined keypoints are in {kept}" in err[0]
    assert dump(db) == original and others(db.parent, db.name) == [kept.name]
    assert restore(capsys, db, kept) == (0, [])  # written once the other process is gone, as the run would
    rows = keypoint_rows(db)
    with closing(sqlite3.connect(kept)) as conn:
        kept_rows = conn.execute("SELECT image_id, rows, cols, data FROM keypoints")
        assert {r[0]: r[1:] for r in kept_rows}.items() <= rows.items()
    with closing(sqlite3.connect(db)) as conn:
        assert conn.execute("SELECT version FROM xrefine_runs").fetchall() != []
    assert restore(capsys, db, Path(f"{db}.keypoints.bak")) == (0, [])
    assert dump(db) == original


def test_restore_refuses_another_database_and_an_open_one(capsys, grid_db, grid_scene, tmp_path, monkeypatch):
    monkeypatch.setattr(database_module, "LOCK_TIMEOUT_S", 0.3)
    db = grid_db.database
    assert refine(capsys, db, grid_db.image_dir, "--write", "rows")[0] == 0
    backup = Path(f"{db}.keypoints.bak")
    other = grid_scene.copy_to(tmp_path / "other").database
    with closing(sqlite3.connect(other)) as conn:
        conn.execute("UPDATE images SET name = 'renamed.png' WHERE image_id = 2")
        conn.commit()
    before = dump(other)
    code, err = restore(capsys, other, backup)
    assert code == 2 and len(err) == 1 and "not a keypoints file of this database" in err[0], err
    assert dump(other) == before
    refined = dump(db)
    set_journal_mode(db, "WAL")
    reader = hold(db, transaction=False)
    try:
        code, err = restore(capsys, db, backup)
    finally:
        reader.kill()
        reader.wait()
    assert code == 2 and err == [
        f"xrefine-sfm restore-keypoints: error: {db}: another process has the database open; close it and retry"
    ]
    assert dump(db) == refined
    with pytest.raises(XRefineError, match="not a keypoints file written by xrefine-sfm"):
        restore_keypoints(db, other)


def test_a_backup_of_x_y_refuses_a_row_changed_otherwise(capsys, sift_scene, tmp_path):
    """The backup keeps x, y and the blob's digest: if another column changed since, the old blob cannot be
    rebuilt, and the restore says so and writes nothing."""
    db = sift_scene.copy_to(tmp_path / "sift").database
    assert refine(capsys, db, sift_scene.image_dir, "--write", "rows")[0] == 0
    with closing(sqlite3.connect(db)) as conn:
        rows, cols, data = conn.execute(
            "SELECT rows, cols, data FROM keypoints WHERE image_id = 1"
        ).fetchone()
        kps = np.frombuffer(data, np.float32).reshape(rows, cols).copy()
        kps[0, 2] += 1.0  # a shape column
        conn.execute("UPDATE keypoints SET data = ? WHERE image_id = 1", (kps.tobytes(),))
        conn.commit()
    before = dump(db)
    code, err = restore(capsys, db, Path(f"{db}.keypoints.bak"))
    assert code == 2 and len(err) == 1 and "changed since that run beyond their x, y" in err[0], err
    assert dump(db) == before


CRASHING_WRITER = """
import sys, time
import numpy as np
from xrefine_sfm.colmap.atomic import DatabaseUpdate

database, stop = sys.argv[1], int(sys.argv[2])
run = {run!r}
with DatabaseUpdate(database, write="rows") as update:
    update._lock.execute("PRAGMA cache_size=2")  # changed pages go to the file before the commit
    ids = [r[0] for r in update._lock.execute("SELECT image_id FROM keypoints ORDER BY image_id")]

    def change(image_id, kps):
        if stop < len(ids) and image_id == ids[stop]:
            print("writing", flush=True)
            time.sleep(60)
        out = kps.copy()
        out[:, :2] += 0.25
        return out

    update.write(ids, change, run)
print("written", flush=True)
time.sleep(60)
"""


@pytest.mark.parametrize("mode", ["DELETE", "WAL"])
def test_a_write_killed_midway_leaves_the_original_and_a_finished_one_the_new_rows(grid_db, tmp_path, mode):
    """SIGKILL inside the transaction, after changed pages of earlier images reached the file (or the WAL),
    and after the commit: the database opens intact with all old rows, or all new ones."""
    script = tmp_path / "writer.py"
    script.write_text(CRASHING_WRITER.format(run=RUN))
    set_journal_mode(grid_db.database, mode)
    original = keypoint_rows(grid_db.database)
    expected = {
        i: (r, c, (np.frombuffer(d, np.float32).reshape(r, c) + np.float32([0.25, 0.25])).tobytes())
        for i, (r, c, d) in original.items()
    }
    for stop, state in ((len(original) - 1, "old"), (len(original), "new")):
        db = grid_db.copy_to(tmp_path / f"{mode}_{stop}").database
        size = db.read_bytes()
        proc = subprocess.Popen(
            [sys.executable, str(script), str(db), str(stop)], stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout.readline().strip() == ("writing" if state == "old" else "written")
        finally:
            proc.kill()
            proc.wait()
        if state == "old":  # the kill did land in the middle of a change of the file
            journal = Path(f"{db}-journal" if mode == "DELETE" else f"{db}-wal")
            assert journal.exists() and journal.stat().st_size > 0
            assert mode == "WAL" or db.read_bytes() != size
            staging = [p.name for p in db.parent.glob("*xrefine-tmp")]  # the backup being written
            assert len(staging) == 1 and staging[0].startswith(f".{db.name}.keypoints.bak.")
        with closing(sqlite3.connect(db)) as conn:
            assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
            runs = conn.execute("SELECT name FROM sqlite_master WHERE name = 'xrefine_runs'").fetchall()
        assert keypoint_rows(db) == (original if state == "old" else expected)
        assert bool(runs) == (state == "new")
        assert Path(f"{db}.keypoints.bak").exists() == (state == "new")
        with DatabaseUpdate(db, write="rows"):  # the next run removes what the killed one left
            pass
        assert not list(db.parent.glob("*xrefine-tmp*"))


def test_an_update_refuses_an_unknown_write_mode(grid_db):
    with pytest.raises(XRefineError, match="--write fast: choose from auto, copy, rows"):
        DatabaseUpdate(grid_db.database, write="fast")


def test_looking_for_other_processes_keeps_our_own_lock(grid_db):
    """Closing any descriptor of a file drops every POSIX lock this process holds on it: the check reads
    the kernel's lock table instead of opening the database, so our write lock still keeps writers out."""
    from xrefine_sfm.colmap.keypoints_rows import others_have_open

    db = grid_db.database
    set_journal_mode(db, "DELETE")
    with closing(sqlite3.connect(db, isolation_level=None)) as ours:
        ours.execute("BEGIN IMMEDIATE")
        assert not others_have_open(db)
        code = "import sqlite3, sys; sqlite3.connect(sys.argv[1], timeout=0.2).execute('BEGIN IMMEDIATE')"
        writer = subprocess.run([sys.executable, "-c", code, str(db)], capture_output=True, text=True)
        assert writer.returncode != 0 and "database is locked" in writer.stderr
        reader = hold(db, transaction=True)
        try:
            assert others_have_open(db)
        finally:
            reader.kill()
            reader.wait()


@pytest.mark.parametrize("write", ["copy", "rows"])
def test_the_write_lock_holds_for_the_whole_run(grid_db, write):
    """In place, no other process commits between the start of a run and its write (rollback journal: a
    check that opened and closed the file would have dropped the lock)."""
    db = grid_db.database
    set_journal_mode(db, "DELETE")
    code = "import sqlite3, sys; sqlite3.connect(sys.argv[1], timeout=0.2).execute('BEGIN IMMEDIATE')"
    with DatabaseUpdate(db, write=write):
        writer = subprocess.run([sys.executable, "-c", code, str(db)], capture_output=True, text=True)
    assert writer.returncode != 0 and "database is locked" in writer.stderr
