"""Crashes and refusals of issue 36 (items 9-11): a WAL database in a read-only folder, Ctrl-C during
eval-eth3d, tracebacks where a one-line error belongs. Each in its own process, as a user runs it."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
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


QUERY_UNDER_SIGINT = """
import os, signal, sys, numpy as np
from scipy.spatial import cKDTree
from eval_eth3d.interrupts import sigint_deferred
rng = np.random.default_rng(0)
tree, points = cKDTree(rng.random((30000, 3))), rng.random((60000, 3))
finished = False
try:
    with sigint_deferred():
        os.kill(os.getpid(), signal.SIGINT)  # a real Ctrl-C, arriving as the query starts
        tree.query(points, k=4, workers=2)
        finished = True
except KeyboardInterrupt:
    print("interrupted, query finished:", finished, flush=True)
    sys.exit(130)
print("never interrupted", flush=True)
"""


def default_sigint() -> None:
    """In the child: Ctrl-C as in a terminal. A job that a shell starts in the background (as CI may run the
    suite) inherits an ignored SIGINT, and Python then installs no KeyboardInterrupt handler."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_after(command: list[str], line_start: str, delay: float) -> tuple[int, str]:
    """Run ``command``, send it SIGINT (a real Ctrl-C) ``delay`` seconds after a line starting with
    ``line_start`` appears on its stderr or stdout; its exit code and output."""
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO,
        bufsize=1,
        preexec_fn=default_sigint,
    )
    lines = []
    for line in process.stdout:
        lines.append(line)
        if line.lstrip("[0123456789: ").startswith(line_start) or line.startswith(line_start):
            time.sleep(delay)
            process.send_signal(signal.SIGINT)
            break
    output = "".join(lines) + process.stdout.read()
    return process.wait(timeout=120), output


def test_sigint_waits_for_the_threads_of_a_query():
    """Item 9's cause: Ctrl-C raised KeyboardInterrupt while SciPy's query threads ran on, and the
    interpreter freed the tree under them (exit -11). Deferred, it comes once the query has returned."""
    done = subprocess.run(
        [sys.executable, "-c", QUERY_UNDER_SIGINT],
        capture_output=True,
        text=True,
        cwd=REPO,
        preexec_fn=default_sigint,
    )
    assert (done.returncode, done.stdout) == (130, "interrupted, query finished: True\n"), done.stderr


def test_ctrl_c_during_eval_eth3d_ends_with_interrupted(tmp_path):
    from eval_eth3d import write_ply

    rng = np.random.default_rng(0)
    scan = rng.uniform(-5, 5, (600000, 3)).astype(np.float32) + np.float32([0, 0, 10])
    write_ply(tmp_path / "scan.ply", scan)
    write_ply(tmp_path / "rec.ply", scan[::3] + rng.normal(0, 0.01, (200000, 3)).astype(np.float32))
    (tmp_path / "gt.mlp").write_text(
        '<MeshLabProject><MeshGroup><MLMesh label="s" filename="scan.ply"><MLMatrix44>\n'
        "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n</MLMatrix44></MLMesh></MeshGroup></MeshLabProject>\n"
    )
    command = [sys.executable, "-m", "xrefine_sfm", "eval-eth3d"]
    command += ["--reconstruction_ply_path", str(tmp_path / "rec.ply")]
    command += ["--ground_truth_mlp_path", str(tmp_path / "gt.mlp")]
    code, output = interrupt_after(command, "eval_eth3d] reconstruction:", 1.0)
    assert code == 130 and output.rstrip().endswith("xrefine-sfm eval-eth3d: interrupted"), output[-2000:]
    assert "SIGSEGV" not in output and "Traceback" not in output


def test_a_binary_pairs_file_is_one_line(tmp_path):
    """Item 10: a binary pairs file gave a UnicodeDecodeError traceback (exit 1)."""
    model_dir, database, image_dir = three_view_scene(tmp_path / "scene")
    pairs = tmp_path / "pairs.txt"
    pairs.write_bytes(b"a.png b.png\n\xff\xfe\x00binary")
    done = subprocess.run(
        [sys.executable, "-m", "xrefine_sfm", "triangulate-hloc", "--sfm-dir", str(tmp_path / "sfm")]
        + ["--reference-model", str(model_dir), "--image-dir", str(image_dir), "--pairs", str(pairs)]
        + ["--features", str(database), "--matches", str(database), "--quiet"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert (done.returncode, done.stderr) == (
        2,
        f"xrefine-sfm triangulate-hloc: error: {pairs}: not a text pairs file (byte 12 is not UTF-8)\n",
    )
