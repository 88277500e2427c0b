"""Benchmark: networks on the labelled samples of real photos (a ``xrefine-sfm train-samples`` cache).

The trainer's validation rows (``training.validation.summarise``), scored against the track labels of real
photo sets instead of a render's truth: ``pixel`` (both keypoints on the pixel grid, member its own
detection, target the label of the reference's pixel centre), ``sift`` / ``resampled`` (sub-pixel
detections; the reference patch cut at trunc(kp) or resampled at the sub-pixel reference, as ``refine`` runs),
``across`` (the resampled row's error across the epipolar line only: what a track's depth error cannot move),
``gauss`` (label + the caches' Gaussian noise). A second table splits the across row by the in-plane rotation
between the two views (the rotation of the samples' Jacobian): the network sees both patches upright, and
that is where it adds its tail on these photos. Median and p90 px, before and after refinement, per photo
set and split. The labels carry their own error (``bench_track_labels.py``: median ~0.08 px on renders), so
these rows tell which network follows real photos' tracks better, not the absolute accuracy. This is what a
snapshot of a fine-tune on real samples is chosen on (the cache's validation sets, never the validation
photos of ``bench_real.py``).

    .venv/bin/python pipelines/bench_real_samples.py --cache /data/real_cache \\
        --weights v9=xrefine_small_second official=OFFICIAL.pth --output outputs/bench_real_samples.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from xrefine_sfm.network.weights import load_weights
from xrefine_sfm.training.cache import build_cache, recorded_config
from xrefine_sfm.training.samples import KINDS, SampleSet, in_plane_rotation_deg
from xrefine_sfm.training.validation import across_row, predict, summarise

ROWS = ("pixel", "sift", "resampled", "across", "gauss")
ROTATION_BUCKETS = ((0, 15), (15, 30), (30, 180))  # degrees, the last one closed


def rotation_rows(model, samples: SampleSet) -> dict[str, dict[str, float]]:
    """The across row of the detected members per bucket of the views' in-plane rotation, with its share."""
    detected = samples.subset(np.flatnonzero(samples.kind == KINDS.index("real-detected")))
    delta = predict(model, detected, first="patch1_exact")[1]
    rotation = in_plane_rotation_deg(detected.jacobian.astype(np.float64))
    out = {}
    for low, high in ROTATION_BUCKETS:
        chosen = np.flatnonzero((rotation >= low) & ((rotation < high) | (high == 180)))
        row = across_row(detected.subset(chosen), delta[chosen]) if len(chosen) else {}
        if row:
            out[f"{low}-{high}"] = {"share": len(chosen) / len(detected), **row}
    return out


def parse_weights(specs: list[str]) -> dict[str, str]:
    return dict(spec.split("=", 1) if "=" in spec else (spec, spec) for spec in specs)


def row_text(scores: dict, row: str) -> str:
    after = f"{scores[f'{row}_after_median']:.3f} / {scores[f'{row}_after_p90']:.3f}"
    if f"{row}_before_median" not in scores:
        return after
    return f"{scores[f'{row}_before_median']:.3f} / {scores[f'{row}_before_p90']:.3f} -> {after}"


def markdown(result: dict) -> str:
    lines = [
        "| set (split) | samples | weights | " + " | ".join(f"{r} median / p90 px" for r in ROWS) + " |",
        "|---|---|---|" + "---|" * len(ROWS),
    ]
    for name, entry in result["sets"].items():
        for weights, scores in entry["scores"].items():
            lines.append(
                f"| {name} ({entry['split']}) | {entry['samples']:,} | {weights} | "
                + " | ".join(row_text(scores, r) for r in ROWS)
                + " |"
            )
    lines += [
        "",
        "| set | weights | "
        + " | ".join(f"across p90 px, {low}-{high} deg (share)" for low, high in ROTATION_BUCKETS)
        + " |",
        "|---|---|" + "---|" * len(ROTATION_BUCKETS),
    ]
    for name, entry in result["sets"].items():
        for weights, buckets in entry["by_rotation"].items():
            cells = [
                f"{b['across_before_p90']:.3f} -> {b['across_after_p90']:.3f} ({100 * b['share']:.0f} %)"
                if (b := buckets.get(f"{low}-{high}"))
                else "-"
                for low, high in ROTATION_BUCKETS
            ]
            lines.append(f"| {name} | {weights} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--cache", type=Path, required=True, help="a train-samples cache (its --output)")
    parser.add_argument(
        "--weights",
        nargs="+",
        default=["v9=xrefine_small_second"],
        metavar="[NAME=]WEIGHTS",
        help="shipped names or paths (.pt of ours, .pth official)",
    )
    parser.add_argument("--sets", nargs="+", help="only these photo sets (default: all in the cache)")
    parser.add_argument(
        "--max-samples", type=int, default=20000, help="per set: a fixed random subset of this many samples"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--output", type=Path, default=Path("outputs/bench_real_samples.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = recorded_config(args.cache, "second")
    shards = build_cache(args.cache, "second", config)
    models = {name: load_weights(spec) for name, spec in parse_weights(args.weights).items()}
    result = {"command": "pipelines/bench_real_samples.py " + " ".join(argv or []), "sets": {}}
    for split, paths in shards.items():
        for path in paths:
            name = path.stem.removeprefix("real_")
            if args.sets and name not in args.sets:
                continue
            samples = SampleSet.load(path)
            if len(samples) > args.max_samples:
                keep = np.random.default_rng(0).permutation(len(samples))[: args.max_samples]
                samples = samples.subset(np.sort(keep))
            result["sets"][name] = {
                "split": split,
                "samples": len(samples),
                "scores": {weights: summarise(model, samples) for weights, model in models.items()},
                "by_rotation": {weights: rotation_rows(model, samples) for weights, model in models.items()},
            }
    import doc_tables  # pipelines/, this script's folder, is on sys.path

    doc_tables.write_results(args.output, result, markdown(result))
    return result


if __name__ == "__main__":
    main()
