"""``--symmetric``: each member is placed halfway between the network's two directions (member towards
reference, then reference towards the refined member), the gates judge that position, and the flag reaches
``refine``, ``refine-hloc``, the ETH3D runner and the report.

Ground truth: the rendered planar scenes of tests/conftest.py (known homographies); errors as in
test_refine_accuracy.py, each member against the true position of its track's reference keypoint.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest
from test_refine_accuracy import member_errors, reference_tracks

from xrefine_sfm import XRefineError
from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.cli.refine import add_refinement_arguments, options_from_args
from xrefine_sfm.network.images import load_image
from xrefine_sfm.network.inference import InferenceOptions
from xrefine_sfm.refinement.engine import RefineOptions, refine_database


def refined_errors(scene, model, tmp_path, read_db, name: str, **changes) -> tuple[np.ndarray, object]:
    """Member errors after refining ``scene`` with ``changes`` (one thread), and the run's report."""
    out = tmp_path / f"{name}.db"
    report = refine_database(
        scene.database, scene.image_dir, out, RefineOptions(quiet=True), model, threads=1, **changes
    )
    return member_errors(scene, reference_tracks(scene, tmp_path), read_db(out).keypoints), report


@pytest.fixture(scope="module")
def quantised_scene(make_planar_scene):
    """Corner detections exactly at the truth quantised to pixel centres (no noise), as SuperPoint gives."""
    return make_planar_scene("grid", noise=0.0, seed=1)


def test_noisy_quantised_starts_get_closer_to_the_truth(grid_scene, default_model, tmp_path, read_db):
    """1 px noise then quantised (466 members): measured mean 0.340 -> 0.227 px, p90 0.653 -> 0.430."""
    default, _ = refined_errors(grid_scene, default_model, tmp_path, read_db, "default")
    symmetric, report = refined_errors(grid_scene, default_model, tmp_path, read_db, "sym", symmetric=True)
    assert report.symmetric_checked == report.keypoints_refined == len(symmetric) == 466
    assert 0.05 < report.symmetric_shift_px_median < 0.5
    assert symmetric.mean() < default.mean() - 0.05
    assert np.percentile(symmetric, 90) < np.percentile(default, 90) - 0.1
    assert np.percentile(symmetric, 99) < np.percentile(default, 99)


def test_pixel_quantised_starts_get_closer_to_the_truth(quantised_scene, default_model, tmp_path, read_db):
    """Starts on the pixel grid: measured mean 0.188 -> 0.146 px, p90 0.322 -> 0.259, none > 0.5 px worse."""
    before = member_errors(
        quantised_scene, reference_tracks(quantised_scene, tmp_path), quantised_scene.keypoints
    )
    default, _ = refined_errors(quantised_scene, default_model, tmp_path, read_db, "default")
    symmetric, _ = refined_errors(quantised_scene, default_model, tmp_path, read_db, "sym", symmetric=True)
    assert symmetric.mean() < default.mean() - 0.02
    assert np.percentile(symmetric, 90) < np.percentile(default, 90) - 0.03
    assert np.mean(symmetric - before > 0.5) <= 0.01


def test_the_estimate_is_the_benchmarks_half_way_point(
    make_planar_scene, default_model, tmp_path, read_db, load_pipeline
):
    """Two views, so every track is one (reference, member) pair: the engine's streamed backward pass gives
    the same positions as ``bench_gates``'s direct forward-backward run on the same pixels (p - back / 2)."""
    bench = load_pipeline("bench_gates")
    scene = make_planar_scene("grid", num_views=2, noise=0.0, seed=4)
    tracks = reference_tracks(scene, tmp_path)
    out = tmp_path / "sym.db"
    refine_database(
        scene.database,
        scene.image_dir,
        out,
        RefineOptions(quiet=True),
        default_model,
        threads=1,
        symmetric=True,
        max_edge=0,
    )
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
    assert run.inside.all()
    assert np.abs(got - expected).max() < 1e-3
    assert np.hypot(*(expected - run.placed).T).mean() > 0.05  # the backward run changed something


