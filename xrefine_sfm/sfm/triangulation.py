"""Known-pose triangulation: a reference model + a database of keypoints/matches -> 3D points.

As hloc's triangulation step, written for pycolmap 4.2.1:
1. a fresh database for the model (same camera/rig/frame/image ids, prior focal length set, so that RANSAC
   verification estimates an essential matrix); the keypoints and matches are imported from the user's
   database by image name, which is never modified;
2. geometric verification: RANSAC on the essential matrix (COLMAP's defaults: 4 px, >= 15 inliers), or a
   known-pose epipolar check, or none (raw matches become the verified ones);
3. ``pycolmap.triangulate_points`` with COLMAP's default options, the model's own 3D points cleared;
4. the model, ``reconstruction.ply`` and a summary are written to a staging folder next to the output, then
   moved into place: a failure at any step leaves the output as it was.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap

from eval_eth3d.outputs import check_outputs

from .. import XRefineError, logger
from ..colmap.database import (
    check_finite_keypoints,
    check_integrity,
    create_database_from_reconstruction,
    open_checked,
    open_database,
    snapshot,
)
from ..network.images import check_image_folder

VERIFICATIONS = ("ransac", "known-pose", "none")
RANSAC_MAX_ERROR = 4.0  # px, COLMAP's default
MIN_NUM_INLIERS = 15  # COLMAP's default
RANSAC_SEED = 0  # COLMAP's -1 draws one per run: the same inputs would give other inliers each time
KNOWN_POSE_MAX_ERROR = 4.0  # px, as hloc's known-pose verification with unit keypoint noise
STAGING_SUFFIX = ".xrefine-tmp"
MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin")
OUTPUT_FILES = (*MODEL_FILES, "reconstruction.ply", "database.db", "summary.json")  # what main writes


@dataclass
class TriangulationSummary:
    num_reg_images: int
    num_points3D: int
    num_observations: int
    mean_track_length: float
    mean_observations_per_image: float
    mean_reprojection_error: float
    num_verified_pairs: int

    @classmethod
    def of(cls, rec: pycolmap.Reconstruction, num_verified_pairs: int) -> TriangulationSummary:
        return cls(
            rec.num_reg_images(),
            rec.num_points3D(),
            rec.compute_num_observations(),
            rec.compute_mean_track_length(),
            rec.compute_mean_observations_per_reg_image(),
            rec.compute_mean_reprojection_error(),
            num_verified_pairs,
        )


def read_reconstruction(path: Path) -> pycolmap.Reconstruction:
    """COLMAP text or binary model (binary preferred when both exist, as COLMAP does)."""
    path = Path(path)
    if not path.is_dir():
        raise XRefineError(f"{path}: reference model folder not found")
    names = {p.name for p in path.iterdir()}
    if not ({"cameras.txt", "images.txt"} <= names or {"cameras.bin", "images.bin"} <= names):
        raise XRefineError(f"{path}: not a COLMAP model (needs cameras and images, .txt or .bin)")
    try:
        return pycolmap.Reconstruction(path)
    except Exception as err:  # pycolmap raises plain RuntimeErrors with multi-line text
        raise XRefineError(f"{path}: cannot read the COLMAP model: {str(err).splitlines()[0]}") from None


def private_copy(source_db: Path, work_dir: Path) -> Path:
    """A snapshot of the user's database to read from: pycolmap writes to every file it opens."""
    conn = open_checked(source_db, writable=False)
    try:
        check_integrity(conn, source_db)
        copy = work_dir / "source.db"
        snapshot(conn, copy)
    finally:
        conn.close()
    return copy


