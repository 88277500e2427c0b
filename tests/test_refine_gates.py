"""The default checks of the network's moves (``refinement/gates.py``): the swapped run's symmetric estimate
and patch similarity, and the detection-scale check; they reach ``refine``, ``refine-hloc``, the ETH3D
runner and the report, and each can be switched off.

Ground truth: the rendered planar scenes of tests/conftest.py (known homographies); errors as in
test_refine_accuracy.py, each member against the true position of its track's reference keypoint.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import pytest
from test_refine_accuracy import member_errors, reference_tracks

from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.cli.refine import add_refinement_arguments, options_from_args
from xrefine_sfm.network.images import load_image
from xrefine_sfm.network.inference import InferenceOptions
from xrefine_sfm.network.patches import extract_patches_bilinear
from xrefine_sfm.refinement.engine import RefineOptions, refine_database
from xrefine_sfm.refinement.gates import patch_similarity, scale_change_ok
from xrefine_sfm.refinement.refine_options import UNCHECKED


def refined(scene, model, tmp_path, name: str, **changes):
    """Refine ``scene`` with ``changes`` (one thread): the output database and the report."""
    out = tmp_path / f"{name}.db"
    options = RefineOptions(quiet=True)
    return out, refine_database(scene.database, scene.image_dir, out, options, model, threads=1, **changes)


def refined_errors(scene, model, tmp_path, read_db, name: str, **changes) -> tuple[np.ndarray, object]:
    """Member errors after refining ``scene`` with ``changes``, and the run's report."""
    out, report = refined(scene, model, tmp_path, name, **changes)
    return member_errors(scene, reference_tracks(scene, tmp_path), read_db(out).keypoints), report


def member_xy(tracks, keypoints) -> np.ndarray:
    members = np.flatnonzero(~tracks.is_reference)
    return np.array([keypoints[i][k, :2] for i, k in zip(tracks.image_id[members], tracks.keypoint[members])])


@pytest.fixture(scope="module")
def quantised_scene(make_planar_scene):
    """Corner detections exactly at the truth quantised to pixel centres (no noise), as SuperPoint gives."""
    return make_planar_scene("grid", noise=0.0, seed=1)


# --- the similarity measure and the scale check ------------------------------------------------------------


def test_patch_similarity_ignores_exposure_and_scores_flat_patches_zero():
    rng = np.random.default_rng(0)
    patch = rng.random((1, 1, 11, 11))
    other = rng.random((1, 1, 11, 11))
    pairs = np.concatenate([patch, patch, patch, patch, patch])
    members = np.concatenate([patch, 0.5 * patch + 0.2, 1 - patch, np.full_like(patch, 0.4), other])
    similarity = patch_similarity(pairs, members)
    np.testing.assert_allclose(similarity[:4], [1.0, 1.0, -1.0, 0.0], atol=1e-9)
    assert abs(similarity[4]) < 0.3  # unrelated texture
    assert patch_similarity(pairs[:0], members[:0]).shape == (0,)  # a run with nothing to check


def test_a_rescaled_patch_samples_the_image_at_its_step():
    """A ramp whose value is the column (array coordinates): a patch centred at COLMAP x = 50.5 with a step
    of 2 samples columns 40, 42, ... 60, and the centre row's sub-pixel position is kept exactly."""
    ramp = np.tile(np.arange(120, dtype=np.float32), (100, 1))
    patches = extract_patches_bilinear(ramp, np.array([[50.5, 40.5], [30.75, 20.5]]), np.array([2.0, 0.5]))
    np.testing.assert_allclose(patches[0, 0, 5], 50 + 2 * np.arange(-5, 6), atol=1e-4)
    np.testing.assert_allclose(patches[1, 0, 5], 30.25 + 0.5 * np.arange(-5, 6), atol=1e-4)
    np.testing.assert_allclose(patches[0, 0, :, 5], 50.0, atol=1e-4)  # rows: same column all along


def test_scale_check_compares_factors_and_passes_unknown_scales():
    scale = np.array([1.0, 1.4, 1.5, 0.6, np.nan, 3.0])
    reference = np.array([1.0, 1.0, 1.0, 1.0, 1.0, np.nan])
    assert scale_change_ok(scale, reference, 2**0.5).tolist() == [True, True, False, False, True, True]
    assert scale_change_ok(scale, reference, 0).all()  # off


