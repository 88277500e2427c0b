"""The `xrefine-sfm` command: parses arguments and hands them to each step's module.

Each subcommand lives in its own thin module in this package, which exposes `add_arguments(parser)` and
`run(args) -> int` and calls its step's library; this file only wires them together, so library use and CLI
use share one code path. Only the chosen
subcommand's module is imported: torch, pycolmap and open3d load in seconds, and `--help` / `--version`
must not wait for them.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from .. import XRefineError, __version__, logger

# name -> (module, one-line help): one thin module per subcommand in this package.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        f"{__name__}.demo",
        "Render the default synthetic scene and compare raw vs refined triangulation",
    ),
    "synth": (f"{__name__}.synth", "Render a synthetic ETH3D-format scene with exact ground truth"),
    "refine": (
        f"{__name__}.refine",
        "Refine a COLMAP database's keypoints along its feature tracks (n-view XRefine)",
    ),
    "restore-keypoints": (
        f"{__name__}.restore_keypoints",
        "Write back the keypoints kept by refine --write rows (its backup, or refined rows it could not write)",
    ),
    "refine-hloc": (
        f"{__name__}.refine_hloc",
        "Refine hloc features.h5 keypoints along its matches into a new features file",
    ),
    "triangulate": (
        f"{__name__}.triangulate",
        "Triangulate a database's matches with the known poses of a reference model",
    ),
    "triangulate-hloc": (
        f"{__name__}.triangulate_hloc",
        "Triangulate hloc features.h5/matches.h5 with known poses, as "
        "hloc.triangulation does (works on pycolmap 4.2)",
    ),
    "eth3d": (f"{__name__}.eth3d", "Run the ETH3D triangulation benchmark (raw vs refined keypoints)"),
    "eval-eth3d": (
        f"{__name__}.eval_eth3d",
        "Score a point cloud against ETH3D laser scans (accuracy/completeness)",
    ),
    "train": (f"{__name__}.train", "Train XRefine weights from scratch on synthetic scenes and photo warps"),
    "train-samples": (
        f"{__name__}.train_samples",
        "Training samples from real photos: reconstruct each photo set, label its tracks (trainer cache)",
    ),
    "average-weights": (
        f"{__name__}.average_weights",
        "Average the weights of networks fine-tuned from one start (a model soup)",
    ),
}


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Appends "(default: X)" where it tells something: not for required flags, switches, unset options
    (None) or help texts that already state their default; keeps the module docstrings' line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            action.required
            or default is None
            or default is False
            or default == argparse.SUPPRESS
            or "default" in text
            or not action.option_strings
        ):
            return text
        return f"{text} (default: %(default)s)"


def chosen_command(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (the first word that is not an option), if it is a known one."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in SUBCOMMANDS else None
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The full parser for ``command`` (its module imported), the others listed by name and help only."""
    parser = argparse.ArgumentParser(
        prog="xrefine-sfm",
        description="XRefine sub-pixel keypoint refinement for COLMAP/pycolmap structure-from-motion.",
    )
    parser.add_argument("--version", action="version", version=f"xrefine-sfm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        if name != command:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        module = importlib.import_module(module_name)
        # A thin command module shows its library's docstring (DESCRIPTION): it tells what the steps do.
        description = (getattr(module, "DESCRIPTION", None) or module.__doc__ or help_text).strip()
        p = sub.add_parser(name, help=help_text, description=description, formatter_class=HelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = chosen_command(argv)
    try:
        parser = build_parser(command)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 0
        if getattr(args, "quiet", False):
            logger.setLevel("WARNING")
        if "GLOG_minloglevel" not in os.environ:  # COLMAP's per-image INFO lines drown our own progress
            import pycolmap

            pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
        return int(args._module.run(args) or 0)
    except XRefineError as err:
        return _fail(command, err)
    except KeyboardInterrupt:
        print(f"{_prog(command)}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        from eval_eth3d.errors import EvalError  # the evaluator's own user-facing error (it stands alone)

        if isinstance(err, EvalError):
            return _fail(command, err)
        raise


def _prog(command: str | None) -> str:
    return f"xrefine-sfm {command}" if command else "xrefine-sfm"


def _fail(command: str | None, err: Exception) -> int:
    """One line, ``xrefine-sfm SUBCOMMAND: error: MESSAGE``, and exit code 2 in every subcommand."""
    print(f"{_prog(command)}: error: {err}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
