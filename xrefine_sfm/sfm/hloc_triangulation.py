"""Triangulate hloc's features.h5 / matches.h5 with the known poses of a reference model, as hloc does.

    xrefine-sfm triangulate-hloc --sfm-dir out/ --reference-model sparse/ --image-dir images/ \\
        --pairs pairs.txt --features features.h5 --matches matches.h5 [--refine --weights W]

``hloc.triangulation.main`` gives 0 points on pycolmap 4.2.1 with its default known-pose verification and
with ``skip_geometric_verification``: both write two-view geometries without a configuration (UNDEFINED),
which COLMAP 4.2 skips when triangulating; with ``estimate_two_view_geometries=True`` pycolmap's own
verification writes configured geometries and it works. ``main`` takes the same arguments (and hloc's
spellings on the command line) and runs the same steps with CALIBRATED geometries: a database from the model
(its ids), keypoints +0.5, the matches of the pairs between its images (pairs naming others are skipped with
a warning), geometric verification (known poses with 4 px x the keypoints' ``uncertainty``, or RANSAC, or
none), ``pycolmap.triangulate_points``. With ``refine`` the features are first refined as ``refine-hloc``
refines them with the same files (all pairs of the pairs file), but with the moves not capped (``--max-shift
none``: the poses are known, no registration is at stake), into ``sfm_dir/refined_features.h5``, which is
then what gets triangulated. Everything is built in a staging
folder inside ``sfm_dir`` and moved into place at the end: a failed run leaves ``sfm_dir`` as it was.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pycolmap

from eval_eth3d.outputs import check_outputs

from .. import XRefineError, logger
from ..colmap.database import create_database_from_reconstruction
from ..colmap.hloc_files import (
    import_into_database,
    keypoint_noise,
    open_h5,
    pairs_within,
    read_hloc,
    read_pairs,
)
from ..network.images import check_image_folder
from ..refinement.hloc import refine_hloc_features
from . import triangulation as tri

DATABASE = "database.db"
REFINED_FEATURES = "refined_features.h5"
MODEL_FILES = tri.MODEL_FILES


def verification_noise(features: Path, names: list[str]) -> float:
    """The largest ``uncertainty`` of the images' keypoints (hloc uses each image's; one threshold here)."""
    with open_h5(features, "features") as feats:
        return max((keypoint_noise(feats, name) for name in names), default=1.0)


def check_sfm_dir(
    sfm_dir: Path, inputs: list[tuple[str, Path]], model: Path, refine: bool, overwrite: bool
) -> None:
    """Refuse, before any work, an --sfm-dir that is a file, holds a previous model (unless ``overwrite``),
    or where an output would replace one of the ``inputs`` or lie in the reference ``model``."""
    if sfm_dir.exists() and not sfm_dir.is_dir():
        raise XRefineError(f"{sfm_dir}: --sfm-dir exists and is not a folder")
    outputs = [sfm_dir / name for name in (DATABASE, *MODEL_FILES, *((REFINED_FEATURES,) if refine else ()))]
    check_outputs(  # (overwrite: an earlier model is refused below, by name)
        [("--sfm-dir", out) for out in outputs],
        inputs,
        sealed=[("--reference-model", model)],
        overwrite=True,
        created=("--sfm-dir",),
        error=XRefineError,
    )
    existing = [out.name for out in outputs if out.exists()]
    if existing and not overwrite:
        raise XRefineError(
            f"{sfm_dir}: holds a previous model ({', '.join(existing)}); pass --overwrite to "
            "replace it, or choose another --sfm-dir"
        )


def main(
    sfm_dir: Path,
    reference_model: Path,
    image_dir: Path,
    pairs: Path,
    features: Path,
    matches: Path,
    skip_geometric_verification: bool = False,
    estimate_two_view_geometries: bool = False,
    min_match_score: float | None = None,
    verbose: bool = False,
    refine: bool = False,
    weights: str | Path | None = None,
    overwrite: bool = False,
    strict_pairs: bool = False,
    **refine_options,
) -> pycolmap.Reconstruction:
    """Triangulate ``features``/``matches`` with the poses of ``reference_model`` into ``sfm_dir``.

    Writes ``sfm_dir/database.db``, the model (.bin) and, with ``refine``, ``refined_features.h5``;
    ``verbose`` shows the refinement's progress bars; pairs naming an image the model lacks are skipped
    with a warning, or with ``strict_pairs`` refused; ``refine_options`` go to ``refine_hloc_features``
    (e.g. ``max_edge=``, ``model=``).
    """
    sfm_dir, image_dir, pairs = Path(sfm_dir), Path(image_dir), Path(pairs)
    features, matches = Path(features), Path(matches)
    inputs = [
        ("--features", features),
        ("--matches", matches),
        ("--pairs", pairs),
        ("--image-dir", image_dir),
    ]
    check_sfm_dir(sfm_dir, [*inputs, ("--weights", weights)], Path(reference_model), refine, overwrite)
    check_image_folder(image_dir)
    model = tri.read_reconstruction(reference_model)
    id_by_name = {im.name: im.image_id for im in model.images.values()}
    pairs_within(pairs, read_pairs(pairs), sorted(id_by_name), strict_pairs)
    for path, what in ((features, "features"), (matches, "matches")):
        open_h5(path, what).close()
    try:
        sfm_dir.mkdir(parents=True, exist_ok=True)
        work_dir = tempfile.TemporaryDirectory(dir=sfm_dir, prefix=".triangulate-hloc.")
    except OSError as err:
        raise XRefineError(f"{sfm_dir}: cannot write there ({err.strerror or err})") from None
    steps = 3 if refine else 2
    with work_dir as tmp:
        staging = Path(tmp)
        if refine:
            logger.info(
                "1/%d: refining the keypoints of %s along the matches of %s into %s",
                steps,
                features,
                pairs,
                sfm_dir / REFINED_FEATURES,
            )
            refined = staging / REFINED_FEATURES
            # Known poses: no registration is at stake, so the moves are not capped as refine-hloc's
            # default caps them for SfM from scratch (bench_hloc_sfm: held-out median 0.523 px uncapped,
            # 0.611 capped, raw 0.606).
            refine_options.setdefault("max_shift", None)
            refine_hloc_features(
                features,
                matches,
                pairs,
                image_dir,
                refined,
                min_match_score,
                skip_geometric_verification=skip_geometric_verification,
                weights=weights,
                quiet=not verbose,
                **refine_options,
            )
            features = refined
        database = staging / DATABASE
        create_database_from_reconstruction(model, database)
        data = read_hloc(features, matches, pairs, sorted(id_by_name), min_match_score)
        num_pairs = import_into_database(database, id_by_name, data)
        logger.info(
            "%d/%d: imported the keypoints of %d images and the matches of %d pairs; verifying them (%s)",
            steps - 1,
            steps,
            len(data.keypoints),
            num_pairs,
            verification_name(skip_geometric_verification, estimate_two_view_geometries),
        )
        verify(
            database,
            model,
            staging,
            features,
            sorted(id_by_name),
            skip_geometric_verification,
            estimate_two_view_geometries,
        )
        num_verified = tri.count_verified_pairs(database)
        if num_verified == 0:
            logger.warning("no image pair passed verification: the reconstruction will have no points")
        logger.info(
            "%d/%d: triangulating %d verified pairs with the poses of %d images",
            steps,
            steps,
            num_verified,
            model.num_reg_images(),
        )
        reconstruction = tri.triangulate_model(model, database, image_dir, staging)
        for name in (DATABASE, *MODEL_FILES, *((REFINED_FEATURES,) if refine else ())):
            if (staging / name).exists():
                os.replace(staging / name, sfm_dir / name)
    return reconstruction


def verification_name(skip: bool, ransac: bool) -> str:
    return "none" if skip else "RANSAC" if ransac else "known poses"


def verify(
    database: Path,
    model: pycolmap.Reconstruction,
    work_dir: Path,
    features: Path,
    names: list[str],
    skip: bool,
    ransac: bool,
) -> None:
    """hloc's three verifications: none, RANSAC (``estimate_two_view_geometries``) or the known poses."""
    if skip:
        tri.verify_none(database)
    elif ransac:
        tri.verify_ransac(database, work_dir)
    else:
        tri.verify_known_pose(database, model, tri.KNOWN_POSE_MAX_ERROR * verification_noise(features, names))