# --- the symmetric estimate ---------------------------------------------------------------------------------


def test_noisy_quantised_starts_get_closer_to_the_truth(grid_scene, default_model, tmp_path, read_db):
    """1 px noise then quantised (466 members): measured mean 0.340 -> 0.230 px, p90 0.653 -> 0.432 against
    the network's move unchecked; the similarity gate keeps 1 member (at 0.8 it kept 27 and the mean rose to
    0.356: what chose the default of 0.5)."""
    unchecked, _ = refined_errors(grid_scene, default_model, tmp_path, read_db, "unchecked", **UNCHECKED)
    default, report = refined_errors(grid_scene, default_model, tmp_path, read_db, "default")
    assert report.swapped_checked == len(default) == 466
    assert report.keypoints_dissimilar == report.keypoints_gated <= 3
    assert report.keypoints_refined == 466 - report.keypoints_gated
    assert 0.05 < report.symmetric_shift_px_median < 0.5
    assert default.mean() < unchecked.mean() - 0.05
    assert np.percentile(default, 90) < np.percentile(unchecked, 90) - 0.1
    assert np.percentile(default, 99) < np.percentile(unchecked, 99)


def test_pixel_quantised_starts_get_closer_to_the_truth(quantised_scene, default_model, tmp_path, read_db):
    """Starts on the pixel grid: measured mean 0.188 -> 0.146 px, p90 0.322 -> 0.259, none > 0.5 px worse."""
    before = member_errors(
        quantised_scene, reference_tracks(quantised_scene, tmp_path), quantised_scene.keypoints
    )
    unchecked, _ = refined_errors(quantised_scene, default_model, tmp_path, read_db, "unchecked", **UNCHECKED)
    default, _ = refined_errors(quantised_scene, default_model, tmp_path, read_db, "default")
    assert default.mean() < unchecked.mean() - 0.02
    assert np.percentile(default, 90) < np.percentile(unchecked, 90) - 0.03
    assert np.mean(default - before > 0.5) <= 0.01


def test_the_engine_matches_the_benchmarks_forward_backward_run(
    make_planar_scene, default_model, tmp_path, read_db, load_pipeline
):
    """Two views, so every track is one (reference, member) pair: the engine's streamed swapped pass gives
    the same positions (p - back / 2) and the same patch similarities as ``bench_gates``'s direct run."""
    bench = load_pipeline("bench_gates")
    scene = make_planar_scene("grid", num_views=2, noise=0.0, seed=4)
    tracks = reference_tracks(scene, tmp_path)
    out, report = refined(scene, default_model, tmp_path, "sym", max_edge=0, min_similarity=-1.0)
    members = np.flatnonzero(~tracks.is_reference)
    refs = tracks.reference_of_node()[members]
    assert len(members) > 50 and len(set(tracks.image_id[refs].tolist())) == 1
    ref_image, mem_image = int(tracks.image_id[refs[0]]), int(tracks.image_id[members[0]])
    pixels = {i: load_image(scene.image_dir / scene.names[i], (400, 300), (400, 300)) for i in scene.names}
    run = bench.run_pairs(
        default_model,
        pixels[ref_image],
        pixels[mem_image],
        scene.keypoints[ref_image][tracks.keypoint[refs]],
        scene.keypoints[mem_image][tracks.keypoint[members]],
        InferenceOptions(threads=1),
    )
    expected = bench.symmetric(run)
    got = read_db(out).keypoints[mem_image][tracks.keypoint[members]]
    assert run.inside.all() and report.keypoints_dissimilar == 0
    assert np.abs(got - expected).max() < 1e-3
    assert np.hypot(*(expected - run.placed).T).mean() > 0.05  # the backward run changed something
    # the similarity gate at the median similarity keeps the less similar half, as the benchmark's does
    threshold = float(np.median(run.similarity))
    gated_out, gated = refined(scene, default_model, tmp_path, "gated", max_edge=0, min_similarity=threshold)
    kept = np.all(read_db(gated_out).keypoints[mem_image][tracks.keypoint[members]] == run.start, axis=1)
    assert abs(gated.keypoints_dissimilar - int((run.similarity < threshold).sum())) <= 2
    assert np.mean(kept == (run.similarity < threshold)) > 0.97


