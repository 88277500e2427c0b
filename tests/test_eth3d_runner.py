"""The ETH3D benchmark runner end to end on a tiny rendered scene: tables, resumability, clear errors."""

from __future__ import annotations

import json
import shutil

import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.eth3d.benchmark import main as run_benchmark
from xrefine_sfm.eth3d.dataset import Scene, find_scenes
from xrefine_sfm.eth3d.runner import RunConfig


@pytest.mark.slow
def test_runner_end_to_end_and_resumable(synthetic_scene_small, default_weights, tmp_path):
    config = RunConfig(methods=("none", "xrefine"), weights=str(default_weights), quiet=True)
    out = tmp_path / "out"
    rows, table = run_benchmark(synthetic_scene_small.parent, out, [synthetic_scene_small.name], config)
    for name in ("results.json", "results.md", "results.csv", "results.png"):
        assert (out / name).stat().st_size > 0
    results = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in results] == ["none", "xrefine"]
    assert all(r["category"] == "indoor" and r["triangulation"]["num_points3D"] > 0 for r in results)
    assert results[1]["refinement"]["keypoints_refined"] > 0 and results[0]["refinement"] == {}
    for r in results:
        assert r["evaluation"]["tolerances"] == [0.01, 0.02, 0.05]
        assert all(0 <= a <= 1 for a in r["evaluation"]["accuracies"])
    # Percent with two decimals, one row per method (the one scene is indoor: no "all" row repeating it).
    assert [(r["method"], r["category"]) for r in rows] == [("none", "indoor"), ("xrefine", "indoor")]
    first = rows[0]
    assert f"{first['accuracy'][0]:.2f}" in table
    assert first["accuracy"][0] == pytest.approx(100 * results[0]["evaluation"]["accuracies"][0])
    # A second run re-uses every finished step.
    per_run = out / synthetic_scene_small.name / "sift" / "xrefine" / "results.json"
    stamp = per_run.stat().st_mtime_ns
    run_benchmark(synthetic_scene_small.parent, out, [synthetic_scene_small.name], config)
    assert per_run.stat().st_mtime_ns == stamp


def test_incomplete_scene_names_the_missing_file(synthetic_scene_small, tmp_path):
    broken = tmp_path / "root" / "scene"
    shutil.copytree(synthetic_scene_small, broken, ignore=shutil.ignore_patterns("*.ply", "depth"))
    with pytest.raises(XRefineError, match=r"scan1\.ply: missing \(named in .*scan_alignment\.mlp\)"):
        find_scenes(tmp_path / "root")
    (broken / "dslr_calibration_undistorted" / "images.txt").unlink()
    with pytest.raises(XRefineError, match=r"images\.txt: missing \(incomplete ETH3D scene folder"):
        Scene("scene", broken).check()
    with pytest.raises(XRefineError, match="nope: scene folder not found"):
        find_scenes(tmp_path / "root", ["nope"])


def test_scene_categories_follow_eth3d_names(tmp_path):
    assert Scene("pipes", tmp_path).category == "indoor"
    assert Scene("facade", tmp_path).category == "outdoor"
    assert Scene("mine", tmp_path).category == "other"


def test_cli_rejects_unknown_methods_before_any_work(synthetic_scene_small, tmp_path, capsys):
    root = str(synthetic_scene_small.parent)
    assert (
        cli_main(["eth3d", "--dataset-root", root, "--refine", "none,magic", "--output", str(tmp_path)]) == 2
    )
    assert (
        "unknown refinement method 'magic'; choose from none, xrefine, xrefine-unchecked, xrefine-resample"
        in capsys.readouterr().err
    )
    assert not any(tmp_path.iterdir())


def test_output_inside_the_dataset_is_refused(tmp_path, capsys):
    """A results folder in --dataset-root would be found as a scene by the next run (issue 36's rule)."""
    root = tmp_path / "ETH3D"
    (root / "courtyard").mkdir(parents=True)
    output = root / "results"
    assert cli_main(["eth3d", "--dataset-root", str(root), "--output", str(output), "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"xrefine-sfm eth3d: error: {output / 'results.json'}: lies in the --dataset-root folder {root}, "
        "which is read as a whole; write the outputs to another folder"
    )
    assert sorted(p.name for p in root.iterdir()) == ["courtyard"]
