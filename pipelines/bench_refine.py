"""Benchmark of `xrefine-sfm refine` on synthetic databases (not a test): prints a table, writes JSON.

1. Time per refined keypoint for track lengths 2..64 at a fixed number of track keypoints: flat = linear.
2. Peak RSS of whole runs from a small to a large job (each in its own process), images on disk.
3. Throughput without image decoding, next to the network alone (``refine_tracks`` on random patches).
   ``--fusion 1,2``: sections 1 and 2 for each ``refine --fusion K``, times as ratios to K = 1 (the default)
   in the same run.
4. Thread settings on an idle machine and under load (busy processes this benchmark starts, one per core):
   OpenMP's own wait policy against the passive one the package sets, with torch's thread count and with one
   thread; each run in its own process, times as ratios to one thread under the same load.

    python pipelines/bench_refine.py --weights xrefine_small_general_adjust_only_second_keypoint.pth \
        [--work /tmp/bench_refine] [--sizes 100000,2000000] [--sections 1,2,4] [--json bench_refine.json]

The databases hold random keypoints on random-texture JPEGs: the refined positions mean nothing, the work
done (decoding, patches, tracks, network, writing) is that of a real job.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from xrefine_sfm.colmap.database import create_database
from xrefine_sfm.network.inference import InferenceOptions, refine_tracks
from xrefine_sfm.network.weights import load_weights
from xrefine_sfm.refinement.engine import RefineOptions, refine_database

WIDTH, HEIGHT = 640, 480
LENGTHS = (2, 4, 8, 16, 32, 64)
SCALING_KEYPOINTS = 262144  # track keypoints of every run of the track-length sweep (~5 s a run)
SCALING_REPEATS = 3  # runs per track length; the fastest counts (the machine is shared)
MEMORY_TRACK_LENGTH = 8


def make_images(folder: Path, count: int, seed: int = 0) -> list[str]:
    """Random smooth-texture JPEGs (reused when already there)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    names = [f"img_{k:04d}.jpg" for k in range(count)]
    for name in names:
        if not (folder / name).exists():
            noise = rng.integers(0, 256, (HEIGHT // 4, WIDTH // 4, 3), dtype=np.uint8)
            image = cv2.resize(noise, (WIDTH, HEIGHT), interpolation=cv2.INTER_CUBIC)
            cv2.imwrite(str(folder / name), image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    return names


def make_database(
    path: Path, names: list[str], keypoints_per_image: int, track_length: int, seed: int = 0
) -> None:
    """Every keypoint in a track of ``track_length`` consecutive images, matched to the next two members
    (as a sequence would be)."""
    rng = np.random.default_rng(seed)
    num_images = len(names)
    tracks_per_start = keypoints_per_image // track_length
    start = np.repeat(np.arange(num_images), tracks_per_start)
    image = (start[:, None] + np.arange(track_length)) % num_images  # [T, L] image index of each member
    order = np.argsort(image.ravel(), kind="stable")
    counts = np.bincount(image.ravel(), minlength=num_images)
    index = np.empty(image.size, np.int64)
    index[order] = np.arange(image.size) - np.repeat(np.cumsum(counts) - counts, counts)
    index = index.reshape(image.shape)
    keypoints = {
        i + 1: rng.uniform((6, 6), (WIDTH - 6, HEIGHT - 6), (counts[i], 2)).astype(np.float32)
        for i in range(num_images)
    }
    edges = []
    for gap in (1, 2):
        for a in range(track_length - gap):
            ia, ib, ka, kb = image[:, a], image[:, a + gap], index[:, a], index[:, a + gap]
            swap = ia > ib  # COLMAP stores a pair once, lower image id first
            edges.append(
                np.c_[
                    np.where(swap, ib, ia),
                    np.where(swap, ia, ib),
                    np.where(swap, kb, ka),
                    np.where(swap, ka, kb),
                ]
            )
    edges = np.concatenate(edges)
    edges = edges[np.lexsort((edges[:, 1], edges[:, 0]))]
    starts = np.flatnonzero(np.r_[True, np.any(edges[1:, :2] != edges[:-1, :2], axis=1)])
    verified = {(int(e[0, 0]) + 1, int(e[0, 1]) + 1): e[:, 2:] for e in np.split(edges, starts[1:])}
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.SIMPLE_RADIAL, 600.0, WIDTH, HEIGHT
    )
    path.unlink(missing_ok=True)
    create_database(
        path, [camera], [(i + 1, names[i], 1) for i in range(num_images)], keypoints, verified=verified
    )


def network_throughput(
    model, track_length: int, options: InferenceOptions, members: int = 16384, repeats: int = 3
) -> float:
    """Refined keypoints per second of ``refine_tracks`` alone on random uint8 patches (best of ``repeats``)."""
    rng = np.random.default_rng(0)
    num_tracks = members // (track_length - 1)
    refs = rng.integers(0, 256, (num_tracks, 3, 11, 11), dtype=np.uint8)
    patches = rng.integers(0, 256, (num_tracks * (track_length - 1), 3, 11, 11), dtype=np.uint8)
    track = np.repeat(np.arange(num_tracks), track_length - 1)
    refine_tracks(model, refs, patches[:2048], track[:2048], options)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        refine_tracks(model, refs, patches, track, options)
        best = min(best, time.perf_counter() - start)
    return len(track) / best


def child(
    database: Path, images: Path, weights: str, output: Path, threads: int | None, fusion: int = 1
) -> None:
    """One refinement in this process; prints the report and the peak RSS as JSON."""
    model = load_weights(weights)
    baseline = peak_rss_mb()
    report = refine_database(database, images, output, options(threads, fusion), model)
    print(json.dumps({"report": asdict(report), "peak_rss_mb": peak_rss_mb(), "baseline_rss_mb": baseline}))


def peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def options(threads: int | None, fusion: int = 1) -> RefineOptions:
    return RefineOptions(quiet=True, fusion=fusion, inference=InferenceOptions(threads=threads))


def run_child(
    database: Path, images: Path, weights: str, threads: int | None, env: dict | None = None, fusion: int = 1
) -> dict:
    output = database.with_name(database.stem + "_refined.db")
    output.unlink(missing_ok=True)
    result = subprocess.run(
        [
            sys.executable,
            __file__,
            "--child",
            str(database),
            str(images),
            weights,
            str(output),
            str(threads or 0),
            str(fusion),
        ],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, **(env or {})},
    )
    return json.loads(result.stdout.strip().splitlines()[-1])


# (label, OMP_WAIT_POLICY, --threads). An empty OMP_WAIT_POLICY is ignored by libgomp: its own default, which
# spins for a while before sleeping (what every run had before the package set PASSIVE).
THREAD_SETTINGS = (
    ("OpenMP default, torch's threads", "", None),
    ("passive, torch's threads (default)", "PASSIVE", None),
    ("passive, --threads 1", "PASSIVE", 1),
)


def thread_settings(database: Path, images: Path, weights: str, repeats: int = 2) -> list[dict]:
    """Section 4: total time of each THREAD_SETTINGS run, idle and with one busy process per core."""
    rows = []
    for load in (0, os.cpu_count() or 1):
        busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(load)]
        try:
            for label, policy, threads in THREAD_SETTINGS:
                runs = [
                    run_child(database, images, weights, threads, {"OMP_WAIT_POLICY": policy})
                    for _ in range(repeats)
                ]
                seconds = min(sum(r["report"]["seconds"].values()) for r in runs)
                rows.append(
                    {
                        "busy_processes": load,
                        "setting": label,
                        "omp_wait_policy": policy,
                        "threads": threads,
                        "total_s": seconds,
                    }
                )
        finally:
            for process in busy:
                process.kill()
                process.wait()
        one_thread = rows[-1]["total_s"]
        for row in rows[-len(THREAD_SETTINGS) :]:
            row["ratio_to_one_thread"] = row["total_s"] / one_thread
    return rows


