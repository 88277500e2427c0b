"""hloc SfM from scratch on raw and refined features: does refinement ever cost a registration? (issue 32)

Runs hloc itself (cvg/Hierarchical-Localization, installed with ``pip install --no-deps -e``; it is not a
dependency of xrefine-sfm, only of this benchmark) as a user would: SIFT (``extract_features.confs['sift']``),
exhaustive pairs, NN-ratio matching, then ``reconstruction.main`` once per mapper seed. The seed goes in as
``mapper_options={'random_seed': seed}``, which hloc passes to ``pycolmap.incremental_mapping`` as
``IncrementalPipelineOptions.random_seed`` (pycolmap 4.2.1); one mapper thread, so that a seed fixes the run.

Feature sets, all from the same hloc files, every one mapped with the same seeds:
- ``raw``: hloc's features as written;
- ``raw+jitter``: raw keypoints + N(0, 0.1 px), the control: how much the counts move when keypoints move by
  less than refinement moves them, for no reason;
- ``ours`` / ``official`` (the shipped weights, the official checkpoint), each ``before`` (what refine-hloc
  did before issue 32: tracks from all tentative matches, keypoints x, y only, no shift cap), ``after`` (the
  default now: tracks from each pair's RANSAC inliers, hloc's SIFT scales and orientations imported so that
  the scale check applies, moves capped at 1 px) and ``after, uncapped`` (the same without the cap).

Scores: per set, the registered images of the largest model over the seeds, and how often it holds more than
half of the photos (the main model; on Sacre Coeur the other outcome is a separate 3-image model); then, with
the poses of the raw run that registered the most images, a known-pose triangulation of each set (``xrefine_sfm.sfm.hloc_triangulation``, known-pose
verification) and its held-out reprojection error (every observation of every track with >= 3 views,
triangulated from the others: ``bench_real.held_out_errors``).

    .venv/bin/python pipelines/bench_hloc_sfm.py --output outputs/bench_hloc_sfm \\
        --official ../shared/reference/weights/xrefine_small_general_adjust_only_second_keypoint.pth
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pycolmap
from bench_real import DEFAULT_PHOTOS, cpu_info, held_out_errors, held_out_stats

from xrefine_sfm import XRefineError, logger
from xrefine_sfm.refinement.hloc import HLOC_MAX_SHIFT, refine_hloc_features
from xrefine_sfm.sfm import hloc_triangulation

JITTER_PX = 0.1
JITTER_SEED = 0
SHAPES = ("scales", "oris")  # what refine-hloc did not read before issue 32


def import_hloc():
    """hloc's modules, or a one-line error saying how to install it."""
    try:
        from hloc import extract_features, match_features, pairs_from_exhaustive, reconstruction
    except ImportError as err:
        raise XRefineError(
            f"this benchmark runs hloc, which is not installed ({err}); clone "
            "cvg/Hierarchical-Localization and `pip install --no-deps -e` it (it needs kornia, never "
            "torchvision)"
        ) from None
    return extract_features, match_features, pairs_from_exhaustive, reconstruction


def image_names(images: Path) -> list[str]:
    return sorted(p.name for p in images.iterdir() if p.is_file())


def hloc_files(images: Path, work: Path) -> tuple[Path, Path, Path]:
    """hloc's SIFT features, exhaustive pairs and NN-ratio matches of ``images``."""
    extract_features, match_features, pairs_from_exhaustive, _ = import_hloc()
    names = image_names(images)
    work.mkdir(parents=True, exist_ok=True)
    pairs = work / "pairs.txt"
    pairs_from_exhaustive.main(pairs, image_list=names)
    features = extract_features.main(
        extract_features.confs["sift"], images, work, feature_path=work / "features.h5"
    )
    matches = match_features.main(
        match_features.confs["NN-ratio"], pairs, features=features, matches=work / "matches.h5"
    )
    return features, pairs, Path(matches)


