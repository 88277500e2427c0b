"""The options of a refinement run, in a module without torch so that ``refine --help`` stays light.

``RefineOptions`` is the single declaration of every refinement option: the library's keyword arguments,
the CLI flags and their help (``options.add_arguments``), the checks and the report's record.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .. import XRefineError
from ..colmap.atomic import WRITE_MODES
from ..colmap.database import MATCH_SOURCES
from ..network import HEADS
from ..network.inference_options import InferenceOptions
from .cluster_options import ClusterOptions
from .options import at_least, between, float_or_none, nested, option, positive
from .options import check as check_options
from .tracks import MODEL_STRATEGIES, REFERENCE_STRATEGIES

DEFAULT_MAX_EDGE = 1600
DEFAULT_WEIGHTS = "xrefine_small_second"  # shipped in xrefine_sfm/weights/ (see its MODEL_CARD.md)
# How a track's reference and the network's offsets become keypoints (see place_members).
REFERENCE_MODES = {
    "resample": "the reference patch is cut by bilinear sampling centred exactly on the sub-pixel reference, "
    "so members are aligned to the reference itself; the reference stays where it is",
    "offset": "members are aligned to the centre of the reference's pixel, then moved by the reference's "
    "offset from that centre; the reference stays where it is",
    "snap": "the reference is moved to the centre of its pixel, which is what the network aligns members to; "
    "the track stays consistent, the reference moves by up to 0.5 px per axis",
    "official": "as the published model: members aligned to the centre of the reference's pixel, the reference "
    "left at its sub-pixel position (inconsistent by up to 0.5 px per axis)",
}
# Only ``resample`` runs the swapped check (--symmetric, --min-similarity): see RefineOptions.swapped_run.
DEFAULT_REFERENCE_MODE = "resample"
# The default gates (gates.py; chosen and measured in docs/refinement.md).
DEFAULT_MIN_SIMILARITY = 0.5
DEFAULT_MAX_SCALE_CHANGE = round(2**0.5, 3)
DEFAULT_MAX_ROTATION_CHANGE = 0.0  # off: measured in docs/refinement.md
# The network's move as it is, without those checks (what refine did before them): half the time.
UNCHECKED = {"symmetric": False, "min_similarity": -1.0, "max_scale_change": 0.0, "max_rotation_change": 0.0}


def _scale_change_problem(value: float) -> str | None:
    return None if value == 0 or value >= 1 else "use 0 (off) or a factor of at least 1"


def _max_edge_problem(value: int) -> str | None:
    return None if value == 0 or value >= 16 else "use 0 (full resolution) or at least 16 pixels"


@dataclass
class RefineOptions:
    """Everything that changes what or how ``refine_database`` refines: the library's keyword arguments and
    the CLI's flags (``options.add_arguments``); ``cli`` marks the flags only ``refine`` has."""

    weights: str | Path | None = option(
        None,
        help="shipped weights name (default: xrefine_small_second), or the path of an official "
        "*_adjust_only_second_keypoint.pth checkpoint or of weights in our .pt format",
    )
    head: str | None = option(
        None,
        choices=HEADS,
        check_choices=False,  # load_weights checks it against the weights file
        help="override the head the weights imply (second = refine towards a fixed reference)",
    )
    max_edge: int = option(
        DEFAULT_MAX_EDGE,
        check=_max_edge_problem,
        help="refine at a working resolution with this long edge (px); 0 = full resolution",
    )
    reference: str = option(
        "degree", choices=REFERENCE_STRATEGIES, help="how each track's fixed reference keypoint is chosen"
    )
    reference_mode: str = option(
        DEFAULT_REFERENCE_MODE,
        choices=REFERENCE_MODES,
        help="how members are aligned with the reference (only resample runs the swapped check of "
        "--symmetric and --min-similarity)",
    )
    min_confidence: float = option(
        0.0,
        check=between(0, 1),
        help="keep a member where it was when the network's confidence (how peaked its score "
        "map is: 0 flat .. 1 as sharp as it can be) is below this",
    )
    max_shift: float | None = option(
        None,
        type=float_or_none,
        check=positive,
        help="keep a member where it was when it would move farther than this many pixels "
        "(at the working resolution); none: no cap",
    )
    passes: int = option(
        1,
        check=between(1, 5, "use 1 to 5"),
        help="refinement passes: a second pass re-cuts the member patches at the refined "
        "positions, for twice the time (measured with the shipped weights on rendered "
        "ETH3D-protocol scenes: accuracy at 1 cm +0.4 points with SIFT, +3.0 with XFeat; on real "
        "stereo it made the harmful tail worse; see docs/refinement.md)",
    )
    fusion: int = option(
        1,
        check=between(1, 4, "use 1 to 4"),
        help="anchors per track: 1 refines every member towards the one reference (--reference); K > 1 "
        "aligns every keypoint of a track to each of its K best-connected keypoints by the network and "
        "places all of them, references included, by a robust (Huber) least-squares solve per track, so "
        "one poor reference no longer spoils its track; the swapped check (--min-similarity) then judges "
        "the solved track from its reference, and with --symmetric its offsets are solved with the "
        "track: K + 1 network runs per keypoint against the default's 2. Needs --reference-mode "
        "resample; measured in docs/refinement.md",
    )
    symmetric: bool = option(
        True,
        flag="--no-symmetric",
        help="place each member where the network's first run put it, instead of halfway between its two "
        "directions (by default the network runs a second time with the roles swapped: the refined member's "
        "patch as the reference, the reference's as the member, and the member is moved back by half of "
        "that run's offset; on real stereo this lowered the median error from 0.34 to 0.28 px; "
        "docs/refinement.md). The swapped run still measures --min-similarity; "
        "--no-symmetric --min-similarity 0 skips it, for half the time",
    )
    min_similarity: float = option(
        DEFAULT_MIN_SIMILARITY,
        check=between(-1, 1),
        help="keep a member where it was when its patch at the refined position correlates with the "
        "reference's patch (zero-mean normalised cross-correlation, -1 .. 1, flat patches 0) below this: "
        "occlusion boundaries, textureless patches, views too different to align; -1 turns it off "
        "(measured on real photos: docs/refinement.md)",
    )
    max_scale_change: float = option(
        DEFAULT_MAX_SCALE_CHANGE,
        check=_scale_change_problem,
        help="refine a member whose detection scale differs from its reference's by more than this factor on "
        "a patch resampled to the reference's scale (keypoints with a scale: COLMAP SIFT's 4 or 6 columns; "
        "others are not rescaled); 0 turns it off. On plain patches such members were made worse on real "
        "photos (docs/refinement.md)",
    )
    max_rotation_change: float = option(
        DEFAULT_MAX_ROTATION_CHANGE,
        check=between(0, 180),
        help="refine a member whose detection orientation differs from its reference's by more than this "
        "many degrees on a patch turned by that difference, so that it appears as upright as the reference "
        "(keypoints with an orientation: COLMAP SIFT's 4 or 6 columns; others are not turned); 0 (the "
        "default) turns it off. The network only saw upright pairs (docs/refinement.md)",
    )
    min_track_length: int = option(
        2,
        check=at_least(2, "a track needs at least 2 keypoints"),
        help="tracks with fewer keypoints are left alone",
    )
    inference: InferenceOptions = nested(InferenceOptions)
    cluster: ClusterOptions = nested(ClusterOptions)
    quiet: bool = option(False, help="only warnings and the final summary")
    skip_missing: bool = option(
        False,
        help="refine the other images when some are missing under --image-path (their keypoints "
        "stay unchanged)",
    )
    # Only `refine` (refine-hloc sets these itself).
    overwrite: bool = option(
        False,
        cli="refine",
        help="let --output, --report and --output-model replace what already exists there",
    )
    refine_again: bool = option(
        False,
        cli="refine",
        help="refine a database that xrefine-sfm already refined (each run is recorded in its "
        "xrefine_runs table, which COLMAP ignores): its refined keypoints move once more",
    )
    matches: str = option(
        "verified", cli="refine", choices=MATCH_SOURCES, help="which correspondences form tracks"
    )
    dry_run: bool = option(
        False,
        cli="refine",
        help="build the tracks and print their statistics (with a cluster option also the shards a cluster "
        "run would refine, without starting one); refine and write nothing",
    )
    backup: bool = option(
        True,
        cli="refine",
        flag="--no-backup",
        help="do not keep a backup (NAME.bak, or NAME.keypoints.bak with --write rows) of the database when "
        "refining in place",
    )
    write: str = option(
        "auto",
        cli="refine",
        choices=WRITE_MODES,
        help="how a run in place writes the refined keypoints (a dry run with rows reads the database "
        "itself instead of a copy)",
    )
    tracks_from: str | Path | None = option(
        None,
        cli="tracks",
        type=Path,
        help="COLMAP model made from this database (its 2D points are the database's keypoints): "
        "its 3D points are the tracks, instead of the database's matches",
    )

    def check(self) -> None:
        """Each option's own check (``options.check``), then the rule between two of them."""
        check_options(self)
        self.cluster.check()
        if self.reference in MODEL_STRATEGIES and self.tracks_from is None:
            raise XRefineError(f"--reference {self.reference}: needs a reconstruction (--tracks-from)")
        if self.fusion > 1 and self.reference_mode != "resample":
            raise XRefineError(
                f"--fusion {self.fusion}: needs --reference-mode resample (the network's offsets must be "
                "measured from each anchor itself)"
            )

    @property
    def swapped_run(self) -> bool:
        """Whether the network runs a second time with the roles swapped (``passes.swapped_pass``): for the
        symmetric estimate or the similarity gate (with ``fusion`` > 1 on the solved track, from its
        reference: ``fusion.swap_in_reference_frame``). Only in the ``resample`` mode, where the reference
        patch is cut at the reference itself; the other modes keep the published model's placement as it is."""
        return self.reference_mode == "resample" and (self.symmetric or self.min_similarity > -1)
