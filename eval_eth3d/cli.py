"""Score a reconstruction PLY against ETH3D laser scans (a .mlp project): accuracy, completeness, F1.

A drop-in for ETH3D's `ETH3DMultiViewEvaluation`: the same flags and defaults (tolerances default to the
pixsfm protocol's 0.01,0.02,0.05), the same four result lines on stdout, the same exit codes (0 ok,
1 failure, 2 reconstruction PLY unreadable); plus `--json` and `--quiet`, and dashed spellings of the
official underscore flags (`--voxel-size` for `--voxel_size`).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from .clouds import cloud_path, write_accuracy_clouds, write_completeness_clouds
from .errors import EvalError
from .evaluate import (
    DEFAULT_BEAM_DIVERGENCE_HALFANGLE_DEG,
    DEFAULT_BEAM_START_RADIUS_METERS,
    DEFAULT_TOLERANCES,
    DEFAULT_VOXEL_SIZE,
    EvaluationResult,
    evaluate,
)
from .inputs import load_reconstruction, load_scans
from .mlp import read_mlp
from .outputs import check_outputs, write_atomically

logger = logging.getLogger("eval_eth3d")


def parse_tolerances(text: str) -> list[float]:
    """'0.01,0.02,0.05' -> [0.01, 0.02, 0.05]."""
    try:
        return [float(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None


def add_official(parser: argparse.ArgumentParser, flag: str, help: str, **kwargs) -> None:
    """An official underscore flag that also accepts its dashed spelling; help lists the official one and
    names the alias (the parser keeps both in its own table of option strings, which is what parsing reads),
    and the default where there is one."""
    alias = flag.replace("_", "-")
    default = "; default: %(default)s" if kwargs.get("default") not in (None, "") else ""
    action = parser.add_argument(flag, alias, help=f"{help} (also {alias}{default})", **kwargs)
    action.option_strings = [flag]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The official program's flags (same names and defaults) plus --json and --quiet."""
    add_official(
        parser,
        "--reconstruction_ply_path",
        required=True,
        metavar="PLY",
        help="reconstruction point cloud (PLY, global frame) to score",
    )
    add_official(
        parser,
        "--ground_truth_mlp_path",
        required=True,
        metavar="MLP",
        help="MeshLab project listing the ground-truth scan PLYs and their transforms",
    )
    parser.add_argument(
        "--tolerances",
        type=parse_tolerances,
        default=",".join(map(str, DEFAULT_TOLERANCES)),
        metavar="LIST",
        help="comma-separated evaluation tolerances in metres (sorted "
        "ascending for output; default: %(default)s)",
    )
    add_official(
        parser,
        "--voxel_size",
        type=float,
        default=DEFAULT_VOXEL_SIZE,
        metavar="METRES",
        help="voxel size of the two grids that normalise point density",
    )
    add_official(
        parser,
        "--beam_start_radius_meters",
        type=float,
        default=DEFAULT_BEAM_START_RADIUS_METERS,
        metavar="METRES",
        help="laser beam radius at the scanner",
    )
    add_official(
        parser,
        "--beam_divergence_halfangle_deg",
        type=float,
        metavar="DEGREES",
        default=DEFAULT_BEAM_DIVERGENCE_HALFANGLE_DEG,
        help="laser beam divergence half-angle",
    )
    add_official(
        parser,
        "--completeness_cloud_output_path",
        default="",
        metavar="PATH",
        help="if set, write the ground truth coloured green (complete) / red (incomplete) "
        "to PATH.tolerance_<t>.ply for each tolerance",
    )
    add_official(
        parser,
        "--accuracy_cloud_output_path",
        default="",
        metavar="PATH",
        help="if set, write the reconstruction coloured green (accurate) / red (inaccurate) / "
        "blue (unobserved) to PATH.tolerance_<t>.ply for each tolerance",
    )
    parser.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="PATH",
        help="also write the result as JSON to this new file (never over an input)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or log messages")


def format_results(result: EvaluationResult) -> str:
    """The four result lines, numbers printed like C++ `std::cout << float` (%g, 6 significant digits)."""

    def row(title: str, values: tuple[float, ...]) -> str:
        return title + "".join(f" {float(np.float32(v)):g}" for v in values)

    return "\n".join(
        [
            row("Tolerances:", result.tolerances),
            row("Completenesses:", result.completenesses),
            row("Accuracies:", result.accuracies),
            row("F1-scores:", result.f1_scores),
        ]
    )