def import_features_and_matches(
    source_db: Path, target_db: Path, model: pycolmap.Reconstruction, label: Path
) -> int:
    """Copy keypoints and raw matches by image name; returns the number of matched pairs imported.

    Images of the model that the source database lacks get no keypoints (they stay unconstrained).
    ``source_db`` is opened with pycolmap, so pass a private copy of a user's file (``label``, for errors).
    """
    id_by_name = {im.name: im.image_id for im in model.images.values()}
    with open_database(source_db) as src:
        source_names = {im.image_id: im.name for im in src.read_all_images()}
        keypoints = {source_names[i]: src.read_keypoints(i) for i in source_names if src.exists_keypoints(i)}
        pair_ids, matches = src.read_all_matches()
    for name, kps in keypoints.items():
        if name in id_by_name:
            check_finite_keypoints(np.asarray(kps), name, label)
    with open_database(target_db) as dst:
        for name, kps in keypoints.items():
            if name in id_by_name:
                dst.write_keypoints(id_by_name[name], kps)
        num_pairs = 0
        for pair_id, pair_matches in zip(pair_ids, matches):
            i, j = pycolmap.pair_id_to_image_pair(pair_id)
            ni, nj = source_names.get(i), source_names.get(j)
            if ni not in id_by_name or nj not in id_by_name or len(pair_matches) == 0:
                continue
            dst.write_matches(id_by_name[ni], id_by_name[nj], np.asarray(pair_matches, np.uint32))
            num_pairs += 1
    return num_pairs


def write_pairs_file(database_path: Path, path: Path) -> int:
    """The matched pairs of a database as a COLMAP pairs file (image names), for ``verify_matches``."""
    with open_database(database_path) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, _ = db.read_all_matches()
    lines = [" ".join(names[i] for i in pycolmap.pair_id_to_image_pair(p)) for p in pair_ids]
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    return len(lines)


def verify_ransac(database_path: Path, work_dir: Path) -> None:
    pairs = work_dir / "pairs.txt"
    if write_pairs_file(database_path, pairs) == 0:
        return
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.max_num_trials = 20000
    options.ransac.min_inlier_ratio = 0.1
    options.ransac.max_error = RANSAC_MAX_ERROR
    options.ransac.random_seed = RANSAC_SEED
    options.min_num_inliers = MIN_NUM_INLIERS
    pycolmap.verify_matches(database_path, pairs, options=options)


def epipolar_inliers(
    model: pycolmap.Reconstruction,
    id0: int,
    id1: int,
    kp0: np.ndarray,
    kp1: np.ndarray,
    matches: np.ndarray,
    max_error_px: float,
) -> np.ndarray:
    """Matches whose symmetric epipolar distances under the known poses are within ``max_error_px``."""
    im0, im1 = model.image(id0), model.image(id1)
    cam0, cam1 = model.camera(im0.camera_id), model.camera(im1.camera_id)
    relative = im1.cam_from_world() * im0.cam_from_world().inverse()
    E = pycolmap.essential_matrix_from_pose(relative)
    x0 = np.c_[cam0.cam_from_img(kp0[matches[:, 0], :2].astype(np.float64)), np.ones(len(matches))]
    x1 = np.c_[cam1.cam_from_img(kp1[matches[:, 1], :2].astype(np.float64)), np.ones(len(matches))]
    l1 = x0 @ E.T  # epipolar lines in image 1
    l0 = x1 @ E  # epipolar lines in image 0
    num = np.abs(np.sum(x1 * l1, axis=1))
    d1 = num / np.hypot(l1[:, 0], l1[:, 1])
    d0 = num / np.hypot(l0[:, 0], l0[:, 1])
    keep = (d0 <= cam0.cam_from_img_threshold(max_error_px)) & (
        d1 <= cam1.cam_from_img_threshold(max_error_px)
    )
    return matches[keep]


def verify_known_pose(database_path: Path, model: pycolmap.Reconstruction, max_error_px: float) -> None:
    with open_database(database_path) as db:
        pair_ids, all_matches = db.read_all_matches()
        cache: dict[int, np.ndarray] = {}
        for pair_id, matches in zip(pair_ids, all_matches):
            i, j = pycolmap.pair_id_to_image_pair(pair_id)
            for k in (i, j):
                if k not in cache:
                    cache[k] = db.read_keypoints(k)
            inliers = epipolar_inliers(model, i, j, cache[i], cache[j], np.asarray(matches), max_error_px)
            if len(inliers) >= MIN_NUM_INLIERS:
                write_verified(db, i, j, inliers)


