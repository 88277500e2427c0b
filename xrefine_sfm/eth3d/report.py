"""Aggregating per-scene results like PixSfM's ETH3D tables: mean over scenes, indoor / outdoor separately,
percentages with two decimals; written as markdown, CSV and a PNG plot of the scores against tolerance."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

CATEGORIES = ("indoor", "outdoor", "all")
ACCURACY_MARGIN = 5.0  # percentage points below the lowest accuracy before rounding the axis down to 10 %
DEFINITIONS = (
    "Accuracy: the share of triangulated points that lie within the tolerance of the laser scan.",
    "Completeness: the share of the scan's points that have a triangulated point within the tolerance.",
    "A few percent completeness is normal: a few thousand sparse points cannot cover a scan of millions.",
)


def aggregate(results: list[dict]) -> list[dict]:
    """One row per (features, method, category): mean accuracy/completeness per tolerance over scenes.

    No "all" row when every scene is of one category: it would repeat that category's row."""
    rows = []
    keys = sorted({(r["features"], r["method"]) for r in results}, key=lambda k: (k[0], k[1] != "none", k[1]))
    for features, method in keys:
        runs = [r for r in results if (r["features"], r["method"]) == (features, method)]
        largest = 0  # scenes in the largest category so far
        for category in CATEGORIES:
            subset = [r for r in runs if category == "all" or r["category"] == category]
            if not subset or (category == "all" and largest == len(runs)):
                continue
            largest = max(largest, len(subset))
            rows.append(mean_row(features, method, category, subset))
    return rows


def mean_row(features: str, method: str, category: str, subset: list[dict]) -> dict:
    """Percent means over the scenes of ``subset`` (one run per scene)."""
    tolerances = subset[0]["evaluation"]["tolerances"]

    def mean(metric: str, i: int) -> float:
        return float(np.mean([r["evaluation"][metric][i] for r in subset])) * 100

    return {
        "features": features,
        "method": method,
        "category": category,
        "num_scenes": len(subset),
        "tolerances": tolerances,
        "accuracy": [mean("accuracies", i) for i in range(len(tolerances))],
        "completeness": [mean("completenesses", i) for i in range(len(tolerances))],
        "num_points3D": float(np.mean([r["triangulation"]["num_points3D"] for r in subset])),
    }


def overall_rows(rows: list[dict]) -> list[dict]:
    """The row over all scenes of each (features, method): "all", or its only category's."""
    last = {}
    for r in rows:
        last[(r["features"], r["method"])] = r
    return list(last.values())


def changes(rows: list[dict]) -> list[str]:
    """One line per refined method: its change against raw keypoints of the same features over all scenes,
    e.g. "refinement (sift + xrefine vs raw sift): accuracy +2.91 points at 1 cm, +1.10 at 2 cm, ...; ..."."""
    overall = overall_rows(rows)
    raw = {r["features"]: r for r in overall if r["method"] == "none"}
    lines = []
    for r in overall:
        base = raw.get(r["features"])
        if r["method"] == "none" or base is None:
            continue
        parts = []
        for metric in ("accuracy", "completeness"):
            deltas = [
                f"{a - b:+.2f}{' points' if i == 0 else ''} at {tolerance_label(t, ' ')}"
                for i, (a, b, t) in enumerate(zip(r[metric], base[metric], r["tolerances"]))
            ]
            parts.append(f"{metric} " + ", ".join(deltas))
        name = f"{r['features']} + {r['method']} vs raw {r['features']}"
        lines.append(f"refinement ({name}): " + "; ".join(parts))
    return lines


def explanation(rows: list[dict]) -> str:
    """What the table's two scores mean, and what refinement changed (for below the table)."""
    return "\n".join([*DEFINITIONS, *changes(rows)]) + "\n"


def tolerance_label(t: float, space: str = "") -> str:
    return f"{t * 100:g}{space}cm"


def markdown_table(rows: list[dict]) -> str:
    if not rows:
        return "(no results)\n"
    labels = [tolerance_label(t) for t in rows[0]["tolerances"]]
    header = (
        ["features", "refinement", "scenes", "category"]
        + [f"accuracy {x}" for x in labels]
        + [f"completeness {x}" for x in labels]
        + ["points"]
    )
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = (
            [r["features"], r["method"], str(r["num_scenes"]), r["category"]]
            + [f"{v:.2f}" for v in r["accuracy"]]
            + [f"{v:.2f}" for v in r["completeness"]]
            + [f"{r['num_points3D']:.0f}"]
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        if not rows:
            return
        labels = [tolerance_label(t) for t in rows[0]["tolerances"]]
        writer.writerow(
            ["features", "method", "category", "num_scenes"]
            + [f"accuracy_{x}" for x in labels]
            + [f"completeness_{x}" for x in labels]
            + ["num_points3D"]
        )
        for r in rows:
            writer.writerow(
                [r["features"], r["method"], r["category"], r["num_scenes"]]
                + [f"{v:.2f}" for v in r["accuracy"]]
                + [f"{v:.2f}" for v in r["completeness"]]
                + [f"{r['num_points3D']:.0f}"]
            )


def accuracy_floor(rows: list[dict]) -> float:
    """Lower end of the accuracy axis: 0, or the lowest accuracy minus a margin rounded down to 10 %, so the
    axis neither hides the differences nor blows a 1-point change up to the whole plot."""
    lowest = min(min(r["accuracy"]) for r in rows)
    return max(0.0, math.floor((lowest - ACCURACY_MARGIN) / 10) * 10)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    overall = overall_rows(rows)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for r in overall:
        tol_cm = [t * 100 for t in r["tolerances"]]
        label = f"{r['features']} + {r['method']}"
        axes[0].plot(tol_cm, r["accuracy"], marker="o", label=label, clip_on=False)  # 100 % on the edge
        axes[1].plot(tol_cm, r["completeness"], marker="o", label=label)
    floor = accuracy_floor(overall)
    axes[0].set_ylim(floor, 100)
    axes[0].set_ylabel(f"accuracy [%] (axis from {floor:g} %): points within\nthe tolerance of the scan")
    axes[1].set_ylim(bottom=0)
    axes[1].set_ylabel("completeness [%] (axis from 0 %): scan points\nwith a triangulated point within it")
    for ax, title in zip(axes, ("accuracy", "completeness")):
        ax.set_xlabel("tolerance [cm]")
        ax.set_xticks([t * 100 for t in overall[0]["tolerances"]])
        ax.set_title(
            f"ETH3D triangulation: {title}\n(mean over {overall[0]['num_scenes']} scene"
            f"{'s' if overall[0]['num_scenes'] != 1 else ''})",
            fontsize=10,
        )
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_reports(results: list[dict], output_dir: Path) -> tuple[list[dict], str]:
    """results.md, results.csv, results.png in ``output_dir``; returns the rows and the markdown table."""
    rows = aggregate(results)
    table = markdown_table(rows)
    (output_dir / "results.md").write_text(table)
    write_csv(rows, output_dir / "results.csv")
    if rows:
        plot(rows, output_dir / "results.png")
    return rows, table
