"""Write back the keypoints that `refine --write rows` kept in a keypoints file, in one SQLite transaction.

    xrefine-sfm restore-keypoints --database db.db --from db.db.keypoints.bak
(the keypoints before that run, byte for byte, and its record removed: the database as before the run)
    xrefine-sfm restore-keypoints --database db.db --from db.db.refined-keypoints
(the refined keypoints of a run that found the database open elsewhere: written as that run would have,
with a new NAME.keypoints.bak)

Refused, the database unchanged, while another process has it open, when it is damaged (quick_check) or
when the file's images or keypoint counts are not the database's.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import logger
from ..colmap.atomic import BACKUP, restore_keypoints


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--database", type=Path, required=True, help="the COLMAP database to write")
    parser.add_argument(
        "--from",
        dest="source",
        type=Path,
        required=True,
        help="a keypoints file that refine wrote next to the database: NAME.keypoints.bak (NAME.keypoints.bak.1 "
        "...) or NAME.refined-keypoints",
    )
    parser.add_argument(
        "--no-backup",
        dest="backup",
        action="store_false",
        help="writing refined keypoints: keep no NAME.keypoints.bak of the rows they replace (by default one "
        "is kept)",
    )
    parser.add_argument("--quiet", action="store_true", help="no log message, only errors")


def run(args: argparse.Namespace) -> int:
    kind, images, backup = restore_keypoints(args.database, args.source, args.backup)
    if kind == BACKUP:
        logger.info("restored the keypoints of %d images of %s from %s", images, args.database, args.source)
    else:
        kept = f" (the rows replaced kept in {backup})" if backup else ""
        logger.info("wrote the refined keypoints of %d images into %s%s", images, args.database, kept)
    return 0