def write_verified(db: pycolmap.Database, i: int, j: int, inliers: np.ndarray) -> None:
    # The explicit configuration matters: without it pycolmap 4.2.1 skips the geometry (0 points).
    geometry = pycolmap.TwoViewGeometry(
        inlier_matches=np.asarray(inliers, np.uint32), config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    )
    db.write_two_view_geometry(i, j, geometry)


def verify_none(database_path: Path) -> None:
    with open_database(database_path) as db:
        pair_ids, all_matches = db.read_all_matches()
        for pair_id, matches in zip(pair_ids, all_matches):
            write_verified(db, *pycolmap.pair_id_to_image_pair(pair_id), matches)


def count_verified_pairs(database_path: Path) -> int:
    with open_database(database_path) as db:
        return db.num_verified_image_pairs()


def prepare_database(
    model: pycolmap.Reconstruction, source_db: Path, database_path: Path, verification: str, work_dir: Path
) -> int:
    """Database for triangulation with the model's ids, verified; returns the number of verified pairs."""
    if verification not in VERIFICATIONS:
        raise XRefineError(f"unknown verification {verification!r}; choose from {', '.join(VERIFICATIONS)}")
    create_database_from_reconstruction(model, database_path)
    num_pairs = import_features_and_matches(
        private_copy(source_db, work_dir), database_path, model, source_db
    )
    logger.info("triangulation 2/3: verifying the matches of %d image pairs (%s)", num_pairs, verification)
    if verification == "ransac":
        verify_ransac(database_path, work_dir)
    elif verification == "known-pose":
        verify_known_pose(database_path, model, KNOWN_POSE_MAX_ERROR)
    else:
        verify_none(database_path)
    return count_verified_pairs(database_path)


def triangulate_model(
    model: pycolmap.Reconstruction,
    database_path: Path,
    image_dir: Path,
    output_dir: Path,
    num_threads: int = -1,
) -> pycolmap.Reconstruction:
    """``pycolmap.triangulate_points`` with COLMAP's default options; the model's own points are cleared."""
    output_dir.mkdir(parents=True, exist_ok=True)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    return pycolmap.triangulate_points(
        model,
        database_path,
        image_dir,
        output_dir,
        clear_points=True,
        options=options,
        refine_intrinsics=False,
    )


def check_output(output_dir: Path, overwrite: bool) -> None:
    """Refuse, before any work, an output that is a file, lies in a missing folder, or is a non-empty folder
    (a previous model) unless ``overwrite``."""
    if output_dir.exists() and not output_dir.is_dir():
        raise XRefineError(f"{output_dir}: --output exists and is not a folder")
    if not output_dir.parent.is_dir():
        raise XRefineError(f"{output_dir}: the folder {output_dir.parent} does not exist")
    if output_dir.is_dir() and any(output_dir.iterdir()) and not overwrite:
        raise XRefineError(
            f"{output_dir}: --output is not empty (a previous model?); pass --overwrite to "
            "replace the files triangulation writes, or choose another folder"
        )


def database_image_names(database: Path) -> set[str]:
    """The image names of the user's database, read with ``sqlite3`` (pycolmap would write to the file)."""
    conn = open_checked(database, writable=False)
    try:
        return {row[0] for row in conn.execute("SELECT name FROM images")}
    finally:
        conn.close()


