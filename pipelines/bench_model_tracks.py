"""Benchmark: refining along a reconstruction's tracks, then re-triangulating and bundle-adjusting with free poses.

On a rendered scene with exact ground truth: SIFT keypoints (optionally with added Gaussian noise, as real
photos have), triangulated with the true poses; then "raw": that model re-triangulated and bundle-adjusted with
fixed and with free poses, and "refined": the same after ``refine --tracks-from``
(``refinement.along_reconstruction.main``). Then the reference choice: the same refinement (fixed poses) with
each reference strategy. Reported: mean reprojection error, camera position error against the true poses (as
is, and after aligning the camera centres by a similarity), ETH3D accuracy of the (aligned) 3D points.

    python pipelines/bench_model_tracks.py --weights ../shared/reference/weights/X_adjust_only_second_keypoint.pth \
        --output bench_model_tracks.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, always)
import numpy as np
import pycolmap

from eval_eth3d.evaluate import evaluate
from eval_eth3d.inputs import load_scans
from xrefine_sfm.colmap.database import read_database, write_keypoints
from xrefine_sfm.eth3d.dataset import Scene
from xrefine_sfm.eth3d.runner import RunConfig, build_matches_database
from xrefine_sfm.refinement.along_reconstruction import main as refine_model
from xrefine_sfm.refinement.along_reconstruction import write_refined_model
from xrefine_sfm.sfm.triangulation import read_reconstruction, triangulate_model
from xrefine_sfm.synthetic import generate_scene

TOLERANCES = (0.01, 0.02, 0.05)
REFERENCES = ("degree", "frontal", "highest-resolution", "lowest-error")


def add_noise(database: Path, sigma: float, seed: int) -> None:
    """Move every keypoint of ``database`` by Gaussian noise of ``sigma`` px per axis."""
    if sigma == 0:
        return
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "copy.db"
        shutil.copyfile(database, copy)
        contents = read_database(copy, database)
    rng = np.random.default_rng(seed)
    keypoints = contents.keypoints
    for im in contents.images:  # kept inside the image, as the database requires
        kps = keypoints[im.image_id]
        kps[:, :2] = np.clip(kps[:, :2] + rng.normal(0, sigma, (len(kps), 2)), 0, (im.width, im.height))
    write_keypoints(database, keypoints)


def scores(model_dir: Path, truth_dir: Path, scans) -> dict:
    """Reprojection error; camera position error against the true poses, as is and after the similarity that
    best aligns the camera centres (free-pose bundle adjustment may drift along its weakly constrained
    directions); ETH3D accuracy of the 3D points after that alignment."""
    rec, truth = read_reconstruction(model_dir), read_reconstruction(truth_dir)
    names = [im.name for im in rec.images.values() if im.has_pose]
    centres = np.array([rec.find_image_with_name(n).projection_center() for n in names])
    true = np.array([truth.find_image_with_name(n).projection_center() for n in names])
    sim = pycolmap.estimate_sim3d(centres, true)
    aligned = np.linalg.norm(np.array([sim * c for c in centres]) - true, axis=1)
    points = np.array([sim * p.xyz for p in rec.points3D.values()])
    result = evaluate(points, scans, TOLERANCES)
    return {
        "points3D": rec.num_points3D(),
        "reprojection_px": rec.compute_mean_reprojection_error(),
        "position_mm_max": 1000 * float(np.linalg.norm(centres - true, axis=1).max()),
        "aligned_position_mm_mean": 1000 * float(aligned.mean()),
        "aligned_scale": sim.scale,
        "accuracy": dict(zip(TOLERANCES, result.accuracies)),
    }


def run_variant(scene: Scene, sigma: float, weights: str, work: Path, seed: int) -> dict:
    """Models of one noise level: the triangulated input, and raw / refined keypoints re-triangulated along
    its tracks and bundle-adjusted with fixed and with free poses."""
    database = work / "matches.db"
    if not database.exists():
        build_matches_database(scene, "sift", database, RunConfig(quiet=True))
    noisy = work / f"noisy_{sigma}.db"
    shutil.copyfile(database, noisy)
    add_noise(noisy, sigma, seed)
    model = work / f"input_{sigma}"
    rec = triangulate_model(read_reconstruction(scene.calibration_dir), noisy, scene.image_dir, model)
    rec.export_PLY(model / "reconstruction.ply")
    report, _ = refine_model(
        noisy,
        scene.image_dir,
        model,
        work / f"refined_fixed_{sigma}",
        output=work / f"refined_{sigma}.db",
        retriangulate=True,
        bundle_adjust=True,
        weights=weights,
        reference="lowest-error",
        quiet=True,
    )
    write_refined_model(model, work / f"refined_{sigma}.db", work / f"refined_free_{sigma}", True, True, True)
    for poses in ("fixed", "free"):
        write_refined_model(model, noisy, work / f"raw_{poses}_{sigma}", True, True, poses == "free")
    scans = load_scans(scene.mlp_path)
    rows = {
        name: scores(work / f"{name}_{sigma}", scene.calibration_dir, scans)
        for name in ("input", "raw_fixed", "refined_fixed", "raw_free", "refined_free")
    }
    rows["refined_fixed"]["shift_px_median"] = report.shift_px_median
    for strategy in REFERENCES:  # the reference choice, with fixed poses (lowest-error is refined_fixed)
        name = f"ref {strategy}"
        out = work / f"refined_{strategy}_{sigma}"
        report, _ = refine_model(
            noisy,
            scene.image_dir,
            model,
            out,
            output=work / f"refined_{strategy}_{sigma}.db",
            retriangulate=True,
            bundle_adjust=True,
            weights=weights,
            reference=strategy,
            quiet=True,
        )
        rows[name] = {**scores(out, scene.calibration_dir, scans), "shift_px_median": report.shift_px_median}
    return rows


def main(
    weights: str,
    output: Path | None,
    noise: list[float],
    num_images: int,
    width: int,
    seed: int,
    work_dir: Path,
    preset: str = "indoor",
) -> dict:
    work_dir.mkdir(parents=True, exist_ok=True)
    root = work_dir / "scene"
    if not root.exists():
        generate_scene(root, preset=preset, num_images=num_images, width=width, seed=seed, quiet=True)
    scene = Scene(preset, root)
    results = {str(s): run_variant(scene, s, weights, work_dir, seed) for s in noise}
    print(
        f"{'noise':>5} {'model':>22} {'points':>6} {'reproj px':>9} {'pos max mm':>10} {'aligned mm':>10} "
        + " ".join(f"{'acc ' + str(int(t * 100)) + 'cm':>8}" for t in TOLERANCES)
    )
    for sigma, rows in results.items():
        for name, r in rows.items():
            print(
                f"{sigma:>5} {name:>22} {r['points3D']:>6} {r['reprojection_px']:>9.3f} "
                f"{r['position_mm_max']:>10.2f} {r['aligned_position_mm_mean']:>10.2f} "
                + " ".join(f"{100 * r['accuracy'][t]:>7.1f}%" for t in TOLERANCES)
            )
    if output:
        output.write_text(json.dumps(results, indent=2, default=str) + "\n")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--weights", required=True, help="second-only XRefine weights (.pth or .pt)")
    parser.add_argument("--output", type=Path, help="write the results as JSON here")
    parser.add_argument(
        "--noise",
        type=float,
        nargs="+",
        default=[0.0, 1.0],
        help="Gaussian noise (px per axis) added to the SIFT keypoints, one run each",
    )
    parser.add_argument("--num-images", type=int, default=8, help="images of the rendered scene")
    parser.add_argument(
        "--preset", default="indoor", choices=("indoor", "outdoor"), help="rendered scene preset"
    )
    parser.add_argument("--width", type=int, default=640, help="image width of the rendered scene (px)")
    parser.add_argument("--seed", type=int, default=5, help="scene and noise seed")
    parser.add_argument(
        "--work-dir",
        type=Path,
        default=Path("outputs/bench_model_tracks"),
        help="scene, databases and models (reused when present)",
    )
    args = parser.parse_args()
    main(
        args.weights,
        args.output,
        args.noise,
        args.num_images,
        args.width,
        args.seed,
        args.work_dir,
        args.preset,
    )
