"""Structure from motion of one photo set, the poses and depths that label its training samples.

pycolmap end to end: SIFT, exhaustive matching with geometric verification, incremental mapping with bundle
adjustment. The focal length of the set's camera is a prior (``has_prior_focal_length``), principal point
at the image centre, all distortion zero to start with; a wide lens needs a richer ``camera_model``
(e.g. OPENCV) or its residual distortion ends up in the labels. Each step's result is kept in the set's
folder and reused when present, so an interrupted run resumes where it stopped:

  <folder>/database.db      features and verified matches (written under a temporary name, then renamed)
  <folder>/model/           the largest reconstruction (COLMAP binary model)
  <folder>/report.json      what ``model_report`` says about it, and how long each step took
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .. import XRefineError, logger
from ..colmap.database import open_database
from ..sfm.features import read_image

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
CAMERA_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "PINHOLE", "SIMPLE_PINHOLE")


@dataclass(frozen=True)
class SfmOptions:
    """What a reconstruction depends on (recorded in its report)."""

    camera_model: str = "SIMPLE_RADIAL"
    focal: float | None = None  # px at the images' size; None: EXIF, else COLMAP's 1.2 x the long edge
    # Hold the focal length at its prior in every bundle adjustment: a top-down survey of nearly flat ground
    # cannot tell the focal length from the flying height (garfield_park's drifted from 1264 to 648 px).
    fixed_focal: bool = False
    max_features: int = 4096  # SIFT keypoints per image: bounds the exhaustive matching's cost
    max_matches: int = 8192  # per image pair
    # The initial pair's triangulation angle (deg; COLMAP: 16) and forward motion (COLMAP: 0.95): a street
    # sequence moves forward, and with COLMAP's values lund's mapping kept a 2-image model (27 / 29 with these).
    init_min_tri_angle: float = 4.0
    init_max_forward_motion: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.camera_model not in CAMERA_MODELS:
            raise XRefineError(
                f"camera model {self.camera_model}: expected one of {', '.join(CAMERA_MODELS)}"
            )
        if self.focal is not None and not self.focal > 0:
            raise XRefineError(f"focal length {self.focal}: must be positive (px)")
        if self.fixed_focal and self.focal is None:
            raise XRefineError("--fixed-focal: a set whose focal length is held fixed needs its --focal")


def image_names(image_dir: Path) -> list[str]:
    """The photos of a set (sorted), refusing a folder without any."""
    if not image_dir.is_dir():
        raise XRefineError(f"{image_dir}: not a folder of photos")
    names = sorted(p.name for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(names) < 2:
        raise XRefineError(f"{image_dir}: {len(names)} photos ({', '.join(IMAGE_SUFFIXES)}); need at least 2")
    return names


def image_size(path: Path) -> tuple[int, int]:
    height, width = read_image(path).shape
    return width, height


def set_focal_prior(database: Path, options: SfmOptions) -> None:
    """Every camera of the database gets the model, the prior focal length and the centred principal point.

    Set after extraction rather than through the reader's ``camera_params``, which would give photos taken in
    portrait and landscape orientation the same principal point.
    """
    with open_database(database) as db:  # the database this module creates
        for camera in db.read_all_cameras():
            focal = options.focal or float(camera.mean_focal_length())
            fresh = pycolmap.Camera.create_from_model_name(
                camera.camera_id, options.camera_model, focal, camera.width, camera.height
            )
            fresh.has_prior_focal_length = options.focal is not None or camera.has_prior_focal_length
            db.update_camera(fresh)


def build_database(
    image_dir: Path, names: list[str], database: Path, options: SfmOptions, threads: int
) -> None:
    """SIFT features and exhaustively matched, verified pairs into ``database`` (written atomically)."""
    partial = database.with_name(database.name + ".partial")
    partial.unlink(missing_ok=True)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.sift.max_num_features = options.max_features
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    sizes = {image_size(image_dir / name) for name in names}
    pycolmap.extract_features(
        partial,
        image_dir,
        image_names=names,
        # one camera for the set; photos taken in portrait and landscape get one camera per image size
        camera_mode=pycolmap.CameraMode.SINGLE if len(sizes) == 1 else pycolmap.CameraMode.AUTO,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    set_focal_prior(partial, options)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.max_num_matches = options.max_matches
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = options.seed  # else each thread seeds its RANSAC from the clock
    pycolmap.match_exhaustive(
        partial, matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu
    )
    partial.replace(database)


def map_database(database: Path, image_dir: Path, model_dir: Path, options: SfmOptions, threads: int) -> None:
    """Incremental mapping with bundle adjustment; the largest model goes to ``model_dir`` (atomically)."""
    scratch = model_dir.with_name(model_dir.name + ".partial")
    shutil.rmtree(scratch, ignore_errors=True)
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = threads
    mapping.random_seed = options.seed
    mapping.mapper.init_min_tri_angle = options.init_min_tri_angle
    mapping.mapper.init_max_forward_motion = options.init_max_forward_motion
    mapping.ba_refine_focal_length = not options.fixed_focal
    mapping.mapper.abs_pose_refine_focal_length = not options.fixed_focal
    pycolmap.set_random_seed(options.seed)
    models = pycolmap.incremental_mapping(database, image_dir, scratch, mapping)
    if not models:
        shutil.rmtree(scratch, ignore_errors=True)
        raise XRefineError(
            f"{image_dir}: incremental mapping registered no images (too few verified matches?)"
        )
    best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    (scratch / "best").mkdir()
    best.write(scratch / "best")
    shutil.rmtree(model_dir, ignore_errors=True)
    (scratch / "best").replace(model_dir)
    shutil.rmtree(scratch, ignore_errors=True)


def track_residuals(model: pycolmap.Reconstruction) -> tuple[np.ndarray, list[np.ndarray]]:
    """Track lengths [P] and each track's reprojection residuals (px, one per observation)."""
    lengths, residuals = [], []
    for point in model.points3D.values():
        errors = []
        for element in point.track.elements:
            image = model.images[element.image_id]
            camera = model.cameras[image.camera_id]
            projected = camera.img_from_cam(image.cam_from_world() * point.xyz)
            errors.append(np.linalg.norm(projected - image.points2D[element.point2D_idx].xy))
        lengths.append(len(errors))
        residuals.append(np.asarray(errors))
    return np.asarray(lengths, np.int64), residuals


