"""The fused pass (``--fusion K``, refinement/fusion.py): several network alignments per keypoint, one robust
solve per track.

Ground truth: a rendered planar scene (tests/conftest.py) whose keypoints we place ourselves, at the true
projections of one set of plane points in every view, so each keypoint's true position is known exactly.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.colmap.database import create_database
from xrefine_sfm.refinement.engine import RefineOptions, refine_database
from xrefine_sfm.refinement.fusion import anchor_rank, build_stars, solve_tracks
from xrefine_sfm.refinement.tracks import Tracks

POISON_PX = 1.5


def test_huber_solve_keeps_a_track_near_the_truth_despite_one_wrong_edge():
    """6 keypoints off by known errors e; 3 anchors measure o_ai = e_a - e_i exactly, one edge is 3.6 px
    wrong. The corrections must undo e up to the track's common frame; plain least squares is spoiled."""
    rng = np.random.default_rng(3)
    error = rng.normal(0, 0.5, (6, 2))
    anchor = np.repeat(np.arange(3), 6)
    member = np.tile(np.arange(6), 3)
    edge = anchor != member
    anchor, member = anchor[edge], member[edge]
    offset = error[anchor] - error[member]
    offset[2] += (3.0, -2.0)  # anchor 0 -> member 3
    track = np.zeros(6, np.int64)
    for delta, tolerance in ((0.5, 0.25), (np.inf, None)):
        solution = solve_tracks(track, anchor, member, offset, delta=delta)
        left = solution.correction + error  # what remains of each keypoint's error
        spread = np.abs(left - left.mean(axis=0)).max()
        if tolerance is None:
            assert spread > 0.5  # least squares spreads the wrong edge over the track
        else:
            assert spread < tolerance
            assert np.abs(left.mean(axis=0)).max() < 0.3  # the frame: near the detections' mean
            assert solution.weight[2] < 0.3 and (np.delete(solution.weight, 2) == 1).all()


def test_anchors_are_the_reference_then_the_best_connected_and_stars_cover_every_track():
    tracks = Tracks.from_labels(
        image_id=np.array([1, 2, 3, 4, 1, 2]),
        keypoint=np.zeros(6, np.int64),
        label=np.array([0, 0, 0, 0, 1, 1]),
        degree=np.array([1, 3, 2, 2, 1, 1]),
    )
    tracks.select_references("degree")
    assert anchor_rank(tracks).tolist() == [3, 0, 1, 2, 0, 1]
    stars = build_stars(tracks, 3)
    assert stars.tracks.lengths.tolist() == [4, 4, 4, 2, 2]  # min(3, length) stars per track
    assert stars.node_of.tolist() == [0, 1, 2, 3] * 3 + [4, 5] * 2
    assert stars.anchor_of[stars.tracks.is_reference].tolist() == [1, 2, 3, 4, 5]
    assert (stars.anchor_of == stars.node_of)[stars.tracks.is_reference].all()


@pytest.fixture(scope="module")
def poisoned_scene(grid_scene, tmp_path_factory):
    """The grid scene's images with keypoints at the exact projections of plane points seen in all five views:
    one track of five per point, view 1's keypoint its reference (all degrees tie: lowest image id). Members
    start 0.3 px off the truth (Gaussian), half of the references 1.5 px off. Returns the database folder,
    the true positions per view and the poisoned point indices."""
    rng = np.random.default_rng(7)
    ids = sorted(grid_scene.names)
    points = grid_scene.keypoints[ids[0]][:, :2].astype(np.float64)
    truth = {i: grid_scene.transfer(ids[0], points, i) for i in ids}
    inside = np.all([(t > 12).all(1) & (t < (400 - 12, 300 - 12)).all(1) for t in truth.values()], axis=0)
    truth = {i: t[inside] for i, t in truth.items()}
    num = int(inside.sum())
    poisoned = np.flatnonzero(rng.random(num) < 0.5)
    angle = rng.uniform(0, 2 * np.pi, len(poisoned))
    keypoints = {}
    for i in ids:
        start = truth[i] + rng.normal(0, 0.3, (num, 2))
        if i == ids[0]:
            start = truth[i].copy()
            start[poisoned] += POISON_PX * np.c_[np.cos(angle), np.sin(angle)]
        keypoints[i] = start.astype(np.float32)
    folder = tmp_path_factory.mktemp("poisoned")
    matches = {(a, b): np.repeat(np.arange(num)[:, None], 2, 1) for a in ids for b in ids if a < b}
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, 500.0, 400, 300)
    create_database(
        folder / "database.db",
        [camera],
        [(i, grid_scene.names[i], 1) for i in ids],
        keypoints,
        matches=matches,
        verified=matches,
    )
    return folder / "database.db", truth, poisoned


def member_errors(refined: dict[int, np.ndarray], truth: dict[int, np.ndarray], points: np.ndarray):
    """[views 2.., points] distance of the non-reference keypoints of ``points`` to their truth."""
    views = sorted(truth)[1:]
    return np.stack([np.linalg.norm(refined[i][points, :2] - truth[i][points], axis=1) for i in views])


