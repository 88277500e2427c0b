"""The paired ETH3D weights benchmark (pipelines/bench_weights_eth3d.py): hand-made numbers for the paired
statistics, and a real run on two rendered scenes where the same weights under two names must tie everywhere."""

from __future__ import annotations

import json

import numpy as np
import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.synthetic import SceneGroundTruth


@pytest.fixture(scope="module")
def bench(load_pipeline):
    return load_pipeline("bench_weights_eth3d")


def result(scene, category, method, accuracies, completenesses=(0.1, 0.2, 0.3)):
    return {
        "scene": scene,
        "category": category,
        "features": "sift",
        "method": method,
        "evaluation": {
            "tolerances": [0.01, 0.02, 0.05],
            "accuracies": list(accuracies),
            "completenesses": list(completenesses),
        },
    }


def test_paired_differences_match_hand_computation(bench):
    results = [
        result("i1", "indoor", "official", (0.90, 0.95, 0.99)),
        result("i1", "indoor", "ours", (0.92, 0.94, 0.99)),
        result("i2", "indoor", "official", (0.80, 0.90, 0.98)),
        result("i2", "indoor", "ours", (0.86, 0.91, 0.97)),
        result("o1", "outdoor", "official", (0.70, 0.80, 0.90)),
        result("o1", "outdoor", "ours", (0.70, 0.83, 0.90)),
        result("o1", "outdoor", "none", (0.5, 0.6, 0.7)),
    ]
    rows = {
        (r["method"], r["category"], r["metric"], r["tolerance"]): r
        for r in bench.paired_differences(results, "official", "sift")
    }
    indoor_1cm = rows[("ours", "indoor", "accuracy", 0.01)]  # +2 and +6 points
    assert indoor_1cm["mean"] == pytest.approx(4.0)
    assert indoor_1cm["stderr"] == pytest.approx(np.std([2.0, 6.0], ddof=1) / np.sqrt(2))
    assert (indoor_1cm["ahead"], indoor_1cm["level"], indoor_1cm["behind"]) == (2, 0, 0)
    indoor_2cm = rows[("ours", "indoor", "accuracy", 0.02)]  # -1 and +1
    assert indoor_2cm["mean"] == pytest.approx(0.0, abs=1e-9) and (
        indoor_2cm["ahead"],
        indoor_2cm["behind"],
    ) == (1, 1)
    everywhere_5cm = rows[("ours", "all", "accuracy", 0.05)]  # 0, -1, 0 over three scenes
    assert everywhere_5cm["num_scenes"] == 3 and everywhere_5cm["mean"] == pytest.approx(-1 / 3)
    assert (everywhere_5cm["ahead"], everywhere_5cm["level"], everywhere_5cm["behind"]) == (0, 2, 1)
    assert rows[("ours", "outdoor", "completeness", 0.01)]["level"] == 1
    assert np.isnan(rows[("ours", "outdoor", "accuracy", 0.02)]["stderr"])  # one scene: no spread
    # The raw keypoints ran on one scene only: compared there alone.
    assert rows[("none", "all", "accuracy", 0.01)]["num_scenes"] == 1
    assert rows[("none", "all", "accuracy", 0.01)]["mean"] == pytest.approx(-20.0)
    table = bench.paired_markdown(list(rows.values()))
    assert "| ours - official | indoor | accuracy | 2 | +4.00 ± 2.00 (2/0/0) |" in table
    with pytest.raises(XRefineError, match="--baseline 'mine': not among the methods run"):
        bench.paired_differences(results, "mine", "sift")


def test_surface_rows_are_paired_where_both_runs_have_the_mesh_scores(bench):
    results = [result("i1", "indoor", m, (0.9, 0.95, 0.99)) for m in ("official", "ours")]
    assert {r["metric"] for r in bench.paired_differences(results, "official", "sift")} == {
        "accuracy",
        "completeness",
    }  # no rendered mesh: no surface rows
    for r, share in zip(results, (0.80, 0.83)):
        r[bench.SURFACE] = {"tolerances": [0.01], "accuracies": [share]}
    rows = {(r["category"], r["metric"]): r for r in bench.paired_differences(results, "official", "sift")}
    assert rows[("all", "surface accuracy")]["mean"] == pytest.approx(3.0)  # 83 - 80 %, in points
    assert rows[("all", "surface accuracy")]["tolerance"] == 0.01