def check_names(model: pycolmap.Reconstruction, names: set[str], database: Path, model_dir: Path) -> None:
    """Keypoints are imported by image name: none in common is an error (a 0-point model), some a warning."""
    model_names = {im.name for im in model.images.values()}
    common = model_names & names
    if not common:
        raise XRefineError(
            f"{database}: none of its {len(names)} image names is in the reference model "
            f"{model_dir} (database: {_examples(names)}; model: {_examples(model_names)})"
        )
    unposed, ignored = len(model_names - common), len(names - common)
    if unposed or ignored:
        logger.warning(
            "%s: %d of its %d image names are in the reference model (model images without "
            "keypoints: %d; database images ignored: %d)",
            database,
            len(common),
            len(names),
            unposed,
            ignored,
        )


def _examples(names: set[str]) -> str:
    """Two names, to show a naming mismatch (e.g. a missing folder prefix)."""
    if not names:
        return "no images"
    return ", ".join(repr(n) for n in sorted(names)[:2]) + (", ..." if len(names) > 2 else "")


def install(staging: Path, output_dir: Path) -> None:
    """Move the finished files into ``output_dir``: one rename of the whole folder when it is new or empty,
    else file by file (each ``os.replace`` atomic; files triangulation does not write are left alone)."""
    if not output_dir.is_dir() or not any(output_dir.iterdir()):
        os.replace(staging, output_dir)
        return
    for path in staging.iterdir():
        os.replace(path, output_dir / path.name)


def main(
    reference_model: Path,
    database: Path,
    image_dir: Path,
    output_dir: Path,
    verification: str = "ransac",
    num_threads: int = -1,
    overwrite: bool = False,
) -> TriangulationSummary:
    """Triangulate ``database``'s matches with the poses of ``reference_model`` into ``output_dir``.

    Writes ``output_dir/{cameras,images,points3D,...}.bin``, ``reconstruction.ply``, ``database.db`` (the
    verified database used) and ``summary.json``. Every input and output is checked before any work.
    """
    database, image_dir, output_dir = Path(database), Path(image_dir), Path(output_dir)
    if num_threads == 0 or num_threads < -1:
        raise XRefineError(f"--threads {num_threads}: must be at least 1, or -1 for all cores")
    check_output(output_dir, overwrite)
    check_outputs(
        [("--output", output_dir / name) for name in OUTPUT_FILES],
        [("--database", database), ("--image-path", image_dir)],
        sealed=[("--reference-model", reference_model)],
        overwrite=overwrite,
        created=("--output",),
        error=XRefineError,
    )
    if not database.is_file():
        raise XRefineError(f"{database}: database not found")
    check_image_folder(image_dir)
    model = read_reconstruction(reference_model)
    check_names(model, database_image_names(database), database, Path(reference_model))
    try:
        work_dir = tempfile.TemporaryDirectory(
            dir=output_dir.parent, prefix=f".{output_dir.name}.", suffix=STAGING_SUFFIX
        )
    except OSError as err:
        raise XRefineError(f"{output_dir}: cannot write in {output_dir.parent} ({err.strerror})") from None
    with work_dir as tmp:
        work, staging = Path(tmp), Path(tmp) / "model"
        staging.mkdir()
        logger.info("triangulation 1/3: importing matches from %s", database)
        num_verified = prepare_database(model, database, staging / "database.db", verification, work)
        if num_verified == 0:
            logger.warning("no image pair passed verification: the reconstruction will have no points")
        logger.info(
            "triangulation 3/3: triangulating %d verified pairs with the poses of %d images",
            num_verified,
            model.num_reg_images(),
        )
        rec = triangulate_model(model, staging / "database.db", image_dir, staging, num_threads)
        rec.export_PLY(staging / "reconstruction.ply")
        summary = TriangulationSummary.of(rec, num_verified)
        (staging / "summary.json").write_text(json.dumps(asdict(summary), indent=2) + "\n")
        install(staging, output_dir)
    logger.info(
        "triangulated %d points (mean track length %.2f, reprojection error %.3f px) into %s",
        summary.num_points3D,
        summary.mean_track_length,
        summary.mean_reprojection_error,
        output_dir,
    )
    return summary
