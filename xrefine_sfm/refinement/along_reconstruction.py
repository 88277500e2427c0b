"""Refine along the tracks of an existing reconstruction, then write the model with the refined keypoints.

    xrefine-sfm refine --database db.db --image-path images/ --tracks-from sparse/0 --output-model refined/0 \
        [--reference lowest-error] [--retriangulate] [--bundle-adjust [--refine-poses]]

The database is refined by ``refine.refine_database`` (same engine, safety rules and report) with the model's
3D points as tracks. The new model (never the input one) gets the refined 2D points; ``retriangulate``
re-estimates each 3D point from its own, now refined, observations with the model's poses; ``bundle_adjust``
then refines the points, and the poses only with ``refine_poses`` (intrinsics always stay fixed).
"""

from __future__ import annotations

import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

from eval_eth3d.outputs import check_outputs

from .. import XRefineError, logger
from ..colmap.database import read_database
from ..network.model import XRefineNet
from ..sfm.reconstruction_tracks import bundle_adjust as run_bundle_adjustment
from ..sfm.reconstruction_tracks import retriangulate_tracks, update_points2D
from ..sfm.triangulation import private_copy, read_reconstruction
from .engine import RefineOptions, refine_database
from .report import RefinementReport


@dataclass
class ModelUpdate:
    """What happened to the model; errors are mean reprojection errors in pixels."""

    output_model: str
    points2D_moved: int
    num_points3D: int
    points3D_deleted: int  # by re-triangulation (points that could not be triangulated)
    mean_reprojection_error_input: float
    mean_reprojection_error_output: float
    retriangulated: bool
    bundle_adjusted: bool
    poses_refined: bool

    def summary(self) -> str:
        steps = [
            s
            for s, done in (
                ("re-triangulated", self.retriangulated),
                (
                    "bundle-adjusted" + (" with free poses" if self.poses_refined else ""),
                    self.bundle_adjusted,
                ),
            )
            if done
        ]
        return (
            f"model written to {self.output_model} ({', '.join(steps) or 'points unchanged'}): "
            f"{self.points2D_moved} 2D points moved, {self.num_points3D} 3D points "
            f"({self.points3D_deleted} deleted), mean reprojection error "
            f"{self.mean_reprojection_error_input:.3f} -> {self.mean_reprojection_error_output:.3f} px"
        )


MODEL_FILES = ("cameras", "images", "points3D", "rigs", "frames")  # .bin or .txt: a model is there


def check_model_options(
    tracks_from: Path | None,
    output_model: Path | None,
    retriangulate: bool,
    bundle_adjust: bool,
    refine_poses: bool,
    overwrite: bool = False,
) -> None:
    """Refuse combinations that could not do what was asked, and an ``output_model`` that cannot be written
    or holds a model (unless ``overwrite``), before any work."""
    if tracks_from is None:
        given = [
            f
            for f, v in (
                ("--output-model", output_model),
                ("--retriangulate", retriangulate),
                ("--bundle-adjust", bundle_adjust),
                ("--refine-poses", refine_poses),
            )
            if v
        ]
        if given:
            raise XRefineError(f"{given[0]}: needs --tracks-from (the model whose tracks are refined)")
        return
    if (retriangulate or bundle_adjust) and output_model is None:
        raise XRefineError(
            f"{tracks_from}: --retriangulate/--bundle-adjust need --output-model (the input model "
            "is never overwritten)"
        )
    if refine_poses and not bundle_adjust:
        raise XRefineError("--refine-poses: only with --bundle-adjust")
    if output_model is not None:
        check_output_model(Path(output_model), Path(tracks_from), overwrite)


def model_outputs(output_model: Path | None) -> list[tuple[str, Path]]:
    """The files ``write_refined_model`` writes (for ``eval_eth3d.outputs.check_outputs``)."""
    if output_model is None:
        return []
    names = (*(f"{name}.bin" for name in MODEL_FILES), "reconstruction.ply")
    return [("--output-model", Path(output_model) / name) for name in names]


def check_output_model(output_model: Path, tracks_from: Path, overwrite: bool) -> None:
    existing = next((p for p in (output_model, *output_model.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise XRefineError(f"{output_model}: --output-model must be a folder, and {existing} is a file")
    check_outputs(
        model_outputs(output_model),
        sealed=[("--tracks-from", tracks_from)],
        overwrite=overwrite,
        created=("--output-model",),
        error=XRefineError,
    )
    if (
        existing == output_model
        and not overwrite
        and any((output_model / f"{name}{ext}").exists() for name in MODEL_FILES for ext in (".bin", ".txt"))
    ):
        raise XRefineError(
            f"{output_model}: already holds a model; pass --overwrite to replace it, or choose another folder"
        )


def main(
    database: str | Path,
    image_path: str | Path,
    tracks_from: str | Path,
    output_model: str | Path | None = None,
    output: str | Path | None = None,
    options: RefineOptions | None = None,
    retriangulate: bool = False,
    bundle_adjust: bool = False,
    refine_poses: bool = False,
    model: XRefineNet | None = None,
    **option_changes,
) -> tuple[RefinementReport, ModelUpdate | None]:
    """Refine ``database`` along the 3D points of ``tracks_from``; with ``output_model``, write the updated model.

    ``output``, ``options``, ``model`` and ``option_changes`` are those of ``refine_database``.
    """
    tracks_from = Path(tracks_from)
    output_model = Path(output_model) if output_model is not None else None
    overwrite = option_changes.get("overwrite", options.overwrite if options else False)
    check_model_options(tracks_from, output_model, retriangulate, bundle_adjust, refine_poses, overwrite)
    report = refine_database(
        database, image_path, output, options, model, tracks_from=tracks_from, **option_changes
    )
    if output_model is None or report.dry_run:
        return report, None
    update = write_refined_model(
        tracks_from,
        Path(report.output or report.database),
        output_model,
        retriangulate,
        bundle_adjust,
        refine_poses,
    )
    report.model_update = asdict(update)  # so that --report holds the model step too
    return report, update


def write_refined_model(
    tracks_from: Path,
    refined_database: Path,
    output_model: Path,
    retriangulate: bool,
    bundle_adjust: bool,
    refine_poses: bool,
) -> ModelUpdate:
    """The model of ``tracks_from`` with the keypoints of ``refined_database`` as 2D points, optionally
    re-triangulated and bundle-adjusted, written to ``output_model`` (with ``reconstruction.ply``)."""
    rec = read_reconstruction(tracks_from)
    error_input = rec.compute_mean_reprojection_error()
    with tempfile.TemporaryDirectory() as tmp:
        contents = read_database(private_copy(refined_database, Path(tmp)), refined_database)
    names = {im.image_id: im.name for im in contents.images}
    moved = update_points2D(rec, {names[i]: kps for i, kps in contents.keypoints.items()})
    deleted = retriangulate_tracks(rec) if retriangulate else 0
    if bundle_adjust:
        run_bundle_adjustment(rec, refine_poses)
    rec.update_point_3d_errors()
    output_model.mkdir(parents=True, exist_ok=True)
    rec.write(output_model)
    rec.export_PLY(output_model / "reconstruction.ply")
    update = ModelUpdate(
        str(output_model),
        moved,
        rec.num_points3D(),
        deleted,
        error_input,
        rec.compute_mean_reprojection_error(),
        retriangulate,
        bundle_adjust,
        refine_poses,
    )
    logger.info("%s", update.summary())
    return update
