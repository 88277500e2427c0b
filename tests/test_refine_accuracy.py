"""Refinement moves track members towards the true correspondence of their reference, and touches nothing else.

Ground truth: rendered views of a textured plane with known homographies (tests/conftest.py). Errors are
measured as PixSfM-style n-view refinement intends: each non-reference keypoint against the exact
position, in its image, of its track's reference keypoint.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from xrefine_sfm.colmap.database import read_database
from xrefine_sfm.refinement.engine import RefineOptions, refine_database
from xrefine_sfm.refinement.refine_options import UNCHECKED
from xrefine_sfm.refinement.tracks import Tracks, edges_from_pairs


def reference_tracks(scene, tmp_path, matches: str = "verified") -> Tracks:
    copy = tmp_path / "tracks_copy.db"
    shutil.copyfile(scene.database, copy)
    contents = read_database(copy, scene.database, matches)
    tracks = Tracks.from_edges(*edges_from_pairs(contents.pairs))
    tracks.select_references("degree")
    return tracks


def member_errors(scene, tracks: Tracks, keypoints: dict[int, np.ndarray]) -> np.ndarray:
    """Distance of every non-reference keypoint to where its reference keypoint truly is in its image."""
    ref = tracks.reference_of_node()
    errors = []
    for node in np.flatnonzero(~tracks.is_reference):
        r = ref[node]
        ref_xy = scene.keypoints[tracks.image_id[r]][tracks.keypoint[r], :2]
        target = scene.transfer(tracks.image_id[r], ref_xy[None], tracks.image_id[node])[0]
        errors.append(np.linalg.norm(keypoints[tracks.image_id[node]][tracks.keypoint[node], :2] - target))
    return np.array(errors)


def test_pixel_quantised_keypoints_get_close_to_the_truth(grid_scene, default_model, tmp_path, read_db):
    """Corner detections with 1 px noise, quantised to pixel centres: measured 1.82 -> 0.23 px mean with the
    shipped network and the default checks (0.34 unchecked; the official network unchecked: 0.33), 99% of
    members closer; the similarity gate keeps 1 member."""
    out = tmp_path / "refined.db"
    report = refine_database(
        grid_scene.database, grid_scene.image_dir, out, RefineOptions(quiet=True), default_model
    )
    tracks = reference_tracks(grid_scene, tmp_path)
    before = member_errors(grid_scene, tracks, grid_scene.keypoints)
    after = member_errors(grid_scene, tracks, read_db(out).keypoints)
    assert (
        report.keypoints_refined + report.keypoints_gated == len(before) == int((~tracks.is_reference).sum())
    )
    assert report.keypoints_gated <= 3 and before.mean() > 1.5
    assert after.mean() < 0.3 * before.mean() and after.mean() < 0.5
    assert np.mean(after < before) > 0.9


@pytest.fixture(scope="module")
def noisy_sift_scene(make_planar_scene):
    return make_planar_scene("sift", noise=0.5, seed=2)


def test_sift_keypoints_get_closer_to_the_truth(noisy_sift_scene, default_model, tmp_path, read_db):
    """SIFT keypoints moved by 0.5 px noise: measured 0.91 -> 0.23 px mean (official network: 0.27).
    (Unperturbed SIFT on these clean renders is within 0.15 px, where the published rule, which aligns to the
    reference's pixel centre, ends at ~0.42 px: see --reference-mode in docs/refinement.md.)"""
    out = tmp_path / "refined.db"
    refine_database(
        noisy_sift_scene.database, noisy_sift_scene.image_dir, out, RefineOptions(quiet=True), default_model
    )
    tracks = reference_tracks(noisy_sift_scene, tmp_path)
    before = member_errors(noisy_sift_scene, tracks, noisy_sift_scene.keypoints)
    after = member_errors(noisy_sift_scene, tracks, read_db(out).keypoints)
    assert len(before) > 500
    assert after.mean() < 0.6 * before.mean()


def test_only_member_positions_change(sift_scene, default_model, tmp_path, read_db):
    """References, untracked keypoints, the affine columns, descriptors and matches stay bit-identical (the
    network's move unchecked, so that every member moves)."""
    out = tmp_path / "refined.db"
    options = RefineOptions(quiet=True, **UNCHECKED)
    refine_database(sift_scene.database, sift_scene.image_dir, out, options, default_model)
    old, new = read_db(sift_scene.database), read_db(out)
    tracks = reference_tracks(sift_scene, tmp_path)
    assert old.images == new.images
    members = set(
        zip(tracks.image_id[~tracks.is_reference].tolist(), tracks.keypoint[~tracks.is_reference].tolist())
    )
    assert len(members) > 500
    for image_id, kps in old.keypoints.items():
        refined = new.keypoints[image_id]
        assert refined.shape == kps.shape == (len(kps), 6) and refined.dtype == np.float32
        assert np.array_equal(refined[:, 2:], kps[:, 2:])
        moved = np.array([(image_id, k) in members for k in range(len(kps))])
        assert np.array_equal(refined[~moved], kps[~moved])  # references and untracked: exact
        assert np.all(np.any(refined[moved, :2] != kps[moved, :2], axis=1))
        assert np.abs(refined[moved, :2] - kps[moved, :2]).max() < 4.0
    for name in ("descriptors", "matches", "verified"):
        a, b = getattr(old, name), getattr(new, name)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), name
    assert len(old.descriptors) == 5


