"""`xrefine-sfm triangulate`: known-pose triangulation of a database's matches (``sfm.triangulation``)."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from ..sfm import triangulation
from ..sfm.triangulation import VERIFICATIONS

DESCRIPTION = triangulation.__doc__  # --help tells the steps as the library does


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--reference-model",
        type=Path,
        required=True,
        help="COLMAP model with the known poses (text or binary), e.g. "
        "ETH3D's dslr_calibration_undistorted/; its own 3D points are ignored",
    )
    parser.add_argument(
        "--database",
        type=Path,
        required=True,
        help="COLMAP database with keypoints and raw matches (only read; matched to the model by image name)",
    )
    parser.add_argument("--image-path", type=Path, required=True, help="image folder (for point colours)")
    parser.add_argument(
        "--output",
        type=Path,
        required=True,
        help="output folder: the model (.bin), reconstruction.ply, database.db, summary.json",
    )
    parser.add_argument(
        "--verification",
        choices=VERIFICATIONS,
        default="ransac",
        help="geometric verification: RANSAC essential matrix (4 px, >= 15 inliers, COLMAP's "
        "defaults), an epipolar check with the known poses (4 px), or none",
    )
    parser.add_argument("--threads", type=int, default=-1, help="triangulation threads (-1: all cores)")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the files of an earlier triangulation in a non-empty --output folder",
    )
    parser.add_argument("--quiet", action="store_true", help="only warnings and the final summary")


def run(args: argparse.Namespace) -> int:
    summary = triangulation.main(
        args.reference_model,
        args.database,
        args.image_path,
        args.output,
        args.verification,
        args.threads,
        args.overwrite,
    )
    print(json.dumps(asdict(summary), indent=2))
    return 0
