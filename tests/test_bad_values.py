"""Bad values that used to pass silently (issue 36, items 5-8): NaN keypoints, non-finite networks, damaged
databases, an empty reconstruction. Each is refused in one line (exit 2) with every input unchanged, or, for
the empty reconstruction, scored as the official program does with a warning."""

from __future__ import annotations

import json
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap
import pytest
import torch
from test_eval_eth3d_cli import scene_args, write_scene
from test_outputs_never_inputs import fingerprint, refused, triangulate_argv
from test_triangulate import three_view_scene

from hloc_files import write_hloc_arrays
from xrefine_sfm import XRefineError
from xrefine_sfm.network.model import XRefineNet
from xrefine_sfm.network.weights import load_weights, save_weights

REPO = Path(__file__).parents[1]


def test_triangulate_refuses_a_nan_keypoint(capsys, tmp_path):
    model_dir, database, image_dir = three_view_scene(tmp_path / "scene")
    with pycolmap.Database.open(database) as db:  # (the test's own file)
        keypoints = db.read_keypoints(2)
        keypoints[7, 0] = np.nan
        db.update_keypoints(2, keypoints)
    sqlite3.connect(database).execute("PRAGMA journal_mode=DELETE").close()  # (WAL readers leave -shm files)
    before = fingerprint(tmp_path)
    message = refused(capsys, triangulate_argv(model_dir, database, image_dir, tmp_path / "out"))
    assert (
        message == f"{database}: keypoint 7 of image 'b.png' is not a finite number (nan, {keypoints[7, 1]})"
    )
    assert fingerprint(tmp_path) == before and not (tmp_path / "out").exists()


def test_triangulate_hloc_refuses_a_nan_keypoint(capsys, tmp_path, read_db):
    model_dir, database, image_dir = three_view_scene(tmp_path / "scene")
    dump = read_db(database)
    keypoints = {dump.images[i]: dump.keypoints[i].copy() for i in dump.images}
    keypoints["c.png"][11, 1] = np.inf
    every = np.c_[np.arange(200), np.arange(200)]
    hloc = write_hloc_arrays(
        tmp_path / "hloc", image_dir, keypoints, {("a.png", "b.png"): every, ("b.png", "c.png"): every}
    )
    sfm_dir = tmp_path / "sfm"
    message = refused(
        capsys,
        ["triangulate-hloc", "--sfm-dir", sfm_dir, "--reference-model", model_dir, "--image-dir", image_dir]
        + ["--pairs", hloc.pairs, "--features", hloc.features, "--matches", hloc.matches, "--quiet"],
    )
    assert message.startswith(f"{hloc.features}: keypoint 11 of image 'c.png' is not a finite number (")
    assert not [p for p in sfm_dir.iterdir()]  # (created; no model, no staging folder)


def random_weights(folder: Path, name: str, seed: int) -> Path:
    torch.manual_seed(seed)
    return save_weights(XRefineNet("small", "second"), folder / name)


def test_nan_fractions_are_refused(capsys, tmp_path):
    """average-weights --fractions nan nan wrote a network of NaNs (and NaN into its JSON sidecar)."""
    a, b = random_weights(tmp_path, "a", 1), random_weights(tmp_path, "b", 2)
    out = tmp_path / "soup.pt"
    message = refused(capsys, ["average-weights", a, b, "--fractions", "nan", "nan", "--output", out])
    assert message == "fractions [nan, nan] must be positive and sum to 1"
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_non_finite_networks_are_refused_when_written_and_loaded(capsys, tmp_path, grid_db):
    good = random_weights(tmp_path, "good", 1)
    model = load_weights(good)
    with torch.no_grad():
        model.encoder.conv1a.weight[0, 0, 0, 0] = float("nan")
    with pytest.raises(XRefineError, match=r"nan.pt: refused to write non-finite parameters \(NaN or inf\)"):
        save_weights(model, tmp_path / "nan.pt")
    assert not (tmp_path / "nan.pt").exists() and not (tmp_path / "nan.json").exists()
    # A file with NaN written by other means (our format: state dict + sidecar) is refused on loading.
    bad = tmp_path / "bad.pt"
    torch.save(model.state_dict(), bad)
    shutil.copyfile(good.with_suffix(".json"), bad.with_suffix(".json"))
    before = grid_db.database.read_bytes()
    message = refused(
        capsys,
        ["refine", "--database", grid_db.database, "--image-path", grid_db.image_dir, "--weights", bad],
    )
    assert message == (
        f"{bad}: holds non-finite parameters (NaN or inf) in 1 of {len(model.state_dict())} tensors, "
        "e.g. encoder.conv1a.weight: not a usable network"
    )
    assert grid_db.database.read_bytes() == before
    assert not [p for p in grid_db.database.parent.iterdir() if p.name != grid_db.database.name]


def damage(database: Path, table: str) -> None:
    """Fill the root page of ``table`` with garbage, in the file itself (a real damaged page)."""
    conn = sqlite3.connect(database)
    root = conn.execute("SELECT rootpage FROM sqlite_master WHERE name = ?", (table,)).fetchone()[0]
    page_size = conn.execute("PRAGMA page_size").fetchone()[0]
    conn.close()
    with open(database, "r+b") as f:
        f.seek((root - 1) * page_size)
        f.write(bytes(range(256)) * (page_size // 256))


@pytest.mark.parametrize("table", ["keypoints", "descriptors"])
def test_a_damaged_database_is_refused_before_refinement(capsys, grid_db, tmp_path, table):
    """A damaged keypoints page gave a traceback; a damaged page that refinement does not read was refined
    in place (exit 0) and stayed damaged."""
    damage(grid_db.database, table)
    before = fingerprint(grid_db.database.parent)
    expected = f"{grid_db.database}: the database is damaged (SQLite: "
    common = ["refine", "--database", grid_db.database, "--image-path", grid_db.image_dir, "--threads", "1"]
    for extra in ([], ["--dry-run"], ["--output", tmp_path / "out.db"]):
        assert refused(capsys, [*common, "--quiet", *extra]).startswith(expected)
    assert fingerprint(grid_db.database.parent) == before and not (tmp_path / "out.db").exists()


def test_an_empty_reconstruction_is_scored_with_a_warning(tmp_path):
    """Zero vertices: the official program's zeros (the protocol: completeness 0), and a warning that says why."""
    reconstruction, mlp = write_scene(tmp_path)
    reconstruction.write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n"
    )
    json_path = tmp_path / "r.json"
    done = subprocess.run(
        [sys.executable, "-m", "eval_eth3d", *scene_args(reconstruction, mlp, "--json", str(json_path))],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-3:] == ["Completenesses: 0 0", "Accuracies: 0 0", "F1-scores: 0 0"]
    assert (
        f"{reconstruction}: the reconstruction has no vertices: every completeness, accuracy and "
        "F1-score is 0"
    ) in done.stderr
    assert json.loads(json_path.read_text())["num_reconstruction_points"] == 0


def test_triangulate_refuses_a_damaged_database(capsys, tmp_path):
    model_dir, database, image_dir = three_view_scene(tmp_path / "scene")
    sqlite3.connect(database).execute("PRAGMA journal_mode=DELETE").close()
    damage(database, "descriptors")
    before = fingerprint(tmp_path)
    message = refused(capsys, triangulate_argv(model_dir, database, image_dir, tmp_path / "out"))
    assert message.startswith(f"{database}: the database is damaged (SQLite: ")
    assert fingerprint(tmp_path) == before and not (tmp_path / "out").exists()