def test_working_resolution_scales_keypoints_in_and_out(grid_scene, default_model, tmp_path, read_db):
    """At half resolution (max edge 200 for 400x300 views) the refinement still works in full-res pixels;
    max edge 0 and 1600 both mean full resolution here and give identical results."""
    half = refine_database(
        grid_scene.database,
        grid_scene.image_dir,
        tmp_path / "half.db",
        RefineOptions(max_edge=200, quiet=True),
        default_model,
    )
    tracks = reference_tracks(grid_scene, tmp_path)
    before = member_errors(grid_scene, tracks, grid_scene.keypoints)
    after = member_errors(grid_scene, tracks, read_db(tmp_path / "half.db").keypoints)
    assert after.mean() < 0.6 * before.mean()
    assert half.shift_px_max < 2 * 3.5  # the network's range (~3.4 working px) doubled
    full = refine_database(
        grid_scene.database,
        grid_scene.image_dir,
        tmp_path / "full.db",
        RefineOptions(max_edge=0, quiet=True),
        default_model,
    )
    default = refine_database(
        grid_scene.database,
        grid_scene.image_dir,
        tmp_path / "default.db",
        RefineOptions(quiet=True),
        default_model,
    )
    a, b = read_db(tmp_path / "full.db").keypoints, read_db(tmp_path / "default.db").keypoints
    assert all(np.array_equal(a[i], b[i]) for i in a) and full.shift_px_median == default.shift_px_median


def test_raw_matches_build_the_tracks_of_the_raw_table(grid_scene, default_model, tmp_path):
    raw = refine_database(
        grid_scene.database,
        grid_scene.image_dir,
        None,
        RefineOptions(matches="raw", dry_run=True, quiet=True),
    )
    verified = refine_database(
        grid_scene.database, grid_scene.image_dir, None, RefineOptions(dry_run=True, quiet=True)
    )
    expected = reference_tracks(grid_scene, tmp_path, matches="raw")
    assert raw.num_tracks == expected.num_tracks and raw.keypoints_in_tracks == len(expected)
    assert raw.keypoints_in_tracks > verified.keypoints_in_tracks  # the wrong matches join extra keypoints


def test_report_statistics(grid_scene, default_model, tmp_path, read_db):
    import json

    out = tmp_path / "refined.db"
    report = refine_database(
        grid_scene.database, grid_scene.image_dir, out, RefineOptions(quiet=True), default_model
    )
    report.to_json(tmp_path / "report.json")
    data = json.loads((tmp_path / "report.json").read_text())
    tracks = reference_tracks(grid_scene, tmp_path)
    lengths = tracks.lengths
    assert data["num_tracks"] == tracks.num_tracks
    assert {int(k): v for k, v in data["track_length_histogram"].items()} == {
        int(v): int((lengths == v).sum()) for v in np.unique(lengths)
    }
    assert (
        data["keypoints_refined"] + data["keypoints_unchanged"]
        == data["keypoints_total"]
        == sum(len(k) for k in grid_scene.keypoints.values())
    )
    members = data["keypoints_refined"] + data["keypoints_gated"]  # every member has a confidence
    assert sum(data["confidence_histogram"]["counts"]) == members == int((~tracks.is_reference).sum())
    old, new = grid_scene.keypoints, read_db(out).keypoints
    shifts = np.concatenate([np.hypot(*(new[i][:, :2] - old[i][:, :2]).T.astype(np.float64)) for i in old])
    shifts = shifts[shifts > 0]
    assert data["shift_px_median"] == pytest.approx(np.median(shifts), abs=1e-6)
    assert data["shift_px_p95"] == pytest.approx(np.percentile(shifts, 95), abs=1e-6)
    assert set(data["seconds"]) == {"read", "tracks", "decode_patches", "inference", "write"}
