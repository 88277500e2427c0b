"""Refine the keypoints of a COLMAP database along its feature tracks (n-view XRefine).

    xrefine-sfm refine --database db.db --image-path images/ --weights W.pth
(W: an official *_adjust_only_second_keypoint checkpoint or our .pt format)
    xrefine-sfm refine ... --tracks-from sparse/0 --output-model refined/0 [--retriangulate] [--bundle-adjust]
(tracks from a reconstruction's 3D points instead of the database's matches)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .database import MATCH_SOURCES
from .inference import CPU_TOKENS_PER_BATCH, DEFAULT_BATCH_SIZE_CUDA, PRECISIONS, InferenceOptions
from .model import HEADS
from .refine import DEFAULT_MAX_EDGE, DEFAULT_REFERENCE_MODE, REFERENCE_MODES, RefineOptions, refine_database
from .refine_model import check_model_options
from .refine_model import main as refine_model
from .report import check_report_path
from .tracks import REFERENCE_STRATEGIES


def add_refinement_arguments(
    parser: argparse.ArgumentParser, references: dict[str, str] = REFERENCE_STRATEGIES
) -> None:
    """The options of how keypoints are refined, shared by `refine` and `refine-hloc` (``references``: the
    --reference choices the command can honour)."""
    parser.add_argument(
        "--weights",
        help="shipped weights name (default: xrefine_small_second), or the path of an official "
        "*_adjust_only_second_keypoint.pth checkpoint or of weights in our .pt format",
    )
    parser.add_argument(
        "--head",
        choices=HEADS,
        help="override the head the weights imply (second = refine towards a fixed reference)",
    )
    parser.add_argument(
        "--max-edge",
        type=int,
        default=DEFAULT_MAX_EDGE,
        help="refine at a working resolution with this long edge (px); 0 = full resolution",
    )
    parser.add_argument(
        "--reference",
        choices=tuple(references),
        default="degree",
        help="how each track's fixed reference keypoint is chosen: "
        + "; ".join(f"{k}: {v}" for k, v in references.items()),
    )
    parser.add_argument(
        "--reference-mode",
        choices=tuple(REFERENCE_MODES),
        default=DEFAULT_REFERENCE_MODE,
        help="how members are aligned with the reference: "
        + "; ".join(f"{k}: {v}" for k, v in REFERENCE_MODES.items()),
    )
    parser.add_argument(
        "--min-confidence",
        type=float,
        default=0.0,
        help="keep a member where it was when the network's confidence (how peaked its score "
        "map is: 0 flat .. 1 as sharp as it can be) is below this",
    )
    parser.add_argument(
        "--max-shift",
        type=float,
        default=None,
        help="keep a member where it was when it would move farther than this many pixels "
        "(at the working resolution)",
    )
    parser.add_argument(
        "--passes",
        type=int,
        default=1,
        help="refinement passes: a second pass re-cuts the member patches at the refined "
        "positions, for twice the time (measured with the shipped weights on rendered "
        "ETH3D-protocol scenes: accuracy at 1 cm +0.6 points with SIFT, +2.0 with XFeat)",
    )
    parser.add_argument(
        "--min-track-length", type=int, default=2, help="tracks with fewer keypoints are left alone"
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        help=f"keypoints per network call; unset: {CPU_TOKENS_PER_BATCH // 9} (small model) or "
        f"{CPU_TOKENS_PER_BATCH // 25} (large) on CPU, {DEFAULT_BATCH_SIZE_CUDA} on CUDA",
    )
    parser.add_argument(
        "--device",
        default="cpu",
        choices=("cpu", "cuda", "auto"),
        help="where the network runs (auto: cuda when available)",
    )
    parser.add_argument("--threads", type=int, help="torch CPU threads (at least 1); unset: torch's choice")
    parser.add_argument(
        "--precision",
        default="auto",
        choices=PRECISIONS,
        help="precision of the network's convolutions (attention always fp32). auto: bf16 on "
        "CPUs with AMX (about 4x faster convolutions, deltas change by ~0.01 px), else fp32; "
        "fp32 reproduces the official model exactly; fp16 is for CUDA",
    )
    parser.add_argument(
        "--report", type=Path, help="write the run's statistics to this JSON file (its folder must exist)"
    )
    parser.add_argument("--quiet", action="store_true", help="only warnings and the final summary")
    parser.add_argument(
        "--skip-missing",
        action="store_true",
        help="refine the other images when some are missing under --image-path (their keypoints "
        "stay unchanged)",
    )


def options_from_args(args: argparse.Namespace, **fields) -> RefineOptions:
    """RefineOptions from the shared options (``add_refinement_arguments``) plus command-specific ``fields``."""
    return RefineOptions(
        weights=args.weights,
        head=args.head,
        max_edge=args.max_edge,
        reference=args.reference,
        reference_mode=args.reference_mode,
        min_confidence=args.min_confidence,
        max_shift=args.max_shift,
        passes=args.passes,
        min_track_length=args.min_track_length,
        skip_missing=args.skip_missing,
        quiet=args.quiet,
        inference=InferenceOptions(
            batch_size=args.batch_size, device=args.device, threads=args.threads, precision=args.precision
        ),
        **fields,
    )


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
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="let --output, --report and --output-model replace what already exists there",
    )
    parser.add_argument(
        "--refine-again",
        action="store_true",
        help="refine a database that xrefine-sfm already refined (each run is recorded in its "
        "xrefine_runs table, which COLMAP ignores): its refined keypoints move once more",
    )
    parser.add_argument(
        "--matches",
        choices=MATCH_SOURCES,
        default="verified",
        help="which correspondences form tracks: " + "; ".join(f"{k}: {v}" for k, v in MATCH_SOURCES.items()),
    )
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="build the tracks and print their statistics; refine and write nothing",
    )
    parser.add_argument(
        "--no-backup",
        action="store_true",
        help="do not keep a backup (NAME.bak) of the database when refining in place",
    )
    add_refinement_arguments(parser)
    model = parser.add_argument_group("tracks from a reconstruction")
    model.add_argument(
        "--tracks-from",
        type=Path,
        help="COLMAP model made from this database (its 2D points are the database's keypoints): "
        "its 3D points are the tracks, instead of the database's matches",
    )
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
    options = options_from_args(
        args,
        matches=args.matches,
        tracks_from=args.tracks_from,
        dry_run=args.dry_run,
        backup=not args.no_backup,
        overwrite=args.overwrite,
        refine_again=args.refine_again,
    )
    options.check()
    check_model_options(
        args.tracks_from,
        args.output_model,
        args.retriangulate,
        args.bundle_adjust,
        args.refine_poses,
        args.overwrite,
    )
    check_report_path(args.report, args.overwrite, [p for p in (args.database, args.output) if p is not None])
    update = None
    if args.tracks_from is None:
        report = refine_database(args.database, args.image_path, args.output, options)
    else:
        report, update = refine_model(
            args.database,
            args.image_path,
            args.tracks_from,
            args.output_model,
            args.output,
            options,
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
