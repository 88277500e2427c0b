"""`xrefine-sfm eval-eth3d`: the stand-alone ETH3D evaluator (``eval_eth3d.cli``) as a subcommand."""

from __future__ import annotations

import argparse

from eval_eth3d import cli as evaluator  # neither torch nor pycolmap (tests/test_cli.py)

DESCRIPTION = evaluator.__doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    evaluator.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return evaluator.run(args)