def test_a_poisoned_reference_spoils_its_track_with_one_anchor_and_not_with_three(
    poisoned_scene, grid_scene, default_model, read_db, tmp_path
):
    database, truth, poisoned = poisoned_scene
    errors = {}
    for fusion in (1, 3):
        out = tmp_path / f"fusion{fusion}.db"
        report = refine_database(
            database, grid_scene.image_dir, out, RefineOptions(fusion=fusion, quiet=True), default_model
        )
        errors[fusion] = member_errors(read_db(out).keypoints, truth, poisoned)
        if fusion == 3:
            assert report.fused_edges > 0 and report.references_moved > 0
    one, three = np.median(errors[1]), np.median(errors[3])
    # Measured (shipped weights): one anchor 1.50 px, three anchors 0.26 px (p90 1.85 -> 0.46); the
    # members of the unpoisoned tracks 0.14 -> 0.18 px: the frame is now the mean of noisy detections.
    assert one > 1.0  # the members followed their poisoned reference
    assert three < 0.5 * one


def test_fusion_needs_the_resample_mode_and_is_off_by_default(grid_scene, tmp_path):
    assert RefineOptions().fusion == 1
    with pytest.raises(XRefineError, match="--fusion 2: needs --reference-mode resample"):
        RefineOptions(fusion=2, reference_mode="snap").check()
    with pytest.raises(XRefineError, match="--fusion 5: use 1 to 4"):
        RefineOptions(fusion=5).check()
    for command in ("refine", "refine-hloc"):
        shown = subprocess.run(
            [sys.executable, "-m", "xrefine_sfm", command, "--help"],
            capture_output=True,
            text=True,
            check=True,
        )
        assert "--fusion" in shown.stdout, command


def test_the_eth3d_runner_compares_fused_and_single_reference_methods():
    from xrefine_sfm.eth3d.runner import check_method

    assert check_method("xrefine") == {} and check_method("xrefine-fusion3") == {"fusion": 3}
    with pytest.raises(XRefineError, match="'xrefine-fusion5': --fusion 5: use 1 to 4"):
        check_method("xrefine-fusion5")
    shown = subprocess.run(
        [sys.executable, "-m", "xrefine_sfm", "eth3d", "--help"], capture_output=True, text=True, check=True
    )
    assert "xrefine-fusionK: refine --fusion K" in " ".join(shown.stdout.split())


def test_fusion_keeps_a_keypoint_on_a_flat_patch_where_it_was_by_the_similarity_gate(
    poisoned_scene, grid_scene, default_model, read_db, tmp_path
):
    """A member whose neighbourhood is painted flat has nothing to align: its refined patch cannot correlate
    with its reference's, so the similarity gate must keep it where it was detected, with the fused solve as
    with one reference. Without the check (the fused pass as it was) the solve moves it anyway."""
    database, truth, _ = poisoned_scene
    images = tmp_path / "images"
    shutil.copytree(grid_scene.image_dir, images)
    ids = sorted(truth)
    view = ids[3]  # not an anchor: degrees tie, so the anchors are the lowest image ids
    points = np.arange(0, len(truth[view]), 7)
    keypoints = read_db(database).keypoints[view]
    path = images / grid_scene.names[view]
    pixels = cv2.imread(str(path))
    for x, y in keypoints[points, :2].astype(int):
        pixels[y - 8 : y + 9, x - 8 : x + 9] = 128
    cv2.imwrite(str(path), pixels)
    moved = {}
    for name, changes in (("checked", {}), ("unchecked", {"symmetric": False, "min_similarity": -1.0})):
        out = tmp_path / f"{name}.db"
        report = refine_database(
            database, images, out, RefineOptions(fusion=2, quiet=True, **changes), default_model
        )
        refined = read_db(out).keypoints[view][points, :2]
        moved[name] = np.any(refined != keypoints[points, :2], axis=1)
        if name == "checked":
            assert report.swapped_checked > 0 and report.keypoints_dissimilar >= len(points)
    assert not moved["checked"].any()
    assert moved["unchecked"].all()


def test_the_swapped_runs_back_offsets_are_solved_with_the_track(
    poisoned_scene, grid_scene, default_model, read_db, tmp_path
):
    """The swapped check measures each member's edge to its reference once more, from the solved position
    (near zero offset). Solved with the track as one more edge, it brings every keypoint, references
    included, closer to the truth than the symmetric half-step on the members alone (the fused pass
    before): measured (shipped weights, --fusion 2) median / p90 0.221 / 0.443 px -> 0.207 / 0.412, the
    references' p90 0.499 -> 0.443."""
    database, truth, _ = poisoned_scene
    out = tmp_path / "fused.db"
    report = refine_database(
        database, grid_scene.image_dir, out, RefineOptions(fusion=2, quiet=True), default_model
    )
    refined = read_db(out).keypoints
    errors = np.stack([np.linalg.norm(refined[i][:, :2] - truth[i], axis=1) for i in sorted(truth)])
    assert np.median(errors) < 0.214 and np.percentile(errors, 90) < 0.425
    assert np.percentile(errors[0], 90) < 0.47  # the references: the back offsets move them too
    tracks = errors.shape[1]  # one of five keypoints per point: K (T - 1) star edges, then the back edges
    assert report.swapped_checked > 0 and report.fused_edges == 2 * 4 * tracks + report.swapped_checked
