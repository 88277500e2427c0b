"""The `xrefine-sfm` command: parses arguments and hands them to each step's module.

Each subcommand lives in its own module, which exposes `add_arguments(parser)` and `run(args) -> int`;
this file only wires them together, so library use and CLI use share one code path.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from . import XRefineError, __version__, logger

# name -> (module, one-line help). Modules are imported lazily so `--help` stays fast.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": (".demo", "Render the default synthetic scene and compare raw vs refined triangulation"),
    "synth": (".synthetic.generate", "Render a synthetic ETH3D-format scene with exact ground truth"),
    "refine": (".refine_cli", "Refine a COLMAP database's keypoints along its feature tracks (n-view XRefine)"),
    "refine-hloc": (".refine_hloc", "Refine hloc features.h5 keypoints along its matches into a new features file"),
    "triangulate": (".triangulate", "Triangulate a database's matches with the known poses of a reference model"),
    "eth3d": (".eth3d.cli", "Run the ETH3D triangulation benchmark (raw vs refined keypoints)"),
    "eval-eth3d": ("eval_eth3d.cli", "Score a point cloud against ETH3D laser scans (accuracy/completeness)"),
    "train": (".training.cli", "Train XRefine weights from scratch on synthetic scenes and photo warps"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="xrefine-sfm",
        description="XRefine sub-pixel keypoint refinement for COLMAP/pycolmap structure-from-motion.",
    )
    parser.add_argument("--version", action="version", version=f"xrefine-sfm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        module = importlib.import_module(module_name, __package__)
        p = sub.add_parser(name, help=help_text, description=(module.__doc__ or help_text).strip().splitlines()[0],
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if getattr(args, "quiet", False):
        logger.setLevel("WARNING")
    if "GLOG_minloglevel" not in os.environ:  # COLMAP's per-image INFO lines drown our own progress and summary
        import pycolmap

        pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
    try:
        return int(args._module.run(args) or 0)
    except XRefineError as err:
        print(f"xrefine-sfm {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"xrefine-sfm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
