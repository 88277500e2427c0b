"""Benchmark: our shipped second-only weights against the official checkpoint on held-out synthetic scenes.

Scenes: the "bench" split (seeds 3000+, never used for training or validation), both presets, rendered into
the training cache's scene folder. For every pair of overlapping views, SIFT (pycolmap, as the ETH3D
pipeline) is matched by mutual nearest neighbours with the ratio test; the first image holds the reference.
The truth is the exact projection of the reference keypoint's surface point into the second image.
Matches whose unrefined member lies more than ``--max-error`` px from the truth (wrong matches, beyond any
refinement) are left out. Rows:
- ``pixel``: both keypoints quantised to pixel centres (as SuperPoint/XFeat report them);
- ``sift``: the sub-pixel SIFT positions.
Refinement runs as the official code does: reference patch at trunc(ref), member = floor(member) + 0.5 + delta.
``+ref offset`` also adds the reference's sub-pixel offset from its pixel centre to the member, which is what
aligning with the sub-pixel reference needs when the network aligns with the reference's pixel centre.
``resampled ref`` runs second-only weights as ``refine`` does by default (``--reference-mode resample``): the
reference patch cut by bilinear sampling centred exactly on the sub-pixel reference.
Two-view weights (both keypoints move) are scored by how far the refined pair is from corresponding:
|refined2 - true correspondence of refined1| (exact, by ray casting), under the method name ``<name> [match]``.
A second table splits every all-scene row by the unrefined member's distance to the truth (0-1, 1-2, 2-3,
3-4 px): the few matches that start far off are where networks differ most and decide ETH3D's 2/5 cm entries.
Standard errors: a seeded bootstrap over the view pairs (``--bootstrap`` draws; a pair's matches share its
images, so pairs, not matches, are the independent units), the same draws for every method of a row, so
each method's difference to ``--baseline`` (default: the first ``--weights``) gets a paired standard error
too: a candidate is worse than the baseline beyond the noise where its difference exceeds about two of them.

    .venv/bin/python pipelines/bench_weights.py --output outputs/bench_weights.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from xrefine_sfm.network.inference import InferenceOptions, image_to_tensor, refine_pair, refine_tracks
from xrefine_sfm.network.patches import extract_patches, extract_patches_bilinear, patch_base
from xrefine_sfm.network.weights import load_weights
from xrefine_sfm.sfm.matching import match_mutual_nn
from xrefine_sfm.synthetic import SceneGroundTruth
from xrefine_sfm.training.keypoints import detect, quantise
from xrefine_sfm.training.scenes import overlapping_pairs, render_scenes, split_specs

OFFICIAL = {
    "official second-only": "xrefine_small_general_adjust_only_second_keypoint.pth",
    "official two-view": "xrefine_small_general.pth",
}
BENCH_SCENES, BENCH_IMAGES, BENCH_WIDTH = 4, 6, 800
MAX_ERROR = 4.0  # px
BOOTSTRAP_DRAWS, BOOTSTRAP_SEED = 200, 0
STATISTICS = ("median", "p90", "mean")
INITIAL_ERROR_BINS = (0.0, 1.0, 2.0, 3.0, MAX_ERROR)  # px, the last bin closed


def read_rgb(gt: SceneGroundTruth, name: str) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imread(str(gt.scene_dir / "images" / name)), cv2.COLOR_BGR2RGB)


def scene_matches(gt: SceneGroundTruth, max_error: float) -> list[dict]:
    """Per unordered overlapping pair: images, matched keypoints and truths for both keypoint types."""
    features = {}
    for name in gt.image_names:
        rgb = read_rgb(gt, name)
        gray = np.clip(np.rint(rgb.astype(np.float64) @ [0.299, 0.587, 0.114]), 0, 255).astype(np.uint8)
        features[name] = (rgb, *detect(gray))
    pairs = []
    for src, dst, _ in overlapping_pairs(gt):
        if src > dst:
            continue
        (rgb1, kp1, d1), (rgb2, kp2, d2) = features[src], features[dst]
        matches, _ = match_mutual_nn(d1, d2)
        ref, member = kp1[matches[:, 0]], kp2[matches[:, 1]]
        entry = {"image1": rgb1, "image2": rgb2, "src": src, "dst": dst}
        for kind, (r, m) in {"sift": (ref, member), "pixel": (quantise(ref), quantise(member))}.items():
            truth, valid = gt.correspondences(src, r, dst)
            keep = valid & (np.linalg.norm(np.nan_to_num(m - truth, nan=1e9), axis=1) <= max_error)
            entry[kind] = (r[keep], m[keep], truth[keep])
        pairs.append(entry)
    return pairs


def resampled_reference(model, pair: dict, ref: np.ndarray, member: np.ndarray) -> np.ndarray:
    """Refined members with the reference patch cut exactly at the sub-pixel reference (refine's default)."""
    references = extract_patches_bilinear(pair["image1"], ref)
    members = extract_patches(pair["image2"], member)
    delta, _ = refine_tracks(
        model, references, members, np.arange(len(ref)), InferenceOptions(precision="fp32")
    )
    return patch_base(member) + delta


def stats(errors: np.ndarray) -> dict:
    return {
        "median": float(np.median(errors)),
        "p90": float(np.percentile(errors, 90)),
        "mean": float(errors.mean()),
        "count": int(len(errors)),
    }


def statistic_draws(pairs: list[np.ndarray], draws: np.ndarray) -> np.ndarray:
    """[draws, 3]: median, p90 and mean of the errors of the view pairs each bootstrap draw picked."""
    out = np.empty((len(draws), len(STATISTICS)))
    for d, picked in enumerate(draws):
        errors = np.concatenate([pairs[i] for i in picked])
        out[d] = np.median(errors), np.percentile(errors, 90), errors.mean()
    return out


def with_standard_errors(
    per_pair: dict[str, list[np.ndarray]],
    baselines: dict[str, str] | None = None,
    num_draws: int = BOOTSTRAP_DRAWS,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, dict]:
    """``stats`` of each method's errors (``per_pair``: one array per view pair, the same pairs for every
    method) with bootstrap standard errors over the pairs (key ``se``) and, for every method ``baselines``
    maps to another, the paired difference to it (``vs_baseline``: method minus baseline, its standard error)."""
    num_pairs = {len(pairs) for pairs in per_pair.values()}
    if len(num_pairs) != 1:
        raise ValueError(f"methods scored on different numbers of view pairs: {sorted(num_pairs)}")
    size = num_pairs.pop()
    draws = np.random.default_rng(seed).integers(0, size, (num_draws, size))
    boot = {method: statistic_draws(pairs, draws) for method, pairs in per_pair.items()}
    table = {}
    for method, pairs in per_pair.items():
        row = stats(np.concatenate(pairs))
        row["se"] = dict(zip(STATISTICS, boot[method].std(axis=0, ddof=1).tolist()))
        baseline = (baselines or {}).get(method)
        if baseline is not None:
            diff = boot[method] - boot[baseline]
            base = stats(np.concatenate(per_pair[baseline]))
            row["vs_baseline"] = {"baseline": baseline} | {
                key: value
                for name, se in zip(STATISTICS, diff.std(axis=0, ddof=1))
                for key, value in ((name, row[name] - base[name]), (f"{name}_se", float(se)))
            }
        table[method] = row
    return table


def initial_error_bin(initial: np.ndarray) -> np.ndarray:
    """Bin index of each unrefined member's distance to the truth (``INITIAL_ERROR_BINS``, the top edge in the last)."""
    return np.digitize(initial, INITIAL_ERROR_BINS[1:-1])


def bin_label(index: int) -> str:
    return f"{INITIAL_ERROR_BINS[index]:g}-{INITIAL_ERROR_BINS[index + 1]:g} px"


def main(
    cache_dir: Path,
    official_dir: Path,
    candidates: dict[str, str],
    max_error: float = MAX_ERROR,
    threads: int = 1,
    baseline: str | None = None,
    num_draws: int = BOOTSTRAP_DRAWS,
) -> dict:
    """``baseline``: the network (a name of ``candidates`` or OFFICIAL) every other is differenced against."""
    torch.set_num_threads(threads)
    models = {name: load_weights(official_dir / file) for name, file in OFFICIAL.items()}
    models.update({name: load_weights(spec) for name, spec in candidates.items()})
    network_of: dict[str, tuple[str, str]] = {}  # method -> (network, what follows its name)
    specs = split_specs("bench", BENCH_SCENES, BENCH_IMAGES, BENCH_WIDTH)
    errors: dict[tuple[str, str, str], list[np.ndarray]] = {}  # rows of (initial error, error)
    for spec, folder in zip(specs, render_scenes(cache_dir / "scenes", specs)):
        gt = SceneGroundTruth.load(folder)
        for pair in scene_matches(gt, max_error):
            im1, im2 = image_to_tensor(pair["image1"]), image_to_tensor(pair["image2"])
            for kind in ("pixel", "sift"):
                ref, member, truth = pair[kind]
                if len(ref) == 0:
                    continue
                initial = np.linalg.norm(member - truth, axis=1)
                rows = {"unrefined": member}
                offset = ref - quantise(ref)
                for name, model in models.items():
                    refined1, refined2 = refine_pair(model, im1, im2, ref, member)
                    if model.head == "two-view":
                        moved_truth, valid = gt.correspondences(pair["src"], refined1, pair["dst"])
                        rows[f"{name} [match]"] = (np.where(valid[:, None], refined2, np.nan), moved_truth)
                        continue
                    rows[name] = refined2
                    if kind == "sift":
                        rows[f"{name} +ref offset"] = refined2 + offset
                        rows[f"{name} resampled ref"] = resampled_reference(model, pair, ref, member)
                for method, xy in rows.items():
                    network = next((n for n in models if method == n or method.startswith(f"{n} ")), None)
                    if network is not None:
                        network_of[method] = (network, method[len(network) :])
                    xy, target = xy if isinstance(xy, tuple) else (xy, truth)
                    err = np.linalg.norm(xy - target, axis=1)
                    finite = np.isfinite(err)
                    for preset in (spec.preset, "all"):
                        errors.setdefault((preset, kind, method), []).append(
                            np.stack([initial[finite], err[finite]], axis=1)
                        )
    baselines = {
        method: f"{baseline}{suffix}"
        for method, (network, suffix) in network_of.items()
        if baseline is not None and network != baseline and f"{baseline}{suffix}" in network_of
    }
    order = {"all": 0, "indoor": 1, "outdoor": 2, "pixel": 0, "sift": 1}
    keys = sorted(errors, key=lambda k: (order[k[0]], order[k[1]]))  # stable: methods keep their order
    table, by_initial = {}, {}
    for group in dict.fromkeys(key[:2] for key in keys):
        per_pair = {k[2]: [rows[:, 1] for rows in errors[k]] for k in keys if k[:2] == group}
        scored = with_standard_errors(per_pair, baselines, num_draws)
        table.update({f"{group[0]}/{group[1]}/{method}": row for method, row in scored.items()})
    for preset, kind, method in keys:
        rows = np.concatenate(errors[(preset, kind, method)])
        if preset != "all" or method == "unrefined":  # unrefined: the bin edges themselves
            continue
        bins = initial_error_bin(rows[:, 0])
        by_initial[f"{kind}/{method}"] = {
            bin_label(b): stats(rows[bins == b, 1])
            for b in range(len(INITIAL_ERROR_BINS) - 1)
            if (bins == b).any()
        }
    return {
        "scenes": [s.name for s in specs],
        "max_error_px": max_error,
        "bootstrap": {"unit": "view pair", "draws": num_draws, "seed": BOOTSTRAP_SEED, "baseline": baseline},
        "rows": table,
        "by_initial_error": by_initial,
    }


def print_table(result: dict) -> None:
    draws = result["bootstrap"]["draws"]
    print(f"px, ± the bootstrap standard error over view pairs ({draws} draws)")
    print(f"{'scenes / keypoints / method':<62} {'median':>14} {'p90':>14} {'mean':>14} {'count':>7}")
    for key, row in result["rows"].items():
        cells = "".join(f" {row[name]:7.3f}±{row['se'][name]:.3f}" for name in STATISTICS)
        print(f"{key:<62}{cells} {row['count']:7d}")
    paired = {key: row["vs_baseline"] for key, row in result["rows"].items() if "vs_baseline" in row}
    if paired:
        print(f"\nminus {result['bootstrap']['baseline']} on the same matches (paired bootstrap), px")
        print(f"{'scenes / keypoints / method':<62} {'median':>16} {'p90':>16} {'mean':>16}")
        for key, diff in paired.items():
            cells = "".join(f" {diff[name]:+8.3f}±{diff[name + '_se']:.3f}" for name in STATISTICS)
            print(f"{key:<62}{cells}")
    labels = [bin_label(b) for b in range(len(INITIAL_ERROR_BINS) - 1)]
    width = max(len(key) for key in result["by_initial_error"]) + 1
    print(
        f"\nall scenes, by unrefined error: median / p90 px (count)\n{'keypoints / method':<{width}}"
        + "".join(f"{label:>22}" for label in labels)
    )
    for key, bins in result["by_initial_error"].items():
        cells = [
            f"{bins[label]['median']:.3f} / {bins[label]['p90']:.3f} ({bins[label]['count']})"
            if label in bins
            else "-"
            for label in labels
        ]
        print(f"{key:<{width}}" + "".join(f"{cell:>22}" for cell in cells))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=Path("/tmp/xrefine_train_cache"),
        help="training cache whose scenes/ folder holds (or receives) the benchmark scenes",
    )
    parser.add_argument(
        "--official-dir",
        type=Path,
        default=Path("/work/shared/reference/weights"),
        help="folder with the official checkpoints (comparison only)",
    )
    parser.add_argument(
        "--weights",
        nargs="+",
        default=["ours second-only=xrefine_small_second", "ours two-view=xrefine_small_twoview"],
        metavar="NAME=SPEC",
        help="our weights to compare: a shipped name or a path to a .pt",
    )
    parser.add_argument(
        "--max-error",
        type=float,
        default=MAX_ERROR,
        help="leave out matches whose unrefined member is farther than this from the truth (px)",
    )
    parser.add_argument(
        "--baseline",
        help="network every other is differenced against, with paired standard errors (default: the first "
        "--weights; a name of --weights or 'official second-only' / 'official two-view')",
    )
    parser.add_argument(
        "--bootstrap",
        type=int,
        default=BOOTSTRAP_DRAWS,
        help="bootstrap draws over the view pairs for the standard errors",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument(
        "--output", type=Path, default=Path("outputs/bench_weights.json"), help="JSON result file"
    )
    args = parser.parse_args()
    candidates = dict(item.split("=", 1) for item in args.weights)
    if args.bootstrap < 2:
        parser.error(f"--bootstrap {args.bootstrap}: give at least 2 draws")
    baseline = args.baseline or next(iter(candidates))
    if baseline not in {*candidates, *OFFICIAL}:
        parser.error(
            f"--baseline {baseline}: not one of the networks ({', '.join([*OFFICIAL, *candidates])})"
        )
    result = main(
        args.cache_dir, args.official_dir, candidates, args.max_error, args.threads, baseline, args.bootstrap
    )
    print_table(result)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=1) + "\n")
