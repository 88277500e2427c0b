"""`xrefine-sfm synth`: render a synthetic ETH3D-layout scene (``synthetic.generate``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..synthetic import generate
from ..synthetic.generate import DEFAULT_SCAN_STEP_DEG
from ..synthetic.scenes import PRESETS

DESCRIPTION = generate.__doc__  # --help lists what is written, as the library does


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--output", type=Path, required=True, help="scene folder to write (ETH3D layout)")
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="indoor",
        help="indoor: a room with objects circled by the camera; outdoor: a building facade",
    )
    parser.add_argument("--images", type=int, default=12, help="number of images")
    parser.add_argument("--width", type=int, default=1200, help="image width in pixels (height is 2/3 of it)")
    parser.add_argument(
        "--seed", type=int, default=0, help="random seed; the same seed gives identical files"
    )
    parser.add_argument("--supersampling", type=int, default=3, help="rays per pixel side (box filter)")
    parser.add_argument(
        "--scan-step",
        type=float,
        default=None,
        help="laser scanner angular step in degrees; when not given: "
        + ", ".join(f"{v} {k}" for k, v in DEFAULT_SCAN_STEP_DEG.items()),
    )
    parser.add_argument("--overwrite", action="store_true", help="replace a scene already in --output")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or log messages")


def run(args: argparse.Namespace) -> int:
    generate.generate_scene(
        args.output,
        preset=args.preset,
        num_images=args.images,
        width=args.width,
        seed=args.seed,
        quiet=args.quiet,
        supersampling=args.supersampling,
        scan_step_deg=args.scan_step,
        overwrite=args.overwrite,
    )
    return 0
