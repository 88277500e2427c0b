"""What `refine` writes, and what it refuses to write (issue 24): an existing backup, an already refined database,
outputs that exist or that SQLite would delete, symlinks, read-only files, other processes, stale copies.

All runs use the shipped default weights and one thread."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import sys
from contextlib import closing
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.cli import main
from xrefine_sfm.colmap import database as database_module
from xrefine_sfm.colmap.atomic import DatabaseUpdate
from xrefine_sfm.network.weights import shipped_weights
from xrefine_sfm.refinement import engine as refine_module
from xrefine_sfm.refinement.engine import DEFAULT_WEIGHTS, refine_database


def refine_argv(database: Path, image_dir: Path, *extra) -> list[str]:
    """`refine` on one thread, quiet, with ``extra`` options."""
    return [
        "refine",
        "--database",
        str(database),
        "--image-path",
        str(image_dir),
        "--threads",
        "1",
        "--quiet",
        *map(str, extra),
    ]


def refine(capsys, database: Path, image_dir: Path, *extra) -> tuple[int, list[str], str]:
    """`xrefine-sfm refine` in this process: exit code, stderr lines, stdout."""
    capsys.readouterr()
    code = main(refine_argv(database, image_dir, *extra))
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines(), captured.out


def refused(capsys, database: Path, image_dir: Path, *extra) -> str:
    """Run, expect the one-line error and nothing written next to the database; return the message."""
    before = database.read_bytes(), database.stat().st_mtime_ns
    siblings = set(database.parent.iterdir())
    code, err, _ = refine(capsys, database, image_dir, *extra)
    assert code == 2 and len(err) == 1 and err[0].startswith("xrefine-sfm refine: error: "), err
    assert (database.read_bytes(), database.stat().st_mtime_ns) == before
    assert {
        p.name for p in set(database.parent.iterdir()) - siblings if not p.name.endswith(("-wal", "-shm"))
    } == set()
    return err[0]


def runs(path: Path) -> list[dict]:
    with sqlite3.connect(f"file:{path}?mode=ro&immutable=1", uri=True) as conn:
        if not conn.execute("SELECT 1 FROM sqlite_master WHERE name = 'xrefine_runs'").fetchone():
            return []
        cursor = conn.execute("SELECT * FROM xrefine_runs ORDER BY run_id")
        return [dict(zip([d[0] for d in cursor.description], row)) for row in cursor]


def header_mode(path: Path) -> str:
    return "wal" if path.read_bytes()[18:20] == b"\x02\x02" else "rollback"


def set_journal_mode(path: Path, mode: str) -> None:
    conn = sqlite3.connect(path)
    conn.execute(f"PRAGMA journal_mode={mode}")
    conn.close()


def keypoints_of(read_db, path: Path) -> dict:
    return read_db(path).keypoints


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_refining_twice_needs_refine_again_and_never_replaces_a_backup(capsys, grid_db, read_db):
    db, images = grid_db.database, grid_db.image_dir
    original = db.read_bytes()
    code, _, out = refine(capsys, db, images)
    assert code == 0 and f"kept as {db}.bak" in out
    once = db.read_bytes()
    assert Path(f"{db}.bak").read_bytes() == original
    message = refused(capsys, db, images)
    assert f"{db}: already refined by xrefine-sfm" in message and "--refine-again" in message
    code, _, out = refine(capsys, db, images, "--refine-again")
    assert code == 0 and f"kept as {db}.bak.1" in out
    assert Path(f"{db}.bak").read_bytes() == original and Path(f"{db}.bak.1").read_bytes() == once
    recorded = runs(db)
    assert [r["run_id"] for r in recorded] == [1, 2] and runs(Path(f"{db}.bak")) == []
    weights = shipped_weights()[DEFAULT_WEIGHTS]
    assert all(r["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest() for r in recorded)
    assert all(
        r["keypoints_refined"] > 0 and r["keypoints_total"] == sum(map(len, grid_db.keypoints.values()))
        for r in recorded
    )
    assert json.loads(recorded[1]["options"])["refine_again"] is True
    # COLMAP ignores the extra table: pycolmap opens the refined database and reads everything.
    dump = read_db(db)
    assert dump.images == grid_db.names and not same(dump.keypoints, grid_db.keypoints)


def test_output_records_the_run_and_is_recognised(capsys, grid_db, tmp_path, read_db):
    out, report = tmp_path / "refined.db", tmp_path / "report.json"
    assert refine(capsys, grid_db.database, grid_db.image_dir, "--output", out, "--report", report)[0] == 0
    assert runs(grid_db.database) == [] and len(runs(out)) == 1
    assert runs(out)[0]["keypoints_refined"] == json.loads(report.read_text())["keypoints_refined"] > 0
    message = refused(capsys, out, grid_db.image_dir, "--output", tmp_path / "twice.db")
    assert "already refined" in message and not (tmp_path / "twice.db").exists()


def test_a_run_that_refines_nothing_writes_nothing(capsys, grid_db):
    with sqlite3.connect(grid_db.database) as conn:
        conn.execute("DELETE FROM two_view_geometries")
    db = grid_db.database
    before = db.read_bytes(), db.stat().st_mtime_ns, sorted(os.listdir(db.parent))
    code, _, out = refine(capsys, db, grid_db.image_dir)
    assert code == 0 and f"nothing refined: {db} was not written" in out
    assert (db.read_bytes(), db.stat().st_mtime_ns, sorted(os.listdir(db.parent))) == before


def test_a_database_replaced_during_the_run_is_not_replaced_again(grid_db, tmp_path):
    """A second run that opened the database just before the first replaced it: it must not commit."""
    db = grid_db.database
    other = tmp_path / "other.db"
    shutil.copyfile(db, other)  # (another run's result)
    with DatabaseUpdate(db) as update:
        os.replace(other, db)  # the first run commits while this one works
        with pytest.raises(XRefineError, match="was replaced by another process during this run") as error:
            update.commit({"time": "t", "version": "v", "options": "{}", "keypoints_refined": 1})
    assert not Path(f"{db}.bak").exists()
    assert Path(str(error.value).rsplit(" at ", 1)[1]).is_file()


@pytest.mark.parametrize(
    "case",
    [
        "report folder",
        "report exists",
        "output exists",
        "output -wal",
        "output -journal",
        "output is the input",
        "output folder",
        "model is a file",
    ],
)
def test_outputs_are_checked_before_any_work(capsys, grid_db, tmp_path, monkeypatch, case):
    def no_work(*_):
        raise AssertionError("the network was loaded before the outputs were checked")

    monkeypatch.setattr(refine_module, "load_network", no_work)
    text = tmp_path / "notes.txt"
    text.write_text("keep me")
    (tmp_path / "alias.db").symlink_to(grid_db.database)
    (tmp_path / "folder").mkdir()
    extra, expected = {
        "report folder": (["--report", tmp_path / "no" / "r.json"], "the --report folder"),
        "report exists": (["--report", text], "already exists; pass --overwrite"),
        "output exists": (["--output", text], "already exists; pass --overwrite"),
        "output -wal": (["--output", tmp_path / "out.db-wal"], "side file"),
        "output -journal": (["--output", tmp_path / "out.db-journal"], "side file"),
        "output is the input": (["--output", tmp_path / "alias.db"], "is the --database input"),
        "output folder": (["--output", tmp_path / "folder"], "is a folder"),
        "model is a file": (
            ["--output-model", text / "model", "--tracks-from", tmp_path / "folder"],
            "is a file",
        ),
    }[case]
    message = refused(capsys, grid_db.database, grid_db.image_dir, *extra)
    assert expected in message and f"error: {extra[1]}: " in message
    assert text.read_text() == "keep me" and not (tmp_path / "out.db-wal").exists()


def test_overwrite_replaces_an_existing_output(capsys, grid_db, tmp_path, read_db):
    out = tmp_path / "out.db"
    out.write_text("old")
    assert refine(capsys, grid_db.database, grid_db.image_dir, "--output", out, "--overwrite")[0] == 0
    assert not same(keypoints_of(read_db, out), grid_db.keypoints) and len(runs(out)) == 1


def test_in_place_through_a_symlink_refines_the_file_it_points_to(capsys, grid_db, tmp_path, read_db):
    real = grid_db.database
    original = real.read_bytes()
    link = tmp_path / "link.db"
    link.symlink_to(real)
    code, _, out = refine(capsys, link, grid_db.image_dir)
    assert code == 0 and f"kept as {real}.bak" in out
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert not same(keypoints_of(read_db, real), grid_db.keypoints)
    backup = Path(f"{real}.bak")
    assert not backup.is_symlink() and backup.read_bytes() == original
    assert not Path(f"{link}.bak").exists()


def unprivileged(command: list[str]) -> subprocess.CompletedProcess:
    """``command`` in a process that file permissions apply to (root without its override capabilities)."""
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("root without setpriv: cannot test read-only files")
        command = [
            "setpriv",
            "--bounding-set=-dac_override,-dac_read_search",
            "--inh-caps=-all",
            "--",
            *command,
        ]
    return subprocess.run(
        command, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"}
    )


def cli(database: Path, image_dir: Path, *extra) -> list[str]:
    return [sys.executable, "-m", "xrefine_sfm", *refine_argv(database, image_dir, *extra)]


def test_read_only_databases(grid_db, tmp_path, read_db):
    db, folder = grid_db.database, grid_db.database.parent
    original = db.read_bytes()
    os.chmod(db, 0o444)
    os.chmod(folder, 0o555)
    try:
        sanity = unprivileged([sys.executable, "-c", f"open({str(db)!r}, 'r+b')"])
        assert sanity.returncode != 0, "the permissions are not enforced in the child"
        out = tmp_path / "out.db"
        result = unprivileged(cli(db, grid_db.image_dir, "--output", out))
        assert result.returncode == 0, result.stderr
        assert not same(keypoints_of(read_db, out), grid_db.keypoints)
        os.chmod(folder, 0o755)
        result = unprivileged(cli(db, grid_db.image_dir))
        assert result.returncode == 2
        assert result.stderr.strip() == (
            f"xrefine-sfm refine: error: {db}: the database file is read-only; pass "
            "--output to write a refined copy elsewhere (or make it writable)"
        )
        assert db.read_bytes() == original and not Path(f"{db}.bak").exists()
        assert not [p for p in os.listdir(folder) if "xrefine" in p]
    finally:
        os.chmod(folder, 0o755)
        os.chmod(db, 0o644)


def hold_read_transaction(path: Path) -> subprocess.Popen:
    code = (
        "import sqlite3, sys, time; c = sqlite3.connect(sys.argv[1], isolation_level=None); c.execute('BEGIN'); "
        "c.execute('SELECT count(*) FROM images').fetchall(); print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


@pytest.mark.parametrize("mode", ["DELETE", "WAL"])
def test_a_reader_in_another_process_blocks_the_replacement(capsys, grid_db, monkeypatch, read_db, mode):
    monkeypatch.setattr(database_module, "LOCK_TIMEOUT_S", 0.3)
    db = grid_db.database
    set_journal_mode(db, mode)
    original = db.read_bytes()
    reader = hold_read_transaction(db)
    try:
        code, err, _ = refine(capsys, db, grid_db.image_dir)
    finally:
        reader.kill()
        reader.wait()
    assert (
        code == 2
        and len(err) == 1
        and "another process has the database open, so it is not replaced" in err[0]
    )
    assert db.read_bytes() == original and not Path(f"{db}.bak").exists()
    kept = Path(err[0].rsplit(" at ", 1)[1])
    assert kept.name == f"{db.name}.refined" and not same(keypoints_of(read_db, kept), grid_db.keypoints)


@pytest.mark.parametrize("mode", ["DELETE", "WAL"])
def test_the_journal_mode_is_kept(capsys, grid_db, tmp_path, mode):
    db = grid_db.database
    set_journal_mode(db, mode)
    expected = header_mode(db)
    assert expected == ("wal" if mode == "WAL" else "rollback")
    assert refine(capsys, db, grid_db.image_dir, "--output", tmp_path / "out.db")[0] == 0
    assert refine(capsys, db, grid_db.image_dir)[0] == 0
    assert header_mode(tmp_path / "out.db") == expected and header_mode(db) == expected


def test_stale_working_copies_of_ended_runs_are_removed(grid_db):
    folder, name = grid_db.database.parent, grid_db.database.name
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    running = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        stale = [
            folder / f".{name}.{ended.pid}.ab_12{suffix}" for suffix in (".xrefine-tmp", ".xrefine-tmp-wal")
        ]
        live = folder / f".{name}.{running.pid}.cd_34.xrefine-tmp"
        old = folder / f".{name}.ef56gh.xrefine-tmp"
        for path in (*stale, live, old):
            path.write_bytes(b"x" * 100)
        result = subprocess.run(cli(grid_db.database, grid_db.image_dir), capture_output=True, text=True)
    finally:
        running.kill()
        running.wait()
    assert result.returncode == 0, result.stderr
    err = result.stderr.splitlines()
    assert not any(p.exists() for p in stale) and live.exists() and old.exists()
    assert all(
        any(f"removed {p}, left by a run that ended (process {ended.pid})" in line for line in err)
        for p in stale
    )
    assert any(str(old) in line and "older version" in line for line in err)


def test_a_damaged_keypoint_blob_is_named(capsys, grid_db, tmp_path):
    with sqlite3.connect(grid_db.database) as conn:
        conn.execute("UPDATE keypoints SET data = substr(data, 1, 40) WHERE image_id = 2")
    rows = len(grid_db.keypoints[2])
    message = refused(capsys, grid_db.database, grid_db.image_dir, "--output", tmp_path / "out.db")
    assert message.endswith(
        f"{grid_db.database}: the keypoints of image 'view_02.png' are damaged: {rows} x 2 "
        f"floats need {rows * 8} bytes, the stored blob has 40"
    )
    assert not (tmp_path / "out.db").exists()


@pytest.mark.parametrize("threads", [-2, 0])
def test_threads_must_be_positive(capsys, grid_db, threads):
    message = refused(capsys, grid_db.database, grid_db.image_dir, "--threads", threads)
    assert f"--threads {threads}: must be at least 1" in message
    with pytest.raises(XRefineError, match=f"--threads {threads}"):
        refine_database(grid_db.database, grid_db.image_dir, threads=threads)


def make_colmap38_schema(database: Path) -> None:
    """Remove what COLMAP 4 added to the schema (colmap 3.8's own databases lack it)."""
    with closing(sqlite3.connect(database)) as conn:
        for table in ("rigs", "rig_sensors", "frames", "frame_data", "pose_priors"):
            conn.execute(f"DROP TABLE IF EXISTS {table}")
        for column in ("camera1", "camera2"):
            if column in {row[1] for row in conn.execute("PRAGMA table_info(two_view_geometries)")}:
                conn.execute(f"ALTER TABLE two_view_geometries DROP COLUMN {column}")
        conn.commit()


def test_an_older_schema_is_kept(capsys, grid_db):
    """A COLMAP 3.8 database came back in COLMAP 4's schema (pycolmap upgrades what it opens): tables added,
    columns added. Made here from the grid database by removing what COLMAP 4 added; after refinement only
    the keypoints' blobs and our xrefine_runs table differ."""
    make_colmap38_schema(grid_db.database)
    conn = sqlite3.connect(grid_db.database)
    tables = ("cameras", "images", "keypoints", "descriptors", "matches", "two_view_geometries")

    def contents(path: Path) -> tuple[dict, dict]:
        with sqlite3.connect(path) as c:
            schema = {name: sql for name, sql in c.execute("SELECT name, sql FROM sqlite_master")}
            rows = {t: c.execute(f"SELECT * FROM {t} ORDER BY 1").fetchall() for t in schema if t in tables}
        return schema, rows

    schema, rows = contents(grid_db.database)
    conn.close()
    assert refine(capsys, grid_db.database, grid_db.image_dir)[0] == 0
    schema_after, rows_after = contents(grid_db.database)
    assert {k: v for k, v in schema_after.items() if k != "xrefine_runs"} == schema
    assert {t: r for t, r in rows_after.items() if t != "keypoints"} == {
        t: r for t, r in rows.items() if t != "keypoints"
    }
    assert rows_after["keypoints"] != rows["keypoints"]
    assert [(i, r, c) for i, r, c, _ in rows_after["keypoints"]] == [
        (i, r, c) for i, r, c, _ in rows["keypoints"]
    ]
