"""Refine the keypoints of a COLMAP database along its feature tracks (n-view XRefine).

    xrefine-sfm refine --database db.db --image-path images/ --weights W.pth
(W: an official *_adjust_only_second_keypoint checkpoint or our .pt format)
    xrefine-sfm refine ... --tracks-from sparse/0 --output-model refined/0 [--retriangulate] [--bundle-adjust]
(tracks from a reconstruction's 3D points instead of the database's matches)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from eval_eth3d.outputs import check_outputs

from .. import XRefineError
from ..refinement import options
from ..refinement.refine_options import RefineOptions
from ..refinement.tracks import REFERENCE_STRATEGIES


def add_refinement_arguments(
    parser: argparse.ArgumentParser, references: dict[str, str] = REFERENCE_STRATEGIES
) -> None:
    """The options of how keypoints are refined, shared by `refine` and `refine-hloc` (``references``: the
    --reference choices the command can honour)."""
    options.add_arguments(parser, RefineOptions, choices={"reference": references})
    parser.add_argument(
        "--report", type=Path, help="write the run's statistics to this JSON file (its folder must exist)"
    )


def options_from_args(args: argparse.Namespace, **fields) -> RefineOptions:
    """RefineOptions from the shared options (``add_refinement_arguments``) plus command-specific ``fields``."""
    return options.from_args(RefineOptions, args, **fields)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--database",
        type=Path,
        required=True,
        help="COLMAP database, refined in place unless --output is given: the file is replaced "
        "atomically (through a symlink, the file it points to), the original kept as NAME.bak "
        "(NAME.bak.1, .2 ... when that exists: a backup is never replaced). Refused while "
        "another process has it open. A run that refines nothing writes nothing",
    )
    parser.add_argument("--image-path", type=Path, required=True, help="folder of the database's images")
    parser.add_argument(
        "--output",
        type=Path,
        help="write the refined database to this new file (its folder must exist; not a name "
        "ending in -wal, -shm or -journal); the input is then only read, and may be read-only",
    )
    options.add_arguments(parser, RefineOptions, section="refine")
    add_refinement_arguments(parser)
    cluster = parser.add_argument_group(
        "on a Dask cluster (pip install 'xrefine-sfm[dask]'; without these options this process refines)"
    )
    options.add_arguments(cluster, RefineOptions, section="cluster")
    model = parser.add_argument_group("tracks from a reconstruction")
    options.add_arguments(model, RefineOptions, section="tracks")
    model.add_argument(
        "--output-model",
        type=Path,
        help="write the model with the refined 2D points here (never over --tracks-from)",
    )
    model.add_argument(
        "--retriangulate",
        action="store_true",
        help="re-estimate each 3D point of the output model from its refined observations "
        "(the model's poses, the model's tracks)",
    )
    model.add_argument(
        "--bundle-adjust",
        action="store_true",
        help="bundle-adjust the output model's 3D points (intrinsics and, unless --refine-poses, "
        "poses fixed)",
    )
    model.add_argument(
        "--refine-poses",
        action="store_true",
        help="let --bundle-adjust refine the camera poses too (gauge: two cameras' poses)",
    )


def run(args: argparse.Namespace) -> int:
    from ..refinement.along_reconstruction import check_model_options, model_outputs
    from ..refinement.along_reconstruction import main as refine_model
    from ..refinement.engine import refine_database  # torch: only when a run starts

    refine_options = options.from_args(RefineOptions, args, (True, "refine", "tracks", "cluster"))
    refine_options.check()
    check_model_options(
        args.tracks_from,
        args.output_model,
        args.retriangulate,
        args.bundle_adjust,
        args.refine_poses,
        args.overwrite,
    )
    check_outputs(
        [("--output", args.output), ("--report", args.report), *model_outputs(args.output_model)],
        [("--database", args.database), ("--image-path", args.image_path), ("--weights", args.weights)],
        sealed=[("--tracks-from", args.tracks_from)],
        overwrite=args.overwrite,
        created=("--output-model",),
        error=XRefineError,
    )
    update = None
    if args.tracks_from is None:
        report = refine_database(args.database, args.image_path, args.output, refine_options)
    else:
        report, update = refine_model(
            args.database,
            args.image_path,
            args.tracks_from,
            args.output_model,
            args.output,
            refine_options,
            args.retriangulate,
            args.bundle_adjust,
            args.refine_poses,
        )
    if args.report:
        report.to_json(args.report)
    print(report.summary())
    if update is not None:
        print(update.summary())
    return 0
