"""The ETH3D tables, the sentences below them and the plot, from hand-made per-scene results."""

from __future__ import annotations

import pytest

from xrefine_sfm.eth3d.report import accuracy_floor, aggregate, explanation, markdown_table, write_reports

TOLERANCES = [0.01, 0.02, 0.05]


def run(
    scene: str,
    category: str,
    method: str,
    accuracies: list[float],
    completenesses: list[float],
    points: int = 3000,
) -> dict:
    """One scene's results.json, as the runner writes it (fractions)."""
    return {
        "scene": scene,
        "category": category,
        "features": "sift",
        "method": method,
        "evaluation": {"tolerances": TOLERANCES, "accuracies": accuracies, "completenesses": completenesses},
        "triangulation": {"num_points3D": points},
    }


ONE_SCENE = [
    run("room", "indoor", "none", [0.95, 0.98, 0.99], [0.020, 0.050, 0.090]),
    run("room", "indoor", "xrefine", [0.979, 0.991, 0.995], [0.023, 0.052, 0.091]),
]


def test_one_scene_is_one_row_per_method():
    rows = aggregate(ONE_SCENE)
    assert [(r["method"], r["category"], r["num_scenes"]) for r in rows] == [
        ("none", "indoor", 1),
        ("xrefine", "indoor", 1),
    ]
    assert len(markdown_table(rows).splitlines()) == 2 + 2  # header, rule, one line per method


def test_scenes_of_two_categories_keep_the_all_row():
    results = ONE_SCENE + [
        run("yard", "outdoor", "none", [0.9, 0.95, 0.99], [0.01, 0.02, 0.03]),
        run("yard", "outdoor", "xrefine", [0.9, 0.95, 0.99], [0.01, 0.02, 0.03]),
    ]
    rows = aggregate(results)
    assert [(r["method"], r["category"], r["num_scenes"]) for r in rows] == [
        ("none", "indoor", 1),
        ("none", "outdoor", 1),
        ("none", "all", 2),
        ("xrefine", "indoor", 1),
        ("xrefine", "outdoor", 1),
        ("xrefine", "all", 2),
    ]
    assert rows[2]["accuracy"][0] == pytest.approx(92.5)


def test_explanation_defines_the_scores_and_states_the_change_per_tolerance():
    text = explanation(aggregate(ONE_SCENE))
    lines = text.splitlines()
    assert lines[0] == (
        "Accuracy: the share of triangulated points that lie within the tolerance of the laser scan."
    )
    assert lines[1] == (
        "Completeness: the share of the scan's points that have a triangulated point within the tolerance."
    )
    assert "few thousand sparse points cannot cover a scan of millions" in text
    assert lines[3:] == [
        "refinement (sift + xrefine vs raw sift): accuracy +2.90 points at 1 cm, "
        "+1.10 at 2 cm, +0.50 at 5 cm; completeness +0.30 points at 1 cm, +0.20 at 2 cm, "
        "+0.10 at 5 cm"
    ]


def test_accuracy_axis_starts_at_a_round_floor_below_both_methods():
    rows = aggregate(ONE_SCENE)
    assert accuracy_floor(rows) == 90  # lowest 95.0, minus 5, rounded down to 10
    rows[0]["accuracy"][0] = 44.0
    assert accuracy_floor(rows) == 30
    rows[0]["accuracy"][0] = 3.0
    assert accuracy_floor(rows) == 0


def test_reports_are_written_with_the_plot(tmp_path):
    rows, table = write_reports(ONE_SCENE, tmp_path)
    assert (tmp_path / "results.md").read_text() == table
    assert (tmp_path / "results.csv").read_text().count("\n") == 3
    assert (tmp_path / "results.png").stat().st_size > 10_000