def test_the_gates_judge_the_symmetric_position(grid_scene, default_model, tmp_path, read_db):
    """With --max-shift, a member moves only when its symmetric position is within the limit (the forward
    placement may be farther or nearer), and a gated member stays exactly where it was."""
    tracks = reference_tracks(grid_scene, tmp_path)
    members = np.flatnonzero(~tracks.is_reference)
    free, gated = tmp_path / "free.db", tmp_path / "gated.db"
    common = dict(threads=1, symmetric=True)
    refine_database(
        grid_scene.database, grid_scene.image_dir, free, RefineOptions(quiet=True), default_model, **common
    )
    report = refine_database(
        grid_scene.database,
        grid_scene.image_dir,
        gated,
        RefineOptions(quiet=True),
        default_model,
        max_shift=0.71,
        **common,
    )

    def member_xy(keypoints):
        return np.array(
            [keypoints[i][k, :2] for i, k in zip(tracks.image_id[members], tracks.keypoint[members])]
        )

    start = member_xy(grid_scene.keypoints)
    symmetric, final = member_xy(read_db(free).keypoints), member_xy(read_db(gated).keypoints)
    within = np.hypot(*(symmetric - start).T) <= 0.71
    assert 50 < within.sum() < len(members) - 50 and report.keypoints_gated == (~within).sum()
    assert np.array_equal(final[within], symmetric[within])
    assert np.array_equal(final[~within], start[~within])


def test_other_reference_modes_are_refused():
    with pytest.raises(XRefineError) as err:
        RefineOptions(symmetric=True, reference_mode="official").check()
    assert str(err.value).startswith("--symmetric: needs --reference-mode resample, not official")


@pytest.mark.parametrize("command", ["refine", "refine-hloc"])
def test_the_flag_is_in_the_help(command, capsys):
    with pytest.raises(SystemExit):
        cli_main([command, "--help"])
    assert "--symmetric" in capsys.readouterr().out


def test_the_flag_reaches_refine_and_the_report(grid_db, default_weights, tmp_path):
    """A real process: the option is recorded in the report, with the members the backward run moved."""
    report = tmp_path / "report.json"
    database, images = str(grid_db.database), str(grid_db.image_dir)
    argv = ["--database", database, "--image-path", images, "--output", str(tmp_path / "out.db")]
    argv += ["--symmetric", "--threads", "1", "--quiet", "--weights", str(default_weights)]
    done = subprocess.run(
        [sys.executable, "-m", "xrefine_sfm", "refine", *argv, "--report", str(report)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    record = json.loads(report.read_text())
    assert record["options"]["symmetric"] is True and record["symmetric_checked"] == 466
    assert "symmetric: 466 members moved back" in done.stdout


def test_other_reference_modes_are_refused_by_the_cli(grid_db, capsys):
    argv = ["refine", "--database", str(grid_db.database), "--image-path", str(grid_db.image_dir)]
    assert cli_main([*argv, "--symmetric", "--reference-mode", "snap"]) == 2
    assert capsys.readouterr().err.strip().startswith("xrefine-sfm refine: error: --symmetric: needs")


def test_the_flag_reaches_refine_hloc_and_the_eth3d_runner():
    from xrefine_sfm.eth3d.runner import RunConfig

    parser = argparse.ArgumentParser()
    add_refinement_arguments(parser, {"degree": "most matches"})  # what refine-hloc parses
    assert options_from_args(parser.parse_args(["--symmetric"])).symmetric is True
    assert RunConfig(refine_options={"symmetric": True}).refine_options == {"symmetric": True}
    with pytest.raises(XRefineError, match="--symmetric: needs --reference-mode resample"):
        RunConfig(refine_options={"symmetric": True, "reference_mode": "official"})
