"""Average the weights of networks fine-tuned from one start into new weights (``training.averaging``).

    xrefine-sfm average-weights V8.pt RUN/best.pt --output soup.pt
    xrefine-sfm average-weights A.pt B.pt C.pt --fractions 0.5 0.25 0.25 --output soup.pt

The result's sidecar names every parent with its sha256 and share. Average only networks that share a
start (fine-tunes of one network, e.g. with --init-weights): averages of unrelated networks do not work.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import logger
from ..training import averaging


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "weights",
        nargs="+",
        metavar="WEIGHTS",
        help="two or more weights of ours to average: shipped names or .pt files of one variant and head "
        "(official checkpoints are refused: their AGPL-3.0 licence would pass to the average)",
    )
    parser.add_argument("--output", type=Path, required=True, help="the averaged weights (.pt + .json)")
    parser.add_argument(
        "--fractions",
        type=float,
        nargs="+",
        default=None,
        metavar="F",
        help="share of each input, in their order, positive and summing to 1 (default: equal shares)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace --output if it exists")
    parser.add_argument("--quiet", action="store_true", help="no log message, only errors")


def run(args: argparse.Namespace) -> int:
    path = averaging.main(args.weights, args.output, args.fractions, overwrite=args.overwrite)
    logger.info("wrote %s (average of %d weights)", path, len(args.weights))
    return 0
