"""hloc-style known-pose triangulation from hloc's files, optionally with XRefine keypoint refinement first.

    python pipelines/hloc_triangulation.py --sfm-dir out/ --reference-model sparse/ --image-dir images/ \
        --pairs pairs.txt --features features.h5 --matches matches.h5 [--refine --weights W.pth]

``main`` has the call shape of hloc's ``triangulation.main`` plus ``refine``/``weights``. The steps, as hloc
runs them with pycolmap 4.2.1: a database from the model (its ids), keypoints +0.5, the pairs file's
matches (optionally score-filtered), geometric verification (known poses with 4 px x the keypoints'
``uncertainty``, or RANSAC, or none), ``pycolmap.triangulate_points``. With ``refine`` the features are first
refined along all tentative matches into ``sfm_dir/refined_features.h5`` (PixSfM's keypoint adjustment
order), which is then what gets triangulated.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pycolmap

from xrefine_sfm import XRefineError, logger
from xrefine_sfm import triangulate as tri
from xrefine_sfm.hloc_io import import_into_database, keypoint_noise, open_h5, read_hloc
from xrefine_sfm.refine_hloc import refine_hloc_features


def verification_noise(features: Path, names: list[str]) -> float:
    """The largest ``uncertainty`` of the images' keypoints (hloc uses each image's; one threshold here)."""
    with open_h5(features, "features") as feats:
        return max((keypoint_noise(feats, name) for name in names), default=1.0)


def main(sfm_dir: Path, reference_model: Path, image_dir: Path, pairs: Path, features: Path, matches: Path,
         skip_geometric_verification: bool = False, estimate_two_view_geometries: bool = False,
         min_match_score: float | None = None, verbose: bool = False, refine: bool = False,
         weights: str | Path | None = None, **refine_options) -> pycolmap.Reconstruction:
    """Triangulate ``features``/``matches`` with the poses of ``reference_model`` into ``sfm_dir``.

    Writes ``sfm_dir/database.db``, the model (.bin) and, with ``refine``, ``refined_features.h5``;
    ``refine_options`` go to ``refine_hloc_features`` (e.g. ``max_edge=``, ``model=``).
    """
    sfm_dir, image_dir = Path(sfm_dir), Path(image_dir)
    if not image_dir.is_dir():
        raise XRefineError(f"{image_dir}: image folder not found")
    model = tri.load_model(reference_model)
    sfm_dir.mkdir(parents=True, exist_ok=True)
    if refine:
        refined = sfm_dir / "refined_features.h5"
        refine_hloc_features(features, matches, pairs, image_dir, refined, min_match_score, weights=weights,
                             quiet=not verbose, **refine_options)
        features = refined
    database = sfm_dir / "database.db"
    tri.create_database_from_model(model, database)
    id_by_name = {im.name: im.image_id for im in model.images.values()}
    data = read_hloc(features, matches, pairs, sorted(id_by_name), min_match_score)
    num_pairs = import_into_database(database, id_by_name, data)
    logger.info("imported keypoints of %d images and matches of %d pairs", len(data.keypoints), num_pairs)
    if skip_geometric_verification:
        tri.verify_none(database)
    elif estimate_two_view_geometries:
        tri.verify_ransac(database, sfm_dir)
    else:
        noise = verification_noise(features, sorted(id_by_name))
        tri.verify_known_pose(database, model, tri.KNOWN_POSE_MAX_ERROR * noise)
    num_verified = tri.count_verified_pairs(database)
    if num_verified == 0:
        logger.warning("no image pair passed verification: the reconstruction will have no points")
    reconstruction = tri.triangulate_model(model, database, image_dir, sfm_dir)
    logger.info("reconstruction (%d verified pairs):\n%s", num_verified, reconstruction.summary())
    return reconstruction


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--sfm-dir", type=Path, required=True, help="output folder (database.db, model .bin)")
    parser.add_argument("--reference-model", type=Path, required=True, help="COLMAP model with the known poses")
    parser.add_argument("--image-dir", type=Path, required=True, help="image folder (names as in the model)")
    parser.add_argument("--pairs", type=Path, required=True, help="pairs file, 'name0 name1' per line")
    parser.add_argument("--features", type=Path, required=True, help="hloc features.h5")
    parser.add_argument("--matches", type=Path, required=True, help="hloc matches.h5")
    parser.add_argument("--skip-geometric-verification", action="store_true",
                        help="triangulate the raw matches (no verification)")
    parser.add_argument("--estimate-two-view-geometries", action="store_true",
                        help="verify with RANSAC instead of the known poses")
    parser.add_argument("--min-match-score", type=float, help="ignore matches scored below this")
    parser.add_argument("--verbose", action="store_true", help="show refinement progress")
    parser.add_argument("--refine", action="store_true", help="refine the keypoints with XRefine first")
    parser.add_argument("--weights", help="XRefine weights for --refine (official .pth or our .pt)")
    return parser.parse_args(argv)


if __name__ == "__main__":
    args = parse_args()
    try:
        main(args.sfm_dir, args.reference_model, args.image_dir, args.pairs, args.features, args.matches,
             args.skip_geometric_verification, args.estimate_two_view_geometries, args.min_match_score,
             args.verbose, args.refine, args.weights)
    except XRefineError as err:
        print(f"hloc_triangulation: error: {err}", file=sys.stderr)
        sys.exit(2)