def test_surface_scores_count_every_point_on_both_sides_of_the_rendered_mesh(bench, synthetic_scene_small):
    """Where the rays through a grid of pixels meet the rendered surface, the points are within every
    tolerance of it; moved 10 cm along the ray towards the camera they are beyond it in front, moved 10 cm
    away beyond it behind (pixels whose surface faces the camera within 60 degrees: 10 cm along the ray
    is more than 5 cm off that surface)."""
    gt = SceneGroundTruth.load(synthetic_scene_small)
    name = gt.image_names[0]
    xs, ys = np.meshgrid(np.linspace(40, 440, 12), np.linspace(40, 280, 8))
    points, valid = gt.unproject(name, np.c_[xs.ravel(), ys.ravel()])
    center = gt.center(name)
    ray = points[valid] - center
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    _, triangle = gt.raycaster.intersect(center, ray)
    normal = gt.raycaster.normals[triangle]
    facing = np.abs(np.einsum("ij,ij->i", normal, ray)) > 0.5 * np.linalg.norm(normal, axis=1)
    points, ray = points[valid][facing], ray[facing]
    centers = np.broadcast_to(center, points.shape)
    assert len(points) > 40
    tolerances = (0.01, 0.02)
    on = bench.surface_scores(gt, points, centers, tolerances)
    assert on["accuracies"] == [1.0, 1.0] and on["in_front"] == on["behind"] == [0.0, 0.0]
    assert on["num_points"] == len(points) and on["tolerances"] == [0.01, 0.02]
    front = bench.surface_scores(gt, points - 0.1 * ray, centers, tolerances)
    assert front["accuracies"] == [0.0, 0.0] and front["in_front"] == [1.0, 1.0]
    behind = bench.surface_scores(gt, points + 0.1 * ray, centers, tolerances)
    assert behind["behind"][0] == 1.0 and behind["in_front"] == [0.0, 0.0]
    # at 2 cm a few land near another surface (behind a thin object): within it there, never in front
    assert np.add(behind["behind"], behind["accuracies"]).tolist() == [1.0, 1.0]


def test_renders_take_the_scan_step_and_refuse_a_scene_made_otherwise(bench, tmp_path):
    (scene,) = bench.render(tmp_path, 5, 1, images=3, width=160, quiet=True, scan_step_deg=1.0)
    meta = scene.root / "ground_truth" / "scene.json"
    assert json.loads(meta.read_text())["scan_settings"]["step_deg"] == 1.0
    stamp = meta.stat().st_mtime_ns
    bench.render(tmp_path, 5, 1, images=3, width=160, quiet=True, scan_step_deg=1.0)  # reused as it is
    bench.render(tmp_path, 5, 1, images=3, width=160, quiet=True)  # no step asked: any step will do
    assert meta.stat().st_mtime_ns == stamp
    for images, width, step, asked in (
        (3, 160, 0.5, "every 0.5"),
        (4, 160, 1.0, "for 4 of"),
        (3, 200, 1.0, "200 px"),
    ):
        with pytest.raises(
            XRefineError, match=rf"rendered with 3 views of 160 px and scans every 1.0 degrees, .*{asked}"
        ):
            bench.render(tmp_path, 5, 1, images=images, width=width, quiet=True, scan_step_deg=step)
    assert meta.stat().st_mtime_ns == stamp  # refused, not re-rendered