def percentiles(values: np.ndarray) -> dict[str, float | None]:
    if len(values) == 0:
        return {"median": None, "mean": None, "p90": None}
    return {
        "median": float(np.median(values)),
        "mean": float(np.mean(values)),
        "p90": float(np.percentile(values, 90)),
    }


def model_report(model: pycolmap.Reconstruction, num_images: int) -> dict:
    """Registered images, points, track lengths, reprojection error and its per-track spread (RMS of a
    track's residuals: how far a single detection of it lies from the bundle-adjusted point)."""
    lengths, residuals = track_residuals(model)
    every = np.concatenate(residuals) if residuals else np.zeros(0)
    spread = np.asarray([np.sqrt(np.mean(r**2)) for r in residuals])
    cameras = {
        str(camera_id): {"model": camera.model.name, "params": [float(v) for v in camera.params]}
        for camera_id, camera in model.cameras.items()
    }
    return {
        "images": num_images,
        "registered": model.num_reg_images(),
        "points": model.num_points3D(),
        "track_length": {**percentiles(lengths), "max": int(lengths.max()) if len(lengths) else None},
        "reprojection_px": percentiles(every),
        "track_spread_px": percentiles(spread),
        "cameras": cameras,
    }


def reconstruct(image_dir: Path, folder: Path, options: SfmOptions, threads: int = 1) -> dict:
    """Reconstruct the photos of ``image_dir`` into ``folder`` unless a model is there; returns its report."""
    report_path = folder / "report.json"
    model_dir = folder / "model"
    if report_path.is_file() and (model_dir / "points3D.bin").is_file():
        return json.loads(report_path.read_text())
    names = image_names(image_dir)
    folder.mkdir(parents=True, exist_ok=True)
    database = folder / "database.db"
    seconds = {}
    start = time.perf_counter()
    if not database.is_file():
        logger.info(f"{image_dir}: SIFT and exhaustive matching of {len(names)} photos")
        build_database(image_dir, names, database, options, threads)
    seconds["features_and_matching"] = time.perf_counter() - start
    start = time.perf_counter()
    logger.info(f"{image_dir}: incremental mapping")
    map_database(database, image_dir, model_dir, options, threads)
    seconds["mapping"] = time.perf_counter() - start
    report = {
        **model_report(pycolmap.Reconstruction(model_dir), len(names)),
        "options": asdict(options),
        "seconds": seconds,
    }
    tmp = report_path.with_name(report_path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=1) + "\n")
    tmp.replace(report_path)
    return report
