"""The ETH3D triangulation protocol for one scene, one detector and one refinement method.

Steps, each resumable (skipped when its output exists, unless ``overwrite``):
1. ``<out>/<scene>/<features>/matches.db``: the reference model's cameras/images (model ids), keypoints
   detected at max 1600 px and mapped back to full resolution, exhaustive pairs, mutual-NN matches (plus the
   detector's ratio test or similarity floor),
   RANSAC-verified two-view geometries (the tracks that refinement follows).
2. ``<out>/<scene>/<features>/<method>/database.db``: the keypoints of that method (``none`` = raw, ``xrefine``
   = refined copy of matches.db).
3. ``.../<method>/triangulation/``: hloc-style known-pose triangulation of that database (verification of its
   own keypoints, ``pycolmap.triangulate_points``), ``reconstruction.ply``.
4. ``.../<method>/results.json``: the ETH3D evaluation at the protocol's tolerances plus the summary.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from eval_eth3d.errors import EvalError
from eval_eth3d.evaluate import DEFAULT_TOLERANCES, evaluate
from eval_eth3d.inputs import load_reconstruction, load_scans

from .. import XRefineError, logger
from ..colmap.database import create_database_from_reconstruction, open_database
from ..sfm import triangulation as tri
from ..sfm.features import detector_spec, extract_features
from ..sfm.matching import exhaustive_pairs, match_mutual_nn
from .dataset import Scene

REFINE_METHODS = ("none", "xrefine")  # also "xrefine-<mode>" for any refine.REFERENCE_MODES mode
UNCHECKED_METHOD = "xrefine-unchecked"  # the network's move without the default checks
FUSION_METHOD = "xrefine-fusion"  # + K: refine --fusion K, the fused track solve with K anchors per track


def check_method(method: str) -> dict | None:
    """The refine options a method name asks for (None for "none"), or an error naming the choices."""
    from ..refinement.options import with_changes
    from ..refinement.refine_options import REFERENCE_MODES, UNCHECKED, RefineOptions

    if method == "none":
        return None
    if method == "xrefine":
        return {}
    if method == UNCHECKED_METHOD:
        return dict(UNCHECKED)
    anchors = method[len(FUSION_METHOD) :]
    if method.startswith(FUSION_METHOD) and anchors.isdigit():
        options = {"fusion": int(anchors)}
        try:
            with_changes(RefineOptions(), **options).check()
        except XRefineError as err:
            raise XRefineError(f"refinement method {method!r}: {err}") from None
        return options
    if method.startswith("xrefine-") and method[len("xrefine-") :] in REFERENCE_MODES:
        return {"reference_mode": method[len("xrefine-") :]}
    choices = ", ".join(
        ["none", "xrefine", UNCHECKED_METHOD, f"{FUSION_METHOD}K"] + [f"xrefine-{m}" for m in REFERENCE_MODES]
    )
    raise XRefineError(f"unknown refinement method {method!r}; choose from {choices}")


@dataclass
class RunConfig:
    """What the benchmark runs; ``weights`` is what ``xrefine-sfm refine --weights`` takes."""

    features: tuple[str, ...] = ("sift",)
    methods: tuple[str, ...] = REFINE_METHODS
    weights: str | None = None
    max_edge: int = 1600
    tolerances: tuple[float, ...] = DEFAULT_TOLERANCES
    verification: str = "ransac"
    overwrite: bool = False
    quiet: bool = False
    refine_options: dict = field(default_factory=dict)  # RefineOptions fields by name, for refine_database

    def __post_init__(self) -> None:
        """Refuse an unknown or wrong refine option now, not after every scene's features were matched."""
        from ..refinement.engine import RefineOptions
        from ..refinement.options import with_changes

        try:
            with_changes(RefineOptions(), **self.refine_options).check()
        except TypeError as err:
            raise XRefineError(f"refine_options {self.refine_options}: {err}") from None


def build_matches_database(scene: Scene, features: str, path: Path, config: RunConfig) -> None:
    """Step 1: detect, match exhaustively, verify; written to a temporary name, then renamed."""
    model = tri.read_reconstruction(scene.calibration_dir)
    names = scene.image_names()
    known = {im.name for im in model.images.values()}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise XRefineError(f"{scene.calibration_dir / 'images.txt'}: has no pose for {unknown[:3]}")
    tmp = path.with_name(path.name + ".tmp")
    create_database_from_reconstruction(model, tmp)
    spec = detector_spec(features)
    feats = extract_features(scene.image_dir, names, features, config.max_edge, config.quiet)
    id_by_name = {im.name: im.image_id for im in model.images.values()}
    with open_database(tmp) as db:
        for name, f in feats.items():
            db.write_keypoints(id_by_name[name], f.keypoints)
        for a, b in tqdm(exhaustive_pairs(names), desc="matching", disable=config.quiet):
            matches, _ = match_mutual_nn(
                feats[a].descriptors, feats[b].descriptors, spec.ratio, spec.min_similarity
            )
            if len(matches):
                db.write_matches(id_by_name[a], id_by_name[b], matches)
    tri.verify_ransac(tmp, path.parent)
    tmp.replace(path)


