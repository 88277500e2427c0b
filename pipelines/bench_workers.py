"""Refinement throughput on a local Dask cluster (not a test): one process, then 1 and 2 workers (one torch
thread each) on the same generated database, in one run; the ratio of 2 workers to 1, and whether the
keypoints match (the same bytes on 1 and 2 workers, within 1e-4 px of one process).

    python pipelines/bench_workers.py [--images 60] [--shard-size 5000] [--repeats 1] \
        [--work /tmp/bench_workers] [--json bench_workers.json]

The database is ``bench_scale``'s (points seen by 2-10 images along a sequence, 1 % wrong matches, 6-column
keypoints at random places); every image is a hard link of one photo (scikit-image's astronaut at 640 x
480), so the network sees real texture and the disk stays small. Each side refines with the default options
and ``--threads 1``; the cluster is started before its run (its start is reported, not counted) and the
refinement's seconds are the client's wait for all shards (``report.seconds["cluster"]``), against the
decoding and inference seconds of one process. Throughput is track keypoints per second.

The machine may be shared: the 1-minute load average is sampled every second during each run, and each
worker's CPU seconds are read before and after, so that a ratio below 2 can be told apart from cores that
were busy with other work (``cpu_share``: the workers' CPU seconds per wall second of the run; for one
process, its own over the whole run) and throughput per CPU second compared. With ``--repeats`` above 1
the sides alternate, and each repeat's 2-to-1 ratio is kept beside the fastest runs' ratio: on a machine
whose speed varies from run to run, the fastest of a few runs can pair a lucky run with an unlucky one.
The workers' CPU seconds per keypoint, 1 worker against 2 (``cpu_1_to_2_workers``), say whether the two
sides did the same work: about 1 when they did.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from bench_scale import HEIGHT, WIDTH, cpu_name, generate_database, image_name

from xrefine_sfm.refinement.engine import refine_database

SIDES = {"one process": None, "1 worker": 1, "2 workers": 2}


def make_images(folder: Path, num_images: int) -> None:
    """One 640 x 480 photo, hard-linked under every image name of the database."""
    from skimage.data import astronaut

    folder.mkdir(parents=True, exist_ok=True)
    source = folder / image_name(0)
    cv2.imwrite(str(source), cv2.resize(astronaut()[:, :, ::-1], (WIDTH, HEIGHT)))
    for i in range(1, num_images):
        (folder / image_name(i)).unlink(missing_ok=True)
        os.link(source, folder / image_name(i))


class LoadSampler:
    """The 1-minute load average, sampled every second while it runs."""

    def __init__(self):
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            self.samples.append(os.getloadavg()[0])

    def __enter__(self) -> LoadSampler:
        self.samples.append(os.getloadavg()[0])
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def _cpu_seconds() -> float:
    return time.process_time()


def refine_side(database: Path, images: Path, output: Path, workers: int | None, shard_size: int) -> dict:
    """One refinement: seconds of the refinement proper, the load average, the workers' CPU share."""
    import distributed

    from xrefine_sfm.refinement.dask_runner import start_local_cluster

    output.unlink(missing_ok=True)
    if workers is None:
        before = time.process_time()
        with LoadSampler() as load:
            report = refine_database(database, images, output, threads=1, quiet=True)
        seconds = report.seconds["decode_patches"] + report.seconds["inference"]
        used = time.process_time() - before  # the whole run's: reading and writing too
        wall = sum(report.seconds.values())
        return _row(report, seconds, load, used, cpu_share=used / wall, start=None)
    started = time.perf_counter()
    with (
        start_local_cluster(workers) as cluster,
        distributed.Client(cluster) as client,
    ):
        start = time.perf_counter() - started
        before = client.run(_cpu_seconds)
        client_before = time.process_time()  # this process: the client and the local cluster's scheduler
        with LoadSampler() as load:
            report = refine_database(
                database,
                images,
                output,
                threads=1,
                quiet=True,
                dask_scheduler=cluster.scheduler_address,
                shard_size=shard_size,
            )
        client_used = time.process_time() - client_before  # the whole run's: reading and writing too
        after = client.run(_cpu_seconds)
    seconds = report.seconds["cluster"]
    used = sum(after[w] - before[w] for w in before)
    return {
        **_row(report, seconds, load, used, cpu_share=used / seconds, start=start),
        "client_cpu_seconds": client_used,
    }


def _row(
    report, seconds: float, load: LoadSampler, cpu_seconds: float, cpu_share: float, start: float | None
) -> dict:
    return {
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "keypoints_per_second": report.keypoints_in_tracks / seconds,
        "keypoints_per_cpu_second": report.keypoints_in_tracks / seconds / cpu_share,
        "load_average_mean": float(np.mean(load.samples)),
        "load_average_max": float(np.max(load.samples)),
        "cpu_share": cpu_share,
        "cluster_start_seconds": start,
        "cluster": report.cluster,
        "keypoints_in_tracks": report.keypoints_in_tracks,
        "keypoints_refined": report.keypoints_refined,
    }


def read_keypoints(path: Path) -> dict[int, np.ndarray]:
    with pycolmap.Database.open(path) as db:
        return {im.image_id: db.read_keypoints(im.image_id) for im in db.read_all_images()}


