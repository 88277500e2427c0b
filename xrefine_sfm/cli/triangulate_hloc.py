"""`xrefine-sfm triangulate-hloc`: hloc's triangulation step on pycolmap 4.2 (``sfm.hloc_triangulation``)."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from ..sfm import hloc_triangulation

DESCRIPTION = hloc_triangulation.__doc__  # --help tells the steps as the library does


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Each option also takes hloc's spelling (``--sfm_dir``, ``--reference_sfm_model``...), so that a
    command line written for ``python -m hloc.triangulation`` works as it is."""
    parser.add_argument(
        "--sfm-dir",
        "--sfm_dir",
        type=Path,
        required=True,
        help="output folder: database.db, the model (.bin) and, with --refine, "
        "refined_features.h5; created if missing",
    )
    parser.add_argument(
        "--reference-model",
        "--reference_sfm_model",
        type=Path,
        required=True,
        help="COLMAP model (text or binary) with the known poses and intrinsics; its 3D points are ignored",
    )
    parser.add_argument(
        "--image-dir",
        "--image_dir",
        type=Path,
        required=True,
        help="image folder, names as in the model (for --refine and the points' colours)",
    )
    parser.add_argument(
        "--pairs",
        type=Path,
        required=True,
        help="pairs file ('name0 name1' per line): the pairs whose matches are imported; pairs naming "
        "an image the reference model lacks are skipped with a warning that counts them",
    )
    parser.add_argument("--features", type=Path, required=True, help="hloc features.h5 (only read)")
    parser.add_argument("--matches", type=Path, required=True, help="hloc matches.h5 (only read)")
    parser.add_argument(
        "--skip-geometric-verification",
        "--skip_geometric_verification",
        action="store_true",
        help="triangulate the raw matches (no verification)",
    )
    parser.add_argument(
        "--estimate-two-view-geometries",
        "--estimate_two_view_geometries",
        action="store_true",
        help="verify with RANSAC (essential matrix, 4 px) instead of the known poses "
        "(epipolar distance up to 4 px times the keypoints' uncertainty attribute)",
    )
    parser.add_argument(
        "--min-match-score",
        "--min_match_score",
        type=float,
        help="ignore matches whose matching_scores0 is below this; unset: use all",
    )
    parser.add_argument(
        "--refine",
        action="store_true",
        help="refine the keypoints with XRefine first, as refine-hloc with the same --features, "
        "--matches and --pairs (all pairs of --pairs, also those --strict-pairs would refuse: more tracks, "
        "and a refined file complete for hloc's other steps; tracks from each pair's RANSAC inliers, or "
        "with --skip-geometric-verification from all matches) and --max-shift none: with known poses no "
        "registration is at stake, so the moves are not capped at refine-hloc's 1 px; for refine-hloc's "
        "other options, run it and pass its output as --features",
    )
    parser.add_argument(
        "--weights",
        help="weights for --refine: shipped name (default: xrefine_small_second), an "
        "official *_adjust_only_second_keypoint.pth checkpoint or our .pt format",
    )
    parser.add_argument(
        "--device",
        default="cpu",
        choices=("cpu", "cuda", "auto"),
        help="where --refine's network runs (auto: cuda when available)",
    )
    parser.add_argument(
        "--strict-pairs",
        action="store_true",
        help="refuse a --pairs file that names an image the reference model lacks (by default those "
        "pairs are skipped with a warning)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a previous model in --sfm-dir (without it, one is refused)",
    )
    parser.add_argument("--quiet", action="store_true", help="only warnings and the final summary")
    parser.add_argument(
        "--verbose", action="store_true", help="also show COLMAP's own log (as hloc's --verbose)"
    )


def run(args: argparse.Namespace) -> int:
    import pycolmap

    from ..sfm import triangulation as tri

    if args.verbose:
        pycolmap.logging.minloglevel = int(pycolmap.logging.INFO)

    reconstruction = hloc_triangulation.main(
        args.sfm_dir,
        args.reference_model,
        args.image_dir,
        args.pairs,
        args.features,
        args.matches,
        args.skip_geometric_verification,
        args.estimate_two_view_geometries,
        args.min_match_score,
        verbose=not args.quiet,
        refine=args.refine,
        weights=args.weights,
        overwrite=args.overwrite,
        strict_pairs=args.strict_pairs,
        device=args.device,
    )
    summary = tri.TriangulationSummary.of(
        reconstruction, tri.count_verified_pairs(args.sfm_dir / hloc_triangulation.DATABASE)
    )
    print(json.dumps(asdict(summary), indent=2))
    print(f"written to {args.sfm_dir}")
    return 0