def method_database(scene: Scene, matches_db: Path, method: str, path: Path, config: RunConfig) -> dict:
    """Step 2: the database whose keypoints the method produced; returns the refinement report (or {})."""
    method_options = check_method(method)
    if method_options is None:
        return {}
    from ..refinement.engine import refine_database

    options = {**method_options, **config.refine_options}
    report = refine_database(
        matches_db,
        scene.image_dir,
        output=path,
        weights=config.weights,
        quiet=config.quiet,
        overwrite=True,
        **options,
    )  # (the caller decides to redo)
    return report.to_dict() if hasattr(report, "to_dict") else asdict(report)


def evaluate_ply(ply: Path, mlp: Path, tolerances: tuple[float, ...], quiet: bool = True) -> dict:
    """ETH3D's scores of one reconstruction (progress bars unless ``quiet``)."""
    try:
        points = load_reconstruction(ply)
        scans = load_scans(mlp)
        logger.info(
            "evaluating %d points against %d scans (%d points) at %s m",
            len(points),
            len(scans),
            sum(len(scan.points) for scan in scans),
            ", ".join(f"{t:g}" for t in tolerances),
        )
        result = evaluate(points, scans, tolerances, quiet=quiet)
    except EvalError as err:
        raise XRefineError(str(err)) from None
    return result.to_dict()


def check_reuse(
    results_path: Path, done: dict, method: str, weights: str | None, refine_options: dict
) -> None:
    """A finished run is reused only for what made it: the same method, weights and refine options (runs
    from before options were recorded used the defaults). Else the tables would silently show old numbers."""
    made = (done.get("refinement_method"), done.get("weights"), done.get("refine_options", {}))
    if made != (method, weights, refine_options):
        raise XRefineError(
            f"{results_path}: made by {made[0]} with weights {made[1]} and options {made[2]}, "
            f"asked for {method} with weights {weights} and options {refine_options}; "
            "give this run another name or output folder, or redo it with --overwrite"
        )


def run_scene(
    scene: Scene, output_root: Path, features: str, method: str, config: RunConfig, label: str | None = None
) -> dict:
    """All steps for one (scene, features, method); returns the content of its results.json.

    ``label`` (default: the method) names the method's folder and its rows in the tables, so that several
    weights can refine the same ``matches.db`` side by side (``pipelines/bench_weights_eth3d.py``).
    """
    label = label or method
    base = Path(output_root) / scene.name / features
    base.mkdir(parents=True, exist_ok=True)
    results_path = base / label / "results.json"
    weights = config.weights if method != "none" else None
    refine_options = config.refine_options if method != "none" else {}
    if results_path.exists() and not config.overwrite:
        done = json.loads(results_path.read_text())
        check_reuse(results_path, done, method, weights, refine_options)
        logger.info("%s/%s/%s: done before, skipped (use --overwrite to redo)", scene.name, features, label)
        return done
    timings: dict[str, float] = {}
    matches_db = base / "matches.db"
    if config.overwrite or not matches_db.exists():
        start = time.perf_counter()
        build_matches_database(scene, features, matches_db, config)
        timings["features_matching"] = time.perf_counter() - start
    method_dir = base / label
    method_dir.mkdir(exist_ok=True)
    db = matches_db if method == "none" else method_dir / "database.db"
    refinement = {}
    if method != "none" and (config.overwrite or not db.exists()):
        start = time.perf_counter()
        refinement = method_database(scene, matches_db, method, db, config)
        timings["refinement"] = time.perf_counter() - start
    start = time.perf_counter()
    # The folder is this run's own: one left by an interrupted run is replaced.
    summary = tri.main(
        scene.calibration_dir,
        db,
        scene.image_dir,
        method_dir / "triangulation",
        config.verification,
        overwrite=True,
    )
    timings["triangulation"] = time.perf_counter() - start
    start = time.perf_counter()
    scores = evaluate_ply(
        method_dir / "triangulation" / "reconstruction.ply", scene.mlp_path, config.tolerances, config.quiet
    )
    timings["evaluation"] = time.perf_counter() - start
    results = {
        "scene": scene.name,
        "category": scene.category,
        "features": features,
        "method": label,
        "refinement_method": method,
        "weights": weights,
        "refine_options": refine_options,
        "triangulation": asdict(summary),
        "evaluation": scores,
        "refinement": refinement,
        "timings_s": timings,
    }
    results_path.write_text(json.dumps(results, indent=2, default=_json_default) + "\n")
    acc = ", ".join(f"{100 * a:.2f}" for a in scores["accuracies"])
    comp = ", ".join(f"{100 * c:.2f}" for c in scores["completenesses"])
    logger.info(
        "%s/%s/%s: %d points, accuracy [%s], completeness [%s] %%",
        scene.name,
        features,
        label,
        summary.num_points3D,
        acc,
        comp,
    )
    return results


def _json_default(value):
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