def test_the_gates_judge_the_symmetric_position(grid_scene, default_model, tmp_path, read_db):
    """With --max-shift, a member moves only when its symmetric position is within the limit (the forward
    placement may be farther or nearer), and a gated member stays exactly where it was."""
    tracks = reference_tracks(grid_scene, tmp_path)
    free, _ = refined(grid_scene, default_model, tmp_path, "free", min_similarity=-1.0)
    gated, report = refined(grid_scene, default_model, tmp_path, "gated", max_shift=0.71, min_similarity=-1.0)
    start = member_xy(tracks, grid_scene.keypoints)
    symmetric, final = member_xy(tracks, read_db(free).keypoints), member_xy(tracks, read_db(gated).keypoints)
    within = np.hypot(*(symmetric - start).T) <= 0.71
    assert 50 < within.sum() < len(start) - 50 and report.keypoints_gated == (~within).sum()
    assert np.array_equal(final[within], symmetric[within])
    assert np.array_equal(final[~within], start[~within])


# --- the similarity gate --------------------------------------------------------------------------------------


def test_members_on_a_blanked_patch_stay_where_they_were(grid_scene, default_model, tmp_path, read_db):
    """View 3 blanked (uniform grey) over its left half: nothing there to align, so every member there keeps
    its position and is counted; the rest of the scene is refined as before."""
    images = tmp_path / "images"
    images.mkdir()
    for name in grid_scene.names.values():
        pixels = cv2.imread(str(grid_scene.image_dir / name))
        if name == grid_scene.names[3]:
            pixels[:, :200] = 128
        cv2.imwrite(str(images / name), pixels)
    scene = replace(grid_scene, image_dir=images)
    tracks = reference_tracks(scene, tmp_path)
    start = member_xy(tracks, scene.keypoints)
    members = np.flatnonzero(~tracks.is_reference)
    blank = (tracks.image_id[members] == 3) & (start[:, 0] < 200 - 6)  # whole patch inside the grey
    gated_out, gated = refined(scene, default_model, tmp_path, "gated")
    free_out, _ = refined(scene, default_model, tmp_path, "free", min_similarity=-1.0)
    final, free = (
        member_xy(tracks, read_db(gated_out).keypoints),
        member_xy(tracks, read_db(free_out).keypoints),
    )
    assert blank.sum() > 15 and gated.keypoints_dissimilar >= blank.sum()
    assert np.array_equal(final[blank], start[blank])
    assert not np.array_equal(free[blank], start[blank])  # without the gate they move on grey
    moved_elsewhere = ~np.all(final[~blank] == start[~blank], axis=1)
    assert moved_elsewhere.mean() > 0.9


# --- the scale check ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def zoomed_scene(make_planar_scene):
    """SIFT (6 columns, as detected) in views 2x apart in zoom: a third of the members are 2x off their
    reference's scale."""
    return make_planar_scene("sift", noise=0.0, zooms=(0.6, 0.3, 0.6, 0.3), num_views=4, seed=3)


def test_members_at_another_scale_are_refined_at_their_references_scale(
    zoomed_scene, default_model, tmp_path, read_db
):
    """Members whose SIFT scale is beyond sqrt(2) of their reference's are refined on patches resampled to
    the reference's scale, counted in the report; with --max-scale-change 0 on plain patches. Ground truth:
    the scene's homographies."""
    tracks = reference_tracks(zoomed_scene, tmp_path)
    members = np.flatnonzero(~tracks.is_reference)
    refs = tracks.reference_of_node()[members]

    def scale(nodes):
        a = np.array(
            [zoomed_scene.keypoints[i][k, 2:] for i, k in zip(tracks.image_id[nodes], tracks.keypoint[nodes])]
        )
        return 0.5 * (np.hypot(a[:, 0], a[:, 2]) + np.hypot(a[:, 1], a[:, 3]))

    far = np.abs(np.log(scale(members) / scale(refs))) > np.log(2**0.5)
    rescaled_out, rescaled = refined(zoomed_scene, default_model, tmp_path, "rescaled", max_edge=0)
    plain_out, plain = refined(
        zoomed_scene, default_model, tmp_path, "plain", max_edge=0, max_scale_change=0.0
    )
    before = member_errors(zoomed_scene, tracks, zoomed_scene.keypoints)
    after = member_errors(zoomed_scene, tracks, read_db(rescaled_out).keypoints)
    without = member_errors(zoomed_scene, tracks, read_db(plain_out).keypoints)
    assert 20 < far.sum() < len(members) - 20
    assert rescaled.keypoints_rescaled == far.sum() and plain.keypoints_rescaled == 0
    # measured median px of the 273 far members: 0.227 at the start, 0.179 rescaled, 0.282 on plain patches
    assert np.median(after[far]) < min(np.median(before[far]), np.median(without[far]) - 0.05)
    assert abs(np.median(after[~far]) - np.median(without[~far])) < 1e-3  # the others as before


