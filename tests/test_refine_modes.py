"""Reference modes and confidence gating (beyond the published recipe).

Ground truth: rendered planar scenes with known homographies (tests/conftest.py). A member's error is its
distance to the true position, in its image, of its track's reference *as the refined database holds it*
(``snap`` moves references), which is what triangulation needs: a consistent track.
"""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pycolmap
import pytest

from xrefine_sfm.colmap.database import create_database, read_database
from xrefine_sfm.refinement.engine import REFERENCE_MODES, RefineOptions, refine_database
from xrefine_sfm.refinement.refine_options import UNCHECKED
from xrefine_sfm.refinement.tracks import Tracks, edges_from_pairs


def scene_tracks(scene, tmp_path) -> Tracks:
    copy = tmp_path / "tracks_copy.db"
    shutil.copyfile(scene.database, copy)
    tracks = Tracks.from_edges(*edges_from_pairs(read_database(copy, scene.database).pairs))
    tracks.select_references("degree")
    return tracks


def track_errors(scene, tracks: Tracks, keypoints: dict[int, np.ndarray]) -> np.ndarray:
    ref = tracks.reference_of_node()
    members = np.flatnonzero(~tracks.is_reference)
    errors = np.empty(len(members))
    for n, node in enumerate(members):
        r = ref[node]
        ref_xy = keypoints[tracks.image_id[r]][tracks.keypoint[r], :2].astype(np.float64)
        target = scene.transfer(tracks.image_id[r], ref_xy[None], tracks.image_id[node])[0]
        errors[n] = np.linalg.norm(keypoints[tracks.image_id[node]][tracks.keypoint[node], :2] - target)
    return errors


@pytest.fixture(scope="module")
def clean_sift_scene(make_planar_scene):
    """Unperturbed SIFT keypoints: already accurate to ~0.15 px on these renders."""
    return make_planar_scene("sift", noise=0.0, seed=5)


def test_modes_on_accurate_subpixel_keypoints(clean_sift_scene, default_model, tmp_path, read_db):
    """The published recipe makes accurate sub-pixel keypoints worse (it aligns members to the reference's
    pixel centre); resample and offset keep the median at least as good as before."""
    tracks = scene_tracks(clean_sift_scene, tmp_path)
    before = np.median(track_errors(clean_sift_scene, tracks, clean_sift_scene.keypoints))
    medians = {}
    for mode in REFERENCE_MODES:
        out = tmp_path / f"{mode}.db"
        refine_database(
            clean_sift_scene.database,
            clean_sift_scene.image_dir,
            out,
            RefineOptions(reference_mode=mode, quiet=True),
            default_model,
        )
        medians[mode] = np.median(track_errors(clean_sift_scene, tracks, read_db(out).keypoints))
    # Measured (shipped small second-only): before 0.08, official 0.37, resample 0.15, offset 0.17, snap 0.17
    # (the official network: 0.40, 0.20, 0.21, 0.21). The network's own floor (~0.15 px here) is above these
    # very accurate keypoints, so no mode improves them.
    assert before < 0.25
    assert medians["official"] > before + 0.1
    for mode in ("resample", "offset", "snap"):
        assert medians[mode] < medians["official"] - 0.1, mode


def test_resample_equals_official_on_pixel_quantised_keypoints(grid_scene, default_model, tmp_path, read_db):
    """References on pixel centres: the resampled reference patch is the integer one, so both modes place
    every member alike, up to the float16 rounding of resampled patches (measured <= 0.005 px, both networks;
    without the default checks, which only resample runs).
    (This test used to assert that resample's median error is lower: true by 0.0004 px of that rounding.)"""
    refined = {}
    for mode in ("official", "resample"):
        out = tmp_path / f"{mode}.db"
        report = refine_database(
            grid_scene.database,
            grid_scene.image_dir,
            out,
            RefineOptions(reference_mode=mode, quiet=True, **UNCHECKED),
            default_model,
        )
        refined[mode] = read_db(out).keypoints
    assert report.keypoints_refined > 400
    official, resample = refined["official"], refined["resample"]
    assert max(np.abs(resample[i] - official[i]).max() for i in official) < 0.02


