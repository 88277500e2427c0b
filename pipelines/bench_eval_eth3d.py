"""Benchmark eval_eth3d at ETH3D scale: 4 laser stations, 20 M scan points, 200 k reconstruction points.

The scene is made here: a 30 x 20 x 6 m room with three boxes, ray-cast from 4 stations on an
azimuth x inclination grid (2 mm range noise), written as scanner-frame binary PLYs plus a .mlp, like
ETH3D's dslr_scan_eval; the reconstruction samples the surfaces with 1 cm noise plus 10 % free-space
outliers. The evaluation runs in a fresh process, so its peak RSS is the evaluator's alone.

    .venv/bin/python pipelines/bench_eval_eth3d.py --output outputs/bench_eval_eth3d.json
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from eval_eth3d import f1_scores, load_reconstruction, load_scans, write_ply
from eval_eth3d.accuracy import compute_accuracy
from eval_eth3d.completeness import compute_completeness
from eval_eth3d.evaluate import (
    DEFAULT_BEAM_DIVERGENCE_HALFANGLE_DEG,
    DEFAULT_BEAM_START_RADIUS_METERS,
    DEFAULT_VOXEL_SIZE,
)
from eval_eth3d.voxels import voxel_size_inverse

ROOM = (np.array([0.0, 0.0, 0.0]), np.array([30.0, 20.0, 6.0]))
BOXES = [
    (np.array([5.0, 4.0, 0.0]), np.array([8.0, 7.0, 2.5])),
    (np.array([18.0, 12.0, 0.0]), np.array([20.0, 16.0, 4.0])),
    (np.array([12.0, 2.0, 0.0]), np.array([13.0, 3.0, 6.0])),
]
STATIONS = [
    ((4.0, 15.0, 1.6), 0.3),
    ((25.0, 5.0, 1.5), 1.9),
    ((15.0, 10.0, 1.7), -2.2),
    ((9.0, 9.0, 1.4), 3.0),
]
TOLERANCES = (0.01, 0.02, 0.05)


def yaw_pitch(yaw: float, pitch: float = 0.02) -> np.ndarray:
    """A scanner orientation: a small tilt, then a turn about the vertical."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    return np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])


