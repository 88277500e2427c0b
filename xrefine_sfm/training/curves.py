"""The training curve: one CSV row per validation and a PNG plot of loss and validation errors."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the headless backend)

PLOTTED = (
    "pixel_after_median",
    "pixel_after_p90",
    "sift_after_median",
    "sift_engine_median",
    "resampled_after_median",
    "gauss_after_median",
)


def write_csv(path: Path, history: list[dict]) -> None:
    if not history:
        return
    columns = list(dict.fromkeys(k for row in history for k in row))
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(history)


def plot(path: Path, history: list[dict], title: str) -> None:
    if not history:
        return
    steps = [row["step"] for row in history]
    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(11, 4))
    ax_loss.plot(steps, [row["train_loss"] for row in history], marker=".")
    ax_loss.set(xlabel="step", ylabel="training loss (mean since last validation)", yscale="log")
    for key in PLOTTED:
        if key in history[-1]:
            ax_val.plot(steps, [row.get(key, float("nan")) for row in history], marker=".", label=key)
    for key in ("pixel_before_median", "sift_before_median"):
        if key in history[-1]:
            ax_val.axhline(history[-1][key], linestyle=":", color="gray")
    ax_val.set(xlabel="step", ylabel="validation error (px); dotted: before refinement")
    ax_val.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