def per_keypoint(report: dict) -> dict:
    """Times per refined keypoint (members) and per track keypoint (members + references)."""
    seconds, refined, tracked = report["seconds"], report["keypoints_refined"], report["keypoints_in_tracks"]
    total = sum(seconds.values())
    return {
        "refined": refined,
        "track_keypoints": tracked,
        "total_s": total,
        "us_per_kp": 1e6 * total / refined,
        "us_per_track_kp": 1e6 * total / tracked,
        "inference_us_per_kp": 1e6 * seconds["inference"] / refined,
        "kp_per_s_without_decoding": refined / (total - seconds["decode_patches"]),
    }


def main(
    weights: str,
    work: Path,
    sizes: list[int],
    lengths: list[int],
    threads: int | None,
    json_path: Path | None,
    sections: set[int] = frozenset({1, 2, 4}),
    update_docs: bool = False,
    fusions: tuple[int, ...] = (1,),
) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    model = load_weights(weights)
    network = InferenceOptions(threads=threads)
    results: dict = {
        "load_average_start": os.getloadavg(),
        "cpu_count": os.cpu_count(),
        "threads": threads,
        "scaling": [],
        "memory": [],
        "threads_sweep": [],
    }
    names = make_images(work / "images", 400)
    if 1 in sections:
        track_length_sweep(results, model, work, names, lengths, threads, network, fusions)
    if 2 in sections:
        job_size_sweep(results, model, weights, work, names, sizes, threads, network, fusions)
    if 4 in sections:
        print(
            f"\n4. thread settings, {sizes[0]} track keypoints, tracks of {MEMORY_TRACK_LENGTH}, "
            f"{os.cpu_count()} cores (each run in a subprocess, best of 2)"
        )
        db = work / "threads.db"
        make_database(db, names, sizes[0] // len(names), MEMORY_TRACK_LENGTH)
        results["threads_sweep"] = thread_settings(db, work / "images", weights)
        print(f"{'busy':>4} {'setting':<36} {'total s':>8} {'x 1 thread':>10}")
        for row in results["threads_sweep"]:
            print(
                f"{row['busy_processes']:>4} {row['setting']:<36} {row['total_s']:>8.2f} "
                f"{row['ratio_to_one_thread']:>10.2f}"
            )
    results["load_average_end"] = os.getloadavg()
    print(
        f"   load average (1, 5, 15 min) at the start {results['load_average_start']}, "
        f"at the end {results['load_average_end']}"
    )
    if json_path:
        json_path.write_text(json.dumps(results, indent=2) + "\n")
    if update_docs and results["threads_sweep"]:
        import doc_tables  # pipelines/, this script's folder, is on sys.path

        doc_tables.update("refine-threads", results)
    return results


def track_length_sweep(
    results: dict,
    model,
    work: Path,
    names: list[str],
    lengths: list[int],
    threads: int | None,
    network: InferenceOptions,
    fusions: tuple[int, ...] = (1,),
) -> None:
    """Section 1: time per refined keypoint for each track length at a fixed number of track keypoints, for
    each ``--fusion`` K (as a ratio to the first K, on the same database)."""
    print(
        f"1. track-length sweep, {SCALING_KEYPOINTS} track keypoints per run (best of {SCALING_REPEATS}), "
        f"{max(lengths)} images"
    )
    print(
        f"{'length':>6} {'fusion':>6} {'refined':>8} {'total s':>8} {'us/kp':>7} {'us/track kp':>11} "
        f"{'infer us/kp':>11} {'net kp/s':>9} {'x first K':>9}"
    )
    for length in lengths:
        db = work / f"scaling_{length}.db"
        make_database(db, names[: max(lengths)], SCALING_KEYPOINTS // max(lengths), length)
        output = work / f"scaling_{length}_refined.db"
        throughput = network_throughput(model, length, network)
        first = None
        for fusion in fusions:
            reports = []
            for _ in range(SCALING_REPEATS):
                output.unlink(missing_ok=True)
                reports.append(
                    asdict(refine_database(db, work / "images", output, options(threads, fusion), model))
                )
            report = min(reports, key=lambda r: sum(r["seconds"].values()))
            row = {
                "track_length": length,
                "fusion": fusion,
                **per_keypoint(report),
                "network_kp_per_s": throughput,
            }
            first = first or row["us_per_track_kp"]
            row["ratio_to_first_fusion"] = row["us_per_track_kp"] / first
            results["scaling"].append(row)
            print(
                f"{length:>6} {fusion:>6} {row['refined']:>8} {row['total_s']:>8.2f} {row['us_per_kp']:>7.1f} "
                f"{row['us_per_track_kp']:>11.1f} {row['inference_us_per_kp']:>11.1f} "
                f"{row['network_kp_per_s']:>9.0f} {row['ratio_to_first_fusion']:>9.2f}"
            )
    for key in ("us_per_kp", "us_per_track_kp"):
        values = [r[key] for r in results["scaling"] if r["fusion"] == fusions[0]]
        results[f"spread_{key}"] = max(values) / min(values) - 1
        print(f"   spread of {key}: {100 * results[f'spread_{key}']:.0f}% (flat within 25% = linear)")
    print(
        "   (a track of length 2 costs two encoded patches per refined keypoint, longer tracks share the reference)"
    )


def job_size_sweep(
    results: dict,
    model,
    weights: str,
    work: Path,
    names: list[str],
    sizes: list[int],
    threads: int | None,
    network: InferenceOptions,
    fusions: tuple[int, ...] = (1,),
) -> None:
    """Sections 2 and 3: peak memory and throughput from a small to a large job, for each ``--fusion`` K."""
    print(
        f"\n2./3. job size sweep, tracks of {MEMORY_TRACK_LENGTH}, 400 images of {WIDTH}x{HEIGHT} "
        "(each run in a subprocess)"
    )
    print(
        f"{'track kps':>9} {'fusion':>6} {'refined':>8} {'total s':>8} {'peak RSS MB':>11} "
        f"{'kp/s w/o decode':>15} {'net kp/s':>9}"
    )
    throughput = network_throughput(model, MEMORY_TRACK_LENGTH, network)
    for size in sizes:
        db = work / f"memory_{size}.db"
        make_database(db, names, size // len(names), MEMORY_TRACK_LENGTH)
        for fusion in fusions:
            run = run_child(db, work / "images", weights, threads, fusion=fusion)
            row = {
                "fusion": fusion,
                **per_keypoint(run["report"]),
                "peak_rss_mb": run["peak_rss_mb"],
                "baseline_rss_mb": run["baseline_rss_mb"],
                "seconds": run["report"]["seconds"],
                "network_kp_per_s": throughput,
            }
            results["memory"].append(row)
            print(
                f"{row['track_keypoints']:>9} {fusion:>6} {row['refined']:>8} {row['total_s']:>8.1f} "
                f"{row['peak_rss_mb']:>11.0f} {row['kp_per_s_without_decoding']:>15.0f} "
                f"{row['network_kp_per_s']:>9.0f}"
            )
        for leftover in (db, Path(f"{db}-wal"), Path(f"{db}-shm"), db.with_name(db.stem + "_refined.db")):
            leftover.unlink(missing_ok=True)
    for fusion in fusions:
        rows = [r for r in results["memory"] if r["fusion"] == fusion]
        if len(rows) > 1:
            rise = rows[-1]["peak_rss_mb"] - rows[0]["peak_rss_mb"]
            results.setdefault("rss_rise_mb_by_fusion", {})[str(fusion)] = rise
            if fusion == fusions[0]:
                results["rss_rise_mb"] = rise
            print(f"   peak RSS rise, fusion {fusion}: {rise:.0f} MB (target < 1024)")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(
            Path(sys.argv[2]),
            Path(sys.argv[3]),
            sys.argv[4],
            Path(sys.argv[5]),
            int(sys.argv[6]) or None,
            int(sys.argv[7]),
        )
        sys.exit(0)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--weights", required=True, help="official *_adjust_only_second_keypoint.pth or our .pt"
    )
    parser.add_argument(
        "--work", type=Path, default=Path("/tmp/bench_refine"), help="scratch folder (images, dbs)"
    )
    parser.add_argument("--sizes", default="100000,2000000", help="track keypoints of the job-size sweep")
    parser.add_argument("--lengths", default=",".join(map(str, LENGTHS)), help="track lengths of the sweep")
    parser.add_argument("--threads", type=int, help="torch CPU threads (unset: torch's default)")
    parser.add_argument(
        "--fusion",
        default="1",
        help="comma-separated refine --fusion K of sections 1 and 2, the first the baseline of the ratios",
    )
    parser.add_argument(
        "--sections",
        default="1,2,4",
        help="which sections to run: 1 track lengths, 2 job sizes (with 3), 4 thread settings",
    )
    parser.add_argument(
        "--json", type=Path, default=Path("bench_refine.json"), help="where to write the results"
    )
    parser.add_argument(
        "--update-docs",
        action="store_true",
        help="write section 4's table into docs/benchmarks.md (pipelines/doc_tables.py)",
    )
    args = parser.parse_args()
    main(
        args.weights,
        args.work,
        [int(s) for s in args.sizes.split(",")],
        [int(s) for s in args.lengths.split(",")],
        args.threads,
        args.json,
        {int(s) for s in args.sections.split(",")},
        args.update_docs,
        tuple(int(k) for k in args.fusion.split(",")),
    )