def jittered(features: Path, output: Path) -> Path:
    """A copy of ``features`` with every keypoint moved by N(0, JITTER_PX) on each axis (float32)."""
    shutil.copyfile(features, output)
    rng = np.random.default_rng(JITTER_SEED)
    with h5py.File(output, "r+") as f:
        for name in sorted(f):
            keypoints = f[name]["keypoints"]
            values = keypoints[()].astype(np.float32)
            attrs = dict(keypoints.attrs)
            del f[name]["keypoints"]
            moved = values + rng.normal(0, JITTER_PX, values.shape).astype(np.float32)
            f[name].create_dataset("keypoints", data=moved).attrs.update(attrs)
    return output


def without_shapes(features: Path, output: Path) -> Path:
    """A copy of ``features`` without hloc's scales and orientations (the refinement's input before issue
    32, which read x, y only)."""
    shutil.copyfile(features, output)
    with h5py.File(output, "r+") as f:
        for name in f:
            for key in SHAPES:
                if key in f[name]:
                    del f[name][key]
    return output


STAGES = {  # name: (as before issue 32, the shift cap)
    "before": (True, None),
    "after": (False, HLOC_MAX_SHIFT),
    "after, uncapped": (False, None),
}


def refined(features, matches, pairs, images, output: Path, weights: str | None, stage: str) -> dict:
    """Refine into ``output`` as refine-hloc does now, or as it did before issue 32 (``STAGES``)."""
    before, max_shift = STAGES[stage]
    source = without_shapes(features, output.with_suffix(".input.h5")) if before else features
    started = time.perf_counter()
    report = refine_hloc_features(
        source,
        matches,
        pairs,
        images,
        output,
        skip_geometric_verification=before,
        weights=weights,
        max_shift=max_shift,
        quiet=True,
    )
    return {
        "keypoints_in_tracks": report.keypoints_in_tracks,
        "keypoints_refined": report.keypoints_refined,
        "shift_px_median": report.shift_px_median,
        "seconds": time.perf_counter() - started,
    }


def map_seeds(features, matches, pairs, images, work: Path, seeds: range) -> list[dict]:
    """hloc's reconstruction.main once per seed; the largest model's size and where it was written."""
    reconstruction = import_hloc()[3]
    runs = []
    for seed in seeds:
        sfm_dir = work / f"seed{seed}"
        shutil.rmtree(sfm_dir, ignore_errors=True)
        rec = reconstruction.main(
            sfm_dir, images, pairs, features, matches, mapper_options={"random_seed": seed, "num_threads": 1}
        )
        runs.append(
            {
                "seed": seed,
                "images": rec.num_reg_images() if rec is not None else 0,
                "points": rec.num_points3D() if rec is not None else 0,
                "reprojection_error": rec.compute_mean_reprojection_error() if rec is not None else None,
                "model": str(sfm_dir),
            }
        )
    return runs


def known_pose(features, matches, pairs, images, reference: Path, work: Path) -> dict:
    """Known-pose triangulation with ``reference``'s poses and its held-out reprojection error."""
    rec = hloc_triangulation.main(work, reference, images, pairs, features, matches, overwrite=True)
    return {"points": rec.num_points3D(), "held_out": held_out_stats(held_out_errors(rec))}