def compare(outputs: dict[str, Path]) -> dict:
    """Max |difference| (px) of each cluster side to one process, and whether 1 and 2 workers agree bytewise."""
    kps = {side: read_keypoints(path) for side, path in outputs.items()}
    one = kps["one process"]

    def max_diff(other: dict) -> float:
        return max(float(np.abs(other[i][:, :2].astype(np.float64) - one[i][:, :2]).max()) for i in one)

    return {
        "max_diff_px": {side: max_diff(kps[side]) for side in kps if side != "one process"},
        "workers_identical": all(kps["1 worker"][i].tobytes() == kps["2 workers"][i].tobytes() for i in one),
    }


def main(num_images: int, shard_size: int, repeats: int, work: Path, json_path: Path | None) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    database, images = work / "workers.db", work / "images"
    database.unlink(missing_ok=True)
    workload = generate_database(database, num_images)
    make_images(images, num_images)
    runs: dict[str, list[dict]] = {side: [] for side in SIDES}
    outputs = {side: work / f"refined_{i}.db" for i, side in enumerate(SIDES)}
    for _ in range(repeats):  # alternating, so that a busy spell of the shared machine hits every side
        for side, workers in SIDES.items():
            runs[side].append(refine_side(database, images, outputs[side], workers, shard_size))
            print(f"{side}: {runs[side][-1]['seconds']:.1f} s", flush=True)
    rows = {side: min(measured, key=lambda m: m["seconds"]) for side, measured in runs.items()}
    for side, measured in runs.items():
        rows[side]["all_seconds"] = [m["seconds"] for m in measured]
        rows[side]["all_cpu_seconds"] = [m["cpu_seconds"] for m in measured]
    # The same repeat's 1 and 2 workers ran back to back, on the same shards.
    per_repeat = [one["seconds"] / two["seconds"] for one, two in zip(runs["1 worker"], runs["2 workers"])]
    cpu = [one["cpu_seconds"] / two["cpu_seconds"] for one, two in zip(runs["1 worker"], runs["2 workers"])]
    result = {
        "cpu": cpu_name(),
        "command": " ".join(sys.argv),
        "workload": workload,
        "shard_size": shard_size,
        "repeats": repeats,
        "sides": rows,
        "ratio_2_to_1_workers": rows["2 workers"]["keypoints_per_second"]
        / rows["1 worker"]["keypoints_per_second"],
        "ratio_2_to_1_workers_per_repeat": per_repeat,
        "ratio_2_to_1_workers_median": statistics.median(per_repeat),
        "cpu_1_to_2_workers_per_repeat": cpu,
        "cpu_1_to_2_workers_median": statistics.median(cpu),
        "ratio_1_worker_to_one_process": rows["1 worker"]["keypoints_per_second"]
        / rows["one process"]["keypoints_per_second"],
        **compare(outputs),
    }
    print_table(result)
    if json_path is not None:
        json_path.write_text(json.dumps(result, indent=2) + "\n")
    return result


def print_table(result: dict) -> None:
    kps = result["sides"]["one process"]["keypoints_in_tracks"]
    print(f"{kps} track keypoints, shards of {result['shard_size']}, {result['cpu']}")
    print(
        f"{'side':<12} {'s':>7} {'kp/s':>7} {'load mean':>9} {'load max':>8} {'CPU share':>9} {'kp/CPU s':>9} "
        f"{'max diff px':>11}"
    )
    for side, row in result["sides"].items():
        diff = result["max_diff_px"].get(side)
        print(
            f"{side:<12} {row['seconds']:>7.1f} {row['keypoints_per_second']:>7.0f} "
            f"{row['load_average_mean']:>9.2f} {row['load_average_max']:>8.2f} {row['cpu_share']:>9.2f} {row['keypoints_per_cpu_second']:>9.0f} "
            f"{'' if diff is None else f'{diff:.2e}':>11}"
        )
    for side, row in result["sides"].items():
        runs = ", ".join(
            f"{s:.1f} s ({c:.1f} CPU s)" for s, c in zip(row["all_seconds"], row["all_cpu_seconds"])
        )
        print(f"{side}: every run {runs}")
    print(
        "2 workers / 1 worker in each repeat: "
        + ", ".join(f"{r:.2f}x" for r in result["ratio_2_to_1_workers_per_repeat"])
        + f" (median {result['ratio_2_to_1_workers_median']:.2f}x); the workers' CPU seconds, 1 worker / 2: "
        + ", ".join(f"{r:.2f}" for r in result["cpu_1_to_2_workers_per_repeat"])
    )
    print(
        f"2 workers / 1 worker (fastest runs): {result['ratio_2_to_1_workers']:.2f}x; 1 worker / one process: "
        f"{result['ratio_1_worker_to_one_process']:.2f}x; 1 and 2 workers identical: {result['workers_identical']}"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--images", type=int, default=60, help="images of the generated database")
    parser.add_argument("--shard-size", type=int, default=5000, help="track keypoints per shard")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each side (the fastest counts)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_workers"), help="scratch folder")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    main(args.images, args.shard_size, args.repeats, args.work, args.json)
