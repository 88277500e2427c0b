"""XRefine keypoint refinement for COLMAP / pycolmap structure-from-motion pipelines."""

import logging
import os

# torch's OpenMP threads spin while they wait for work; on a 2-core machine that other work also uses, the
# spinning threads starve each other. Passive waiting costs ~15 % on an idle machine and is ~1.8x faster with
# two busy processes (pipelines/bench_refine.py section 4). Set before torch loads; a user's value wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import cv2  # noqa: F401  (must be imported before pycolmap in every process: the other order breaks cv2.imwrite)

__version__ = "0.1.0"

logger = logging.getLogger("xrefine_sfm")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%H:%M:%S"))
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False


class XRefineError(RuntimeError):
    """A user-facing error: one line that names the file and the problem; the CLI prints it and exits 2."""


def __getattr__(name: str):
    # `xrefine_sfm.refine_database(...)` without importing torch for every `xrefine-sfm --help`.
    if name == "refine_database":
        from .refinement.engine import refine_database

        return refine_database
    raise AttributeError(f"module 'xrefine_sfm' has no attribute {name!r}")
