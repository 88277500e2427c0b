"""Aggregating per-scene results like PixSfM's ETH3D tables: mean over scenes, indoor / outdoor separately,
percentages with two decimals; written as markdown, CSV and a PNG plot of the scores against tolerance."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

CATEGORIES = ("indoor", "outdoor", "all")


def aggregate(results: list[dict]) -> list[dict]:
    """One row per (features, method, category): mean accuracy/completeness per tolerance over scenes."""
    rows = []
    keys = sorted({(r["features"], r["method"]) for r in results}, key=lambda k: (k[0], k[1] != "none", k[1]))
    for features, method in keys:
        runs = [r for r in results if (r["features"], r["method"]) == (features, method)]
        for category in CATEGORIES:
            subset = [r for r in runs if category == "all" or r["category"] == category]
            if not subset:
                continue
            tolerances = subset[0]["evaluation"]["tolerances"]
            rows.append({
                "features": features, "method": method, "category": category, "num_scenes": len(subset),
                "tolerances": tolerances,
                "accuracy": [float(np.mean([r["evaluation"]["accuracies"][i] for r in subset])) * 100
                             for i in range(len(tolerances))],
                "completeness": [float(np.mean([r["evaluation"]["completenesses"][i] for r in subset])) * 100
                                 for i in range(len(tolerances))],
                "num_points3D": float(np.mean([r["triangulation"]["num_points3D"] for r in subset])),
            })
    return rows


def tolerance_label(t: float) -> str:
    return f"{t * 100:g}cm"


def markdown_table(rows: list[dict]) -> str:
    if not rows:
        return "(no results)\n"
    labels = [tolerance_label(t) for t in rows[0]["tolerances"]]
    header = (["features", "refinement", "scenes", "category"] + [f"accuracy {x}" for x in labels]
              + [f"completeness {x}" for x in labels] + ["points"])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = ([r["features"], r["method"], str(r["num_scenes"]), r["category"]]
                 + [f"{v:.2f}" for v in r["accuracy"]] + [f"{v:.2f}" for v in r["completeness"]]
                 + [f"{r['num_points3D']:.0f}"])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        if not rows:
            return
        labels = [tolerance_label(t) for t in rows[0]["tolerances"]]
        writer.writerow(["features", "method", "category", "num_scenes"] + [f"accuracy_{x}" for x in labels]
                        + [f"completeness_{x}" for x in labels] + ["num_points3D"])
        for r in rows:
            writer.writerow([r["features"], r["method"], r["category"], r["num_scenes"]]
                            + [f"{v:.2f}" for v in r["accuracy"]] + [f"{v:.2f}" for v in r["completeness"]]
                            + [f"{r['num_points3D']:.0f}"])


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for r in (r for r in rows if r["category"] == "all"):
        tol_cm = [t * 100 for t in r["tolerances"]]
        label = f"{r['features']} + {r['method']}"
        axes[0].plot(tol_cm, r["accuracy"], marker="o", label=label)
        axes[1].plot(tol_cm, r["completeness"], marker="o", label=label)
    for ax, title in zip(axes, ("accuracy", "completeness")):
        ax.set_xlabel("tolerance [cm]")
        ax.set_ylabel(f"{title} [%]")
        ax.set_title(f"ETH3D triangulation: {title}\n(mean over scenes)", fontsize=10)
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
