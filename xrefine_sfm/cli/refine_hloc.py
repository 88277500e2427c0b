"""`xrefine-sfm refine-hloc`: refine hloc's features.h5 along its matches (``refinement.hloc``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from eval_eth3d.outputs import check_outputs

from .. import XRefineError
from ..refinement import hloc
from ..refinement.hloc import HLOC_MAX_SHIFT, REFERENCES
from .refine import add_refinement_arguments, options_from_args

DESCRIPTION = hloc.__doc__  # --help tells how, as the library does


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--features", type=Path, required=True, help="hloc features.h5 (only read)")
    parser.add_argument("--matches", type=Path, required=True, help="hloc matches.h5 (only read)")
    parser.add_argument(
        "--pairs",
        type=Path,
        required=True,
        help="pairs file ('name0 name1' per line): whose matches form the tracks",
    )
    parser.add_argument(
        "--image-path", type=Path, required=True, help="folder of the images (hloc's image_dir)"
    )
    parser.add_argument(
        "--output",
        type=Path,
        required=True,
        help="new features file: a copy of --features with the refined keypoints (float16 "
        "keypoints become float32, which the refinement needs)",
    )
    parser.add_argument(
        "--min-match-score",
        type=float,
        default=None,
        help="ignore matches whose matching_scores0 is below this; unset: use all",
    )
    parser.add_argument(
        "--skip-geometric-verification",
        action="store_true",
        help="build the tracks from all tentative matches (by default only each pair's RANSAC inliers, "
        "as hloc's reconstruction verifies them: an unverified wrong match joins two tracks and moves "
        "correct keypoints, which cost registrations in SfM from scratch; docs/benchmarks.md)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing --output or --report file"
    )
    add_refinement_arguments(parser, REFERENCES)
    parser.set_defaults(max_shift=HLOC_MAX_SHIFT)  # see refinement.hloc: larger moves cost registrations


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    check_outputs(
        [("--output", args.output), ("--report", args.report)],
        hloc.hloc_inputs(args.features, args.matches, args.pairs, args.image_path, args.weights),
        overwrite=args.overwrite,
        created=("--output",),
        error=XRefineError,
    )
    report = hloc.refine_hloc_features(
        args.features,
        args.matches,
        args.pairs,
        args.image_path,
        args.output,
        args.min_match_score,
        skip_geometric_verification=args.skip_geometric_verification,
        overwrite=args.overwrite,
        options=options,
    )
    if args.report:
        report.to_json(args.report)
    print(report.summary())
    return 0