def run(args: argparse.Namespace) -> int:
    """Evaluate, print the four result lines, write the optional clouds and JSON.

    Bad input raises `EvalError`: `main` prints it as one `PROG: error: MESSAGE` line and exits with its code;
    `xrefine-sfm eval-eth3d` prints it the same way under its own name and exits 2."""
    if not logger.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("[%(asctime)s %(name)s] %(message)s", "%H:%M:%S"))
        logger.addHandler(handler)
        logger.propagate = False
    logger.setLevel(logging.WARNING if args.quiet else logging.INFO)
    check_outputs(
        [
            ("--json", args.json),
            *output_clouds("--accuracy_cloud_output_path", args.accuracy_cloud_output_path, args.tolerances),
            *output_clouds(
                "--completeness_cloud_output_path", args.completeness_cloud_output_path, args.tolerances
            ),
        ],
        [
            ("--reconstruction_ply_path", args.reconstruction_ply_path),
            ("--ground_truth_mlp_path", args.ground_truth_mlp_path),
            *scan_inputs(args.ground_truth_mlp_path),
        ],
        overwrite=args.overwrite,
        replaceable=("--accuracy_cloud_output_path", "--completeness_cloud_output_path"),
    )
    try:
        reconstruction = load_reconstruction(args.reconstruction_ply_path)
    except EvalError as err:
        raise EvalError(str(err), exit_code=2) from None
    if len(reconstruction) == 0:
        logger.warning(
            "%s: the reconstruction has no vertices: every completeness, accuracy and F1-score is 0",
            args.reconstruction_ply_path,
        )
    try:
        evaluate_and_write(args, reconstruction)
    except OSError as err:
        raise EvalError(f"{err.filename or 'output'}: {err.strerror}") from None
    return 0


def output_clouds(flag: str, prefix: str, tolerances: list[float]) -> list[tuple[str, Path]]:
    """The cloud files an official ``--*_cloud_output_path`` prefix stands for, one per tolerance."""
    return [(flag, cloud_path(prefix, t)) for t in tolerances] if prefix else []


def scan_inputs(mlp: str) -> list[tuple[str, Path]]:
    """The scans the project lists (none where it cannot be read: that error comes in its official turn)."""
    try:
        return [("--ground_truth_mlp_path", entry.path) for entry in read_mlp(mlp)]
    except EvalError:
        return []


def evaluate_and_write(args: argparse.Namespace, reconstruction: np.ndarray) -> None:
    """Everything after the reconstruction is read (whose failures exit 1, not 2, in the official program)."""
    started = time.perf_counter()
    scans = load_scans(args.ground_truth_mlp_path)
    logger.info(
        "reconstruction: %d points; ground truth: %d scans, %d points",
        len(reconstruction),
        len(scans),
        sum(len(scan.points) for scan in scans),
    )
    want_clouds = bool(args.completeness_cloud_output_path or args.accuracy_cloud_output_path)
    result = evaluate(
        reconstruction,
        scans,
        args.tolerances,
        args.voxel_size,
        args.beam_start_radius_meters,
        args.beam_divergence_halfangle_deg,
        return_labels=want_clouds,
        quiet=args.quiet,
    )
    logger.info("evaluated in %.1f s", time.perf_counter() - started)
    print(format_results(result), flush=True)
    if args.completeness_cloud_output_path:
        write_completeness_clouds(
            args.completeness_cloud_output_path, scans, result.completeness_labels, result.tolerances
        )
    if args.accuracy_cloud_output_path:
        write_accuracy_clouds(
            args.accuracy_cloud_output_path, reconstruction, result.accuracy_labels, result.tolerances
        )
    if args.json is not None:
        record = {
            "reconstruction_ply_path": str(args.reconstruction_ply_path),
            "ground_truth_mlp_path": str(args.ground_truth_mlp_path),
            "voxel_size": args.voxel_size,
            "beam_start_radius_meters": args.beam_start_radius_meters,
            "beam_divergence_halfangle_deg": args.beam_divergence_halfangle_deg,
            **result.to_dict(),
        }
        write_atomically(args.json, json.dumps(record, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    """`python -m eval_eth3d ...`."""
    parser = argparse.ArgumentParser(prog="python -m eval_eth3d", description=__doc__.strip().splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except EvalError as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return err.exit_code
