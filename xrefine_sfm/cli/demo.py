"""`xrefine-sfm demo`: the whole pipeline on the default synthetic scene (``xrefine_sfm.demo``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import demo

DESCRIPTION = demo.__doc__  # --help tells what the demo runs, as the library does


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="where the rendered demo scene is kept (default: $XDG_CACHE_HOME/xrefine-sfm "
        "or ~/.cache/xrefine-sfm)",
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/demo"), help="results folder")
    parser.add_argument(
        "--weights", default=None, help="XRefine weights (default: the shipped second-only model)"
    )
    parser.add_argument("--overwrite", action="store_true", help="recompute every step (the scene is kept)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    demo.main(args.cache_dir, args.output, args.weights, args.overwrite, args.quiet)
    return 0