@pytest.fixture(scope="module")
def identical_pair(tmp_path_factory, sift_scene):
    """Two images with the same content (two files), the same sub-pixel keypoints, matched one to one."""
    root = tmp_path_factory.mktemp("identical")
    (root / "images").mkdir()
    source = sift_scene.image_dir / sift_scene.names[min(sift_scene.names)]
    image = cv2.imread(str(source))
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(root / "images" / name), image)
    h, w = image.shape[:2]
    rng = np.random.default_rng(0)
    xy = np.c_[rng.uniform(20, w - 20, 300), rng.uniform(20, h - 20, 300)].astype(np.float32)
    camera = pycolmap.Camera(camera_id=1, model="PINHOLE", width=w, height=h, params=[w, w, w / 2, h / 2])
    matches = np.repeat(np.arange(len(xy), dtype=np.uint32)[:, None], 2, axis=1)
    create_database(
        root / "db.db",
        [camera],
        [(1, "a.png", 1), (2, "b.png", 1)],
        {1: xy, 2: xy.copy()},
        matches={(1, 2): matches},
        verified={(1, 2): matches},
    )
    return root, xy


@pytest.mark.parametrize("mode", list(REFERENCE_MODES))
def test_identical_images_keep_every_keypoint(identical_pair, default_model, tmp_path, read_db, mode):
    """Refining an image against itself: resample/offset leave keypoints where they are; snap moves references
    to pixel centres (<= 0.5 px per axis) and the members with them; the published recipe instead moves
    members to pixel centres. The network's answer to two identical patches is not exactly zero: measured
    median 0.07-0.09 px per axis (the official network: 0.08-0.10), so that is the floor these checks allow
    for (not 0.02 px)."""
    root, xy = identical_pair
    out = tmp_path / "out.db"
    refine_database(
        root / "db.db", root / "images", out, RefineOptions(reference_mode=mode, quiet=True), default_model
    )
    new = read_db(out).keypoints
    ref, member = new[1][:, :2].astype(np.float64), new[2][:, :2].astype(np.float64)  # degree tie: image 1
    centres = np.floor(xy.astype(np.float64)) + 0.5
    floor = 0.12  # the network's own median error on identical patches, with margin
    if mode == "snap":
        assert np.array_equal(ref, centres) and np.abs(ref - xy).max() <= 0.5
        assert np.median(np.abs(member - centres)) < floor < np.median(np.abs(member - xy))
    elif mode == "official":
        assert np.array_equal(ref, xy)
        assert np.median(np.abs(member - centres)) < floor < np.median(np.abs(member - xy))
    else:
        assert np.array_equal(ref, xy)
        assert np.median(np.abs(member - xy)) < floor < np.median(np.abs(member - centres))


def test_confidence_gating_keeps_exactly_the_unsure_members(sift_scene, default_model, tmp_path, read_db):
    tracks = scene_tracks(sift_scene, tmp_path)
    free = refine_database(
        sift_scene.database,
        sift_scene.image_dir,
        tmp_path / "free.db",
        RefineOptions(quiet=True, **UNCHECKED),
        default_model,
    )
    counts, edges = (
        np.array(free.confidence_histogram["counts"]),
        np.array(free.confidence_histogram["edges"]),
    )
    threshold = float(edges[np.searchsorted(np.cumsum(counts), counts.sum() / 2) + 1])  # half or more below
    gated = refine_database(
        sift_scene.database,
        sift_scene.image_dir,
        tmp_path / "gated.db",
        RefineOptions(min_confidence=threshold, quiet=True, **UNCHECKED),
        default_model,
    )
    old, moved, kept = (
        sift_scene.keypoints,
        read_db(tmp_path / "free.db").keypoints,
        read_db(tmp_path / "gated.db").keypoints,
    )
    members = np.flatnonzero(~tracks.is_reference)
    unchanged = np.array(
        [
            np.array_equal(
                kept[tracks.image_id[n]][tracks.keypoint[n]], old[tracks.image_id[n]][tracks.keypoint[n]]
            )
            for n in members
        ]
    )
    same_as_free = np.array(
        [
            np.array_equal(
                kept[tracks.image_id[n]][tracks.keypoint[n]], moved[tracks.image_id[n]][tracks.keypoint[n]]
            )
            for n in members
        ]
    )
    assert 0.4 * len(members) < gated.keypoints_gated == unchanged.sum() < len(members)
    assert np.all(unchanged | same_as_free)  # a member is either kept exactly or refined as without the gate
    assert gated.keypoints_refined == free.keypoints_refined - gated.keypoints_gated