def run(args: argparse.Namespace) -> dict:
    work = args.output / "work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    features, pairs, matches = hloc_files(args.images, work / "hloc")
    sets: dict[str, dict] = {"raw": {"features": features}}
    sets["raw+jitter"] = {"features": jittered(features, work / "jitter.h5")}
    weights = {"ours": None, **({"official": str(args.official)} if args.official else {})}
    for name, spec in weights.items():
        for stage in STAGES:
            output = work / f"{safe(name + '-' + stage)}.h5"
            refinement = refined(features, matches, pairs, args.images, output, spec, stage)
            sets[f"{name} {stage}"] = {"features": output, "refinement": refinement}
    seeds = range(args.seeds)
    for name, entry in sets.items():
        progress(f"mapping {name} with seeds 0..{args.seeds - 1}")
        entry["runs"] = map_seeds(entry["features"], matches, pairs, args.images, work / safe(name), seeds)
    photos = len(image_names(args.images))
    main_size = photos // 2 + 1  # more than half of the photos
    most = max(r["images"] for r in sets["raw"]["runs"])
    reference = next(Path(r["model"]) for r in sets["raw"]["runs"] if r["images"] == most)
    for name, entry in sets.items():
        sizes = [r["images"] for r in entry["runs"]]
        entry["registered"] = dict(sorted(Counter(sizes).items()))
        entry["mean_registered"] = float(np.mean(sizes))
        entry["main_model_runs"] = sum(s >= main_size for s in sizes)
        entry["known_pose"] = known_pose(
            entry["features"], matches, pairs, args.images, reference, work / f"{safe(name)}-known"
        )
        entry["features"] = str(entry["features"])
    return {
        "photos": photos,
        "main_model_images": main_size,
        "reference": str(reference),
        "seeds": args.seeds,
        "sets": sets,
    }


def safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def progress(message: str) -> None:
    print(f"[bench_hloc_sfm {time.strftime('%H:%M:%S')}] {message}", flush=True)


def fmt(value, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown(result: dict) -> str:
    seeds, main_size = result["seeds"], result["main_model_images"]
    lines = [
        f"| features | main model (>= {main_size} of {result['photos']} images) | mean images | "
        "largest model: images (runs) | known-pose held-out median / mean / p90 px (n) | points |",
        "|---|---|---|---|---|---|",
    ]
    for name, entry in result["sets"].items():
        held = entry["known_pose"]["held_out"]
        registered = ", ".join(f"{k}: {v}" for k, v in entry["registered"].items())
        lines.append(
            f"| {name} | {entry['main_model_runs']} / {seeds} | {entry['mean_registered']:.1f} | {registered} | "
            f"{fmt(held['median'])} / "
            f"{fmt(held['mean'])} / {fmt(held['p90'])} ({held['n']}) | {entry['known_pose']['points']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    started = time.perf_counter()
    import_hloc()  # fail before any work (and let hloc set its logger up before it is quietened)
    logger.setLevel("ERROR")  # the skipped pairs of every known-pose run: the reference lacks some images
    logging.getLogger("hloc").setLevel("WARNING")
    pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
    args.output.mkdir(parents=True, exist_ok=True)
    result = {
        "command": " ".join(sys.argv if argv is None else ["bench_hloc_sfm.py", *argv]),
        "cpu": cpu_info(),
        "pycolmap": pycolmap.__version__,
        **run(args),
    }
    result["wall_s"] = time.perf_counter() - started
    (args.output / "bench_hloc_sfm.json").write_text(json.dumps(result, indent=2) + "\n")
    table = markdown(result)
    (args.output / "bench_hloc_sfm.md").write_text(table)
    print(table)
    print(f"{result['wall_s']:.0f} s on {result['cpu']['model_name']}")
    return result


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--output",
        type=Path,
        default=Path("outputs/bench_hloc_sfm"),
        help="result folder: bench_hloc_sfm.json, bench_hloc_sfm.md and work/ (replaced on each run)",
    )
    parser.add_argument(
        "--images",
        type=Path,
        default=DEFAULT_PHOTOS,
        help="the photos to map (default: the 10 Sacre Coeur photos in ../shared/real/)",
    )
    parser.add_argument(
        "--official",
        type=Path,
        help="official *_adjust_only_second_keypoint.pth checkpoint (AGPL; only read)",
    )
    parser.add_argument("--seeds", type=int, default=20, help="mapper seeds 0 .. N-1 per feature set")
    return parser.parse_args(argv)


if __name__ == "__main__":
    try:
        main()
    except XRefineError as err:
        print(f"bench_hloc_sfm: error: {err}", file=sys.stderr)
        sys.exit(2)
