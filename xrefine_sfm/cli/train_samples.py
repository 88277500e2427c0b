"""Thin CLI over ``xrefine_sfm.training.photo_sets``: training samples from folders of real photos."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..network.model import HEADS
from ..training import photo_sets
from ..training.keypoints import NOISE_SIGMA
from ..training.pairs import DETECTION_RADIUS, MemberRule, SampleCounts
from ..training.reconstruct import CAMERA_MODELS, SfmOptions
from ..training.tracks import TrackRule

DESCRIPTION = photo_sets.__doc__  # --help tells the steps and the layout, as the library does
SFM = SfmOptions()
RULE = TrackRule()
COUNTS = SampleCounts()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--photos",
        type=Path,
        required=True,
        help="folder of photo sets, one <set>/images folder each (or one set's folder holding images/)",
    )
    parser.add_argument(
        "--output",
        type=Path,
        required=True,
        help="the cache to write (reconstructions, shards, report); what exists there is reused",
    )
    parser.add_argument(
        "--sets",
        nargs="+",
        metavar="SET",
        help="only these sets, in this order (default: all, smallest first)",
    )
    parser.add_argument(
        "--val-sets",
        nargs="+",
        default=[],
        metavar="SET",
        help="sets whose samples go to the cache's validation split (held out for choosing a snapshot)",
    )
    parser.add_argument(
        "--focal",
        nargs="+",
        default=[],
        metavar="[SET=]PX",
        help="prior focal length in px at the photos' size, for every set or for SET (default: the photos' "
        "EXIF, else COLMAP's 1.2 x the long edge); bundle adjustment refines it",
    )
    parser.add_argument(
        "--camera-model",
        nargs="+",
        default=[],
        metavar="[SET=]MODEL",
        help=f"COLMAP camera model for every set or for SET, one of {', '.join(CAMERA_MODELS)} (default: "
        f"{SFM.camera_model}; wide lenses need OPENCV, or their distortion ends up in the labels)",
    )
    parser.add_argument(
        "--fixed-focal",
        nargs="+",
        default=[],
        metavar="SET",
        help="sets whose --focal bundle adjustment holds fixed: top-down surveys of flat ground cannot tell "
        "the focal length from the flying height",
    )
    parser.add_argument(
        "--max-features",
        type=int,
        default=SFM.max_features,
        help="SIFT keypoints per photo (bounds matching time)",
    )
    parser.add_argument(
        "--max-matches", type=int, default=SFM.max_matches, help="descriptor matches per image pair"
    )
    parser.add_argument(
        "--min-track-length",
        type=int,
        default=RULE.min_track_length,
        help="tracks seen in fewer images label no samples",
    )
    parser.add_argument(
        "--max-reprojection",
        type=float,
        default=RULE.max_reprojection_px,
        metavar="PX",
        help="tracks with an observation reprojected farther than this from its detection label no samples",
    )
    parser.add_argument(
        "--min-triangulation-angle",
        type=float,
        default=RULE.min_triangulation_deg,
        metavar="DEG",
        help="tracks whose widest pair of viewing rays is narrower than this label no samples (poor depth)",
    )
    parser.add_argument(
        "--samples-per-pair",
        type=int,
        nargs=2,
        metavar=("NOISY", "DETECTED"),
        default=[COUNTS.sift, COUNTS.detected],
        help="samples per ordered image pair, at most one per shared track each: the label plus Gaussian "
        "noise (--member-noise), and the member's own detection (within --detection-radius of the label)",
    )
    parser.add_argument(
        "--member-noise",
        type=float,
        default=NOISE_SIGMA,
        metavar="PX",
        help="standard deviation per axis of the noisy members, as in the synthetic caches",
    )
    parser.add_argument(
        "--detection-radius",
        type=float,
        default=DETECTION_RADIUS,
        metavar="PX",
        help="detected members farther than this from their label are left out",
    )
    parser.add_argument("--head", choices=HEADS, default="second", help="the head whose samples to make")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sample draws and of COLMAP")
    parser.add_argument("--threads", type=int, default=1, help="COLMAP threads (the machine is shared)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    photo_sets.main(
        args.photos,
        args.output,
        sets=args.sets,
        val_sets=args.val_sets,
        focal=args.focal,
        camera_model=args.camera_model,
        fixed_focal=args.fixed_focal,
        sfm=SfmOptions(max_features=args.max_features, max_matches=args.max_matches, seed=args.seed),
        rule=TrackRule(args.min_track_length, args.max_reprojection, args.min_triangulation_angle),
        counts=SampleCounts(0, *args.samples_per_pair),
        members=MemberRule("matched", args.detection_radius, args.member_noise),
        head=args.head,
        seed=args.seed,
        threads=args.threads,
        quiet=args.quiet,
    )
    return 0