def test_max_shift_bounds_every_move(sift_scene, default_model, tmp_path, read_db):
    report = refine_database(
        sift_scene.database,
        sift_scene.image_dir,
        tmp_path / "bounded.db",
        RefineOptions(max_shift=0.5, quiet=True),
        default_model,
    )
    assert report.keypoints_gated > 0 and report.shift_px_max <= 0.5 + 1e-5


def test_gates_count_over_all_passes(sift_scene, default_model, tmp_path, read_db):
    """With two passes a member kept in place by a gate in one pass may have moved in the other: gated are
    the members kept in every pass, exactly those still where the database had them."""
    tracks = scene_tracks(sift_scene, tmp_path)
    report = refine_database(
        sift_scene.database,
        sift_scene.image_dir,
        tmp_path / "twice.db",
        RefineOptions(passes=2, max_shift=0.3, quiet=True),
        default_model,
    )
    old, new = sift_scene.keypoints, read_db(tmp_path / "twice.db").keypoints
    members = np.flatnonzero(~tracks.is_reference)
    unchanged = np.array(
        [
            np.array_equal(
                new[tracks.image_id[n]][tracks.keypoint[n]], old[tracks.image_id[n]][tracks.keypoint[n]]
            )
            for n in members
        ]
    )
    assert report.options["passes"] == 2 and "in 2 passes" in report.summary()
    assert 0 < report.keypoints_gated == unchanged.sum() < len(members)
    assert report.keypoints_refined == (~unchanged).sum()


def test_two_passes_equal_refining_the_refined_database_again(grid_scene, default_model, tmp_path, read_db):
    """``passes=2`` is the engine run twice: the same tracks, member patches re-cut at the refined positions."""
    once = tmp_path / "once.db"
    refine_database(grid_scene.database, grid_scene.image_dir, once, RefineOptions(quiet=True), default_model)
    again = tmp_path / "again.db"
    refine_database(
        once, grid_scene.image_dir, again, RefineOptions(quiet=True, refine_again=True), default_model
    )
    twice = tmp_path / "twice.db"
    report = refine_database(
        grid_scene.database, grid_scene.image_dir, twice, RefineOptions(passes=2, quiet=True), default_model
    )
    a, b = read_db(again).keypoints, read_db(twice).keypoints
    assert all(np.array_equal(a[i], b[i]) for i in a)
    old = grid_scene.keypoints
    moved = sum(int(np.any(b[i][:, :2] != old[i][:, :2], axis=1).sum()) for i in old)
    assert report.keypoints_refined == moved > 0


def test_shipped_default_weights_refine_without_weights_option(grid_scene, tmp_path, read_db):
    """No --weights: the shipped second-only model refines pixel-quantised keypoints towards the truth."""
    out = tmp_path / "default.db"
    report = refine_database(grid_scene.database, grid_scene.image_dir, out, RefineOptions(quiet=True))
    assert report.weights.endswith("xrefine_small_second.pt")
    tracks = scene_tracks(grid_scene, tmp_path)
    before = np.median(track_errors(grid_scene, tracks, grid_scene.keypoints))
    after = np.median(track_errors(grid_scene, tracks, read_db(out).keypoints))
    assert after < 0.5 * before