# --- options, help, report -------------------------------------------------------------------------------------


def test_other_reference_modes_keep_the_published_placement(
    grid_scene, default_model, tmp_path, same_keypoints
):
    """Only resample runs the swapped check: with --reference-mode official the defaults give exactly the
    network's move as it is."""
    assert RefineOptions().swapped_run and not RefineOptions(reference_mode="official").swapped_run
    assert not RefineOptions(symmetric=False, min_similarity=-1).swapped_run
    default, report = refined(grid_scene, default_model, tmp_path, "official", reference_mode="official")
    unchecked, _ = refined(
        grid_scene, default_model, tmp_path, "plain", reference_mode="official", **UNCHECKED
    )
    assert report.swapped_checked == 0
    assert same_keypoints(default, unchecked)


@pytest.mark.parametrize("command", ["refine", "refine-hloc"])
def test_the_switches_are_in_the_help(command, capsys):
    with pytest.raises(SystemExit):
        cli_main([command, "--help"])
    out = capsys.readouterr().out
    assert "--no-symmetric" in out and "--min-similarity" in out and "--max-scale-change" in out


def test_the_checks_reach_refine_and_the_report(grid_db, default_weights, tmp_path):
    """A real process with the default options: the report records the swapped run and its counts."""
    report = tmp_path / "report.json"
    database, images = str(grid_db.database), str(grid_db.image_dir)
    argv = ["--database", database, "--image-path", images, "--output", str(tmp_path / "out.db")]
    argv += ["--threads", "1", "--quiet", "--weights", str(default_weights)]
    done = subprocess.run(
        [sys.executable, "-m", "xrefine_sfm", "refine", *argv, "--report", str(report)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    record = json.loads(report.read_text())
    assert record["options"]["symmetric"] is True and record["options"]["min_similarity"] == 0.5
    assert record["swapped_checked"] == 466 and record["keypoints_dissimilar"] <= 3
    assert f"{record['keypoints_dissimilar']} of 466 checked by the swapped run dissimilar" in done.stdout


def test_the_switches_reach_refine_hloc_and_the_eth3d_runner(capsys):
    from xrefine_sfm.eth3d.runner import RunConfig, check_method

    parser = argparse.ArgumentParser()
    add_refinement_arguments(parser, {"degree": "most matches"})  # what refine-hloc parses
    args = parser.parse_args(["--no-symmetric", "--min-similarity", "0.5", "--max-scale-change", "0"])
    options = options_from_args(args)
    assert (options.symmetric, options.min_similarity, options.max_scale_change) == (False, 0.5, 0.0)
    assert options_from_args(parser.parse_args([])).symmetric is True
    assert RunConfig(refine_options={"symmetric": False}).refine_options == {"symmetric": False}
    assert check_method("xrefine") == {} and check_method("xrefine-unchecked") == UNCHECKED
    assert check_method("xrefine-official") == {"reference_mode": "official"}
    with pytest.raises(SystemExit):
        cli_main(["eth3d", "--help"])
    assert "xrefine-unchecked" in capsys.readouterr().out


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--min-similarity", "1.5"], "--min-similarity 1.5: must be between -1 and 1"),
        (["--max-scale-change", "0.5"], "--max-scale-change 0.5: use 0 (off) or a factor of at least 1"),
    ],
)
def test_bad_values_are_refused(grid_db, capsys, flags, message):
    argv = ["refine", "--database", str(grid_db.database), "--image-path", str(grid_db.image_dir), *flags]
    assert cli_main(argv) == 2
    assert capsys.readouterr().err.strip() == f"xrefine-sfm refine: error: {message}"