def cast(origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Distance along each ray from inside the room to the first wall or box face."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / directions
        to_low, to_high = (ROOM[0] - origin) * inverse, (ROOM[1] - origin) * inverse
        distance = np.maximum(to_low, to_high).min(axis=1)
        for low, high in BOXES:
            t1, t2 = (low - origin) * inverse, (high - origin) * inverse
            enter, leave = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
            hit = (enter > 0) & (leave >= enter)
            distance = np.where(hit & (enter < distance), enter, distance)
    return distance


def make_scene(folder: Path, num_scan_points: int, num_reconstruction: int, seed: int = 0) -> dict:
    """Write scan<k>.ply (scanner frames), scan_alignment.mlp and reconstruction.ply; returns their paths."""
    rng = np.random.default_rng(seed)
    per_station = num_scan_points // len(STATIONS)
    num_azimuth = int(round(math.sqrt(per_station * 1.25)))
    num_inclination = per_station // num_azimuth
    azimuth, inclination = np.meshgrid(
        np.linspace(-math.pi, math.pi, num_azimuth, endpoint=False),
        np.linspace(0.05 * math.pi, 0.83 * math.pi, num_inclination),
    )
    local_directions = np.stack(
        [np.sin(inclination) * np.cos(azimuth), np.sin(inclination) * np.sin(azimuth), np.cos(inclination)],
        axis=-1,
    ).reshape(-1, 3)
    meshes, samples = [], []
    for k, (position, yaw) in enumerate(STATIONS, start=1):
        rotation, origin = yaw_pitch(yaw), np.array(position)
        distance = cast(origin, local_directions @ rotation.T)
        distance += rng.normal(0, 0.002, len(distance))
        local = local_directions * distance[:, None]
        write_ply(folder / f"scan{k}.ply", local.astype(np.float32))
        chosen = rng.choice(len(local), num_reconstruction // len(STATIONS), replace=False)
        samples.append(local[chosen] @ rotation.T + origin)
        matrix = np.eye(4)
        matrix[:3, :3], matrix[:3, 3] = rotation, origin
        rows = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in matrix)
        meshes.append(
            f'  <MLMesh label="scan{k}" filename="scan{k}.ply">\n   <MLMatrix44>\n{rows}\n</MLMatrix44>\n'
            f"  </MLMesh>\n"
        )
    (folder / "scan_alignment.mlp").write_text(
        "<!DOCTYPE MeshLabDocument>\n<MeshLabProject>\n <MeshGroup>\n"
        + "".join(meshes)
        + " </MeshGroup>\n</MeshLabProject>\n"
    )
    reconstruction = np.concatenate(samples) + rng.normal(0, 0.01, (len(STATIONS) * len(samples[0]), 3))
    outliers = rng.random(len(reconstruction)) < 0.1
    reconstruction[outliers] = rng.uniform(ROOM[0], ROOM[1], (int(outliers.sum()), 3))
    write_ply(
        folder / "reconstruction.ply",
        reconstruction.astype(np.float32),
        np.full((len(reconstruction), 3), 128, np.uint8),
    )
    return {
        "mlp": str(folder / "scan_alignment.mlp"),
        "reconstruction": str(folder / "reconstruction.ply"),
        "scan_points": len(STATIONS) * len(local_directions),
        "reconstruction_points": len(reconstruction),
    }


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def measure(reconstruction_path: str, mlp_path: str) -> dict:
    """Run in a fresh process: time and peak RSS of each phase of the evaluation."""
    phases = [{"phase": "python + imports", "seconds": 0.0, "peak_rss_mib": peak_rss_mib()}]
    started = time.perf_counter()

    def phase(name: str, begin: float) -> None:
        phases.append({"phase": name, "seconds": time.perf_counter() - begin, "peak_rss_mib": peak_rss_mib()})

    begin = time.perf_counter()
    reconstruction = load_reconstruction(reconstruction_path)
    scans = load_scans(mlp_path)
    phase("load PLYs + .mlp", begin)
    tolerances = np.array(TOLERANCES, np.float32)
    voxel_size_inv = voxel_size_inverse(DEFAULT_VOXEL_SIZE)
    begin = time.perf_counter()
    completeness = compute_completeness(reconstruction, scans, tolerances, voxel_size_inv)
    phase("completeness", begin)
    begin = time.perf_counter()
    tan_divergence = math.tan(math.pi / 180.0 * DEFAULT_BEAM_DIVERGENCE_HALFANGLE_DEG)
    accuracy = compute_accuracy(
        reconstruction,
        scans,
        tolerances,
        voxel_size_inv,
        np.float32(DEFAULT_BEAM_START_RADIUS_METERS),
        np.float32(tan_divergence),
    )
    phase("accuracy", begin)
    phase("total", started)
    return {
        "phases": phases,
        "tolerances": list(TOLERANCES),
        "completenesses": completeness.completeness.tolist(),
        "accuracies": accuracy.accuracy.tolist(),
        "f1_scores": f1_scores(accuracy.accuracy, completeness.completeness).tolist(),
        "completeness_cells": completeness.num_cells,
        "accurate_points": accuracy.num_accurate.tolist(),
        "inaccurate_points": accuracy.num_inaccurate.tolist(),
    }


def main(output: Path, num_scan_points: int, num_reconstruction: int, workdir: Path | None) -> dict:
    # Each step in its own fresh process: a forked child starts with its parent's peak RSS, so the
    # parent must stay small for the evaluator's peak to be its own.
    spawn = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(dir=workdir) as folder:
        begin = time.perf_counter()
        with ProcessPoolExecutor(1, mp_context=spawn) as pool:
            scene = pool.submit(make_scene, Path(folder), num_scan_points, num_reconstruction).result()
        scene["generate_seconds"] = time.perf_counter() - begin
        with ProcessPoolExecutor(1, mp_context=spawn) as pool:
            record = pool.submit(measure, scene["reconstruction"], scene["mlp"]).result()
    record["scene"] = {
        key: scene[key] for key in ("scan_points", "reconstruction_points", "generate_seconds")
    }
    record["cpus"] = os.cpu_count()
    print(f"{'phase':<20}{'seconds':>10}{'peak RSS MiB':>15}")
    for row in record["phases"]:
        print(f"{row['phase']:<20}{row['seconds']:>10.2f}{row['peak_rss_mib']:>15.0f}")
    for name in ("completenesses", "accuracies", "f1_scores"):
        print(f"{name:<20}" + " ".join(f"{v:.4f}" for v in record[name]))
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(record, indent=2) + "\n")
    return record


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument(
        "--output",
        type=Path,
        default=Path("outputs/bench_eval_eth3d.json"),
        help="where to write the JSON record",
    )
    parser.add_argument(
        "--scan_points", type=int, default=20_000_000, help="total scan points over 4 stations"
    )
    parser.add_argument("--reconstruction_points", type=int, default=200_000, help="reconstruction points")
    parser.add_argument(
        "--workdir",
        type=Path,
        default=None,
        help="folder for the temporary scene files (~250 MB at the default size)",
    )
    args = parser.parse_args()
    main(args.output, args.scan_points, args.reconstruction_points, args.workdir)