def test_weight_names_are_checked(bench):
    assert bench.parse_weights(["ours=xrefine_small_second", "b.2=/x/y.pth"]) == {
        "ours": "xrefine_small_second",
        "b.2": "/x/y.pth",
    }
    for bad, message in (
        (["ours"], "expected NAME=SPEC"),
        (["a/b=x"], "expected NAME=SPEC"),
        (["none=x"], "taken by the raw keypoints"),
        (["a=x", "a=y"], "given twice"),
    ):
        with pytest.raises(XRefineError, match=message):
            bench.parse_weights(bad)
    assert (bench.official_label(1), bench.official_label(2)) == (
        "official",
        "official_p2",
    )  # no clash in a folder


@pytest.mark.slow
def test_same_weights_under_two_names_tie_on_every_scene(
    bench, synthetic_scene_small, synthetic_scene_outdoor, tmp_path
):
    scene_root = tmp_path / "scenes"
    scene_root.mkdir()
    # The test run's rendered scenes have seeds 11 (indoor) and 12 (outdoor): exactly what render() would name them.
    (scene_root / "indoor_11").symlink_to(synthetic_scene_small)
    (scene_root / "outdoor_12").symlink_to(synthetic_scene_outdoor)
    stamp = (synthetic_scene_small / "ground_truth" / "scene.json").stat().st_mtime_ns
    scenes = bench.render(scene_root, 11, 2, images=5, width=480, quiet=True)
    assert [s.name for s in scenes] == ["indoor_11", "outdoor_12"]
    assert [s.category for s in scenes] == ["indoor", "outdoor"]
    assert (synthetic_scene_small / "ground_truth" / "scene.json").stat().st_mtime_ns == stamp  # reused

    out = tmp_path / "out"
    summary = bench.main(
        scenes, out, {"a": "xrefine_small_second", "b": "xrefine_small_second"}, "a", quiet=True
    )
    for scene in ("indoor_11", "outdoor_12"):
        base = out / scene / "sift"
        assert sorted(p.name for p in base.iterdir() if p.is_dir()) == ["a", "b", "none"]
        a, b = (json.loads((base / m / "results.json").read_text()) for m in ("a", "b"))
        assert (a["method"], b["method"], a["refinement_method"]) == ("a", "b", "xrefine")
        assert a["weights"] == "xrefine_small_second" and a["refinement"]["keypoints_refined"] > 0
        assert a["evaluation"] == b["evaluation"]  # same matches, same weights: the same numbers
        raw = json.loads((base / "none" / "results.json").read_text())
        assert raw["evaluation"] != a["evaluation"]
    ties = [r for r in summary["paired"] if r["method"] == "b"]
    assert len(ties) == 3 * 3 * 3  # categories x metrics (surface accuracy too: rendered scenes) x tolerances
    surface = [r for r in summary["paired"] if r["metric"] == "surface accuracy" and r["method"] == "none"]
    assert len(surface) == 3 * 3 and all(
        r["behind"] == r["num_scenes"] for r in surface if r["tolerance"] == 0.01
    )
    assert all(r["mean"] == 0 and r["level"] == r["num_scenes"] for r in ties)
    assert {r["category"]: r["num_scenes"] for r in ties} == {"indoor": 1, "outdoor": 1, "all": 2}
    assert {(r["method"], r["category"]) for r in summary["means"]} == {
        (m, c) for m in ("none", "a", "b") for c in ("indoor", "outdoor", "all")
    }
    for name in ("results.md", "results.csv", "results.png", "paired.md", "summary.json"):
        assert (out / name).stat().st_size > 0

    # A finished folder is reused only for the weights and options that made it, never silently for others.
    with pytest.raises(
        XRefineError,
        match=r"indoor_11/sift/b/results.json: made by xrefine with weights "
        r"xrefine_small_second and options \{\}, asked for xrefine with "
        r"weights /elsewhere.pt and options \{\}; give this run another name",
    ):
        bench.main(scenes, out, {"a": "xrefine_small_second", "b": "/elsewhere.pt"}, "a", quiet=True)
    with pytest.raises(XRefineError, match=r"sift/a/results.json: .* asked for .* options \{'passes': 2\}"):
        bench.main(scenes, out, {"a": "xrefine_small_second"}, "a", quiet=True, passes=2)
