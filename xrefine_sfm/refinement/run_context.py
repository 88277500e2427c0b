"""What the steps of one refinement run share (``RunContext``), built once the tracks are known."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..colmap.database import DatabaseContents, ImageInfo
from ..network.model import XRefineNet
from .refine_options import RefineOptions
from .report import RefinementReport
from .tracks import Tracks


@dataclass(frozen=True)
class RunContext:
    """The inputs every step of a run reads, and the report they count into.

    One object instead of the same eight arguments handed from step to step, so that a new kind of pass
    takes the whole run as one argument. Frozen: a step that needs a variant (a later pass's refined
    keypoints, the swapped run's two-node tracks, ungated options) makes one with ``dataclasses.replace``;
    ``report`` is the one object the steps write into, shared by every variant.
    """

    tracks: Tracks
    contents: DatabaseContents  # the keypoints ``tracks`` index: the database's, or an earlier pass's
    images: dict[int, ImageInfo]  # by image id
    image_path: Path  # the folder of the image files
    scales: np.ndarray  # [N, 2] working / full resolution of each node's image
    model: XRefineNet
    options: RefineOptions
    report: RefinementReport
