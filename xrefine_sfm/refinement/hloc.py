"""Refine the keypoints of hloc's features.h5 along the tracks of its matches.h5 into a new features file.

    xrefine-sfm refine-hloc --features features.h5 --matches matches.h5 --pairs pairs.txt \\
        --image-path images/ --output refined_features.h5 --weights W.pth

The engine is the database one: the h5 files become a temporary COLMAP database (keypoints +0.5, the
matches of the pairs file), each pair is verified as hloc's reconstruction verifies it (RANSAC,
``pycolmap.verify_matches``, 4 px), ``refine_database`` refines along the inliers' tracks, and the keypoints
it moved come back (-0.5). ``--skip-geometric-verification`` keeps all tentative matches (PixSfM's keypoint
adjustment order). hloc SIFT's scales and orientations are imported with the keypoints, so that the scale
check applies; ``--max-shift`` is 1 px by default here: hloc's keypoints are detected, not grid-quantised,
and larger moves cost registrations in SfM from scratch (docs/benchmarks.md, pipelines/bench_hloc_sfm.py). The new file is a copy of ``features.h5`` in which only the
values of moved keypoints differ: every other dataset, attribute and shape is kept, and every dtype but
that of float16 keypoints (hloc's ``as_half``), which are written as float32: float16 steps are 0.25 px
above 256 px and 1 px above 1024, coarser than the refinement itself (hloc reads any float dtype).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path

import h5py
import numpy as np
import pycolmap

from eval_eth3d.outputs import check_outputs

from .. import XRefineError, logger
from ..colmap.atomic import set_new_file_mode
from ..colmap.database import create_database, read_database
from ..colmap.hloc_files import image_size, import_into_database, open_h5, read_hloc, to_hloc
from ..network.images import check_image_folder
from ..sfm.triangulation import verify_ransac
from .options import names_in
from .refine_options import RefineOptions
from .report import RefinementReport
from .tracks import MODEL_STRATEGIES, REFERENCE_STRATEGIES

# --reference choices that need no reconstruction (refine-hloc has no --tracks-from)
REFERENCES = {k: v for k, v in REFERENCE_STRATEGIES.items() if k not in MODEL_STRATEGIES}
MIN_DTYPE = np.dtype(np.float32)  # refined keypoints are stored with at least this precision
# Detected keypoints (hloc's are never grid-quantised) are off by well under a pixel: a larger move is the
# network aligning other structure. Without this cap, refined features reached the main model of SfM from
# scratch in 3-7 of 20 mapper seeds with the official checkpoint, 10-13 with it (raw 10-12; bench_hloc_sfm).
HLOC_MAX_SHIFT = 1.0  # working-resolution px; refine-hloc's default --max-shift
DATABASE_ONLY = (
    "backup",
    "backup_rows",
    "previous_runs",
    "model_update",
)  # report fields only a database run fills


@dataclass
class HlocRefinementReport(RefinementReport):
    """``refine-hloc``'s report: the hloc files it read where ``refine``'s names a database (``features``
    in the JSON), and only the options that apply to hloc's files (``refine``'s shared ones and its own)."""

    matches: str = ""
    pairs: str = ""

    @classmethod
    def of(
        cls, report: RefinementReport, matches: Path, pairs: Path, hloc_options: dict
    ) -> HlocRefinementReport:
        shared = {k: v for k, v in report.options.items() if k in names_in(RefineOptions)}
        values = {f.name: getattr(report, f.name) for f in fields(RefinementReport)}
        return cls(
            **{**values, "options": {**shared, **hloc_options}}, matches=str(matches), pairs=str(pairs)
        )

    def to_dict(self) -> dict:
        record = {k: v for k, v in super().to_dict().items() if k not in DATABASE_ONLY}
        features = record.pop("database")
        return {
            "features": features,
            "matches": record.pop("matches"),
            "pairs": record.pop("pairs"),
            **record,
        }


def build_database(
    features: Path,
    matches: Path,
    pairs: Path,
    image_dir: Path,
    database: Path,
    min_match_score: float | None = None,
) -> dict[str, int]:
    """A COLMAP database of the pairs file's images (one camera each, sized as its image), their keypoints
    and matches; returns the image id of each name (1.. in name order)."""
    data = read_hloc(features, matches, pairs, min_match_score=min_match_score)
    id_by_name = {name: i for i, name in enumerate(data.keypoints, 1)}
    cameras = []
    with open_h5(features, "features") as feats:
        for name, image_id in id_by_name.items():
            width, height = image_size(feats, name, image_dir)
            cameras.append(
                pycolmap.Camera(
                    model="SIMPLE_PINHOLE",
                    width=width,
                    height=height,
                    params=[1.2 * max(width, height), width / 2, height / 2],
                    camera_id=image_id,
                )
            )
    create_database(database, cameras, [(i, name, i) for name, i in id_by_name.items()], {})
    import_into_database(database, id_by_name, data)
    return id_by_name


def write_refined_features(
    features: Path, output: Path, before: dict[str, np.ndarray], after: dict[str, np.ndarray]
) -> tuple[int, int]:
    """Copy ``features`` to ``output`` (atomically) with the keypoints that moved between the COLMAP arrays
    ``before`` and ``after`` replaced; returns how many stored values changed and in how many images the
    keypoints were widened to float32."""
    output.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{output.name}.", suffix=".tmp", dir=output.parent)
    os.close(fd)
    changed = widened = 0
    try:
        set_new_file_mode(Path(tmp))  # as a plain write would make it, not mkstemp's 0600
        shutil.copyfile(features, tmp)
        with h5py.File(tmp, "r+") as out:
            for name, new in after.items():
                moved = np.flatnonzero((new[:, :2] != before[name][:, :2]).any(axis=1))
                if len(moved) == 0:
                    continue
                dataset = out[name]["keypoints"]
                old = dataset[()]
                values = old.astype(np.promote_types(old.dtype, MIN_DTYPE))
                values[moved] = to_hloc(new[moved, :2], values.dtype)
                changed += int((values != old).any(axis=1).sum())
                if values.dtype == old.dtype:
                    dataset[...] = values
                else:
                    replace_dataset(out[name], "keypoints", values)
                    widened += 1
        os.replace(tmp, output)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return changed, widened


def replace_dataset(group: h5py.Group, key: str, values: np.ndarray) -> None:
    """``group[key]`` rewritten with ``values`` of another dtype: same attributes, chunks and compression."""
    dataset = group[key]
    attrs = dict(dataset.attrs)
    layout = {
        "chunks": dataset.chunks,
        "compression": dataset.compression,
        "compression_opts": dataset.compression_opts,
        "shuffle": dataset.shuffle,
    }
    del group[key]
    group.create_dataset(key, data=values, **layout).attrs.update(attrs)


def refine_hloc_features(
    features: str | Path,
    matches: str | Path,
    pairs: str | Path,
    image_dir: str | Path,
    output: str | Path,
    min_match_score: float | None = None,
    *,
    skip_geometric_verification: bool = False,
    overwrite: bool = False,
    **refine_options,
) -> HlocRefinementReport:
    """Refine ``features`` (hloc) along the tracks of ``matches`` for the pairs of ``pairs`` into ``output``.

    ``refine_options`` are ``refine_database``'s (``weights=``, ``max_edge=``, ``options=``, ``model=``...);
    ``max_shift`` defaults to ``HLOC_MAX_SHIFT`` unless a whole ``options`` is given (used as it is).
    Tracks are built from the RANSAC inliers of each pair, or with ``skip_geometric_verification`` from all
    tentative matches. An existing ``output`` is replaced only with ``overwrite``.
    """
    from .engine import refine_database  # torch: only when a run starts (keeps refine-hloc --help light)

    if "options" not in refine_options:
        refine_options.setdefault("max_shift", HLOC_MAX_SHIFT)

    features, matches, pairs = Path(features), Path(matches), Path(pairs)
    image_dir, output = Path(image_dir), Path(output)
    check_features_output(
        output, hloc_inputs(features, matches, pairs, image_dir, refine_options.get("weights")), overwrite
    )
    check_image_folder(image_dir)
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".refine_hloc.", dir=output.parent) as tmp:
        source, refined = Path(tmp) / "hloc.db", Path(tmp) / "refined.db"
        id_by_name = build_database(features, matches, pairs, image_dir, source, min_match_score)
        before = read_database(source, features, "raw").keypoints  # checked here, so errors name features.h5
        if not skip_geometric_verification:
            verify_ransac(source, Path(tmp))
        matches_used = "raw" if skip_geometric_verification else "verified"
        report = refine_database(
            source,
            image_dir,
            refined,
            label=features.name,
            **{**refine_options, "matches": matches_used, "backup": False},
        )
        report = HlocRefinementReport.of(
            report,
            matches,
            pairs,
            {
                "min_match_score": min_match_score,
                "skip_geometric_verification": skip_geometric_verification,
                "overwrite": overwrite,
            },
        )
        report.database = str(features)
        report.output = str(output)
        if report.dry_run:
            return report
        after = read_database(refined, features, "raw").keypoints
    name_by_id = {i: name for name, i in id_by_name.items()}
    changed, widened = write_refined_features(
        features,
        output,
        {name_by_id[i]: k for i, k in before.items()},
        {name_by_id[i]: k for i, k in after.items()},
    )
    report.keypoints_unchanged += report.keypoints_refined - changed
    report.keypoints_refined = changed  # as stored: what the output file actually holds differently
    logger.info(
        "%d refined keypoints written%s",
        changed,
        f" (as float32 in the {widened} images whose keypoints were float16)" if widened else "",
    )
    return report


def hloc_inputs(
    features: Path, matches: Path, pairs: Path, image_dir: Path, weights: str | Path | None = None
) -> list[tuple[str, Path | str | None]]:
    """refine-hloc's inputs by flag, which no output may be (``eval_eth3d.outputs.check_outputs``)."""
    return [
        ("--features", features),
        ("--matches", matches),
        ("--pairs", pairs),
        ("--image-path", image_dir),
        ("--weights", weights),
    ]


def check_features_output(output: Path, inputs: list[tuple[str, Path | str | None]], overwrite: bool) -> None:
    """Refuse an ``--output`` that is an input, a folder, or (without ``overwrite``) an existing file, before
    any work."""
    if output.is_dir():
        raise XRefineError(
            f"{output}: is a folder; --output names the new features file "
            f"(e.g. {output / 'features-refined.h5'})"
        )
    check_outputs(
        [("--output", output)], inputs, overwrite=overwrite, created=("--output",), error=XRefineError
    )
