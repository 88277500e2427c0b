"""What a cluster run adds to the client (not a test): planning the shards and cutting each one out, on a
generated database of ``--images`` images (``bench_scale``'s generator), against building the tracks.

    python pipelines/bench_shard_plan.py [--images 10000] [--shard-size 100000] [--work /tmp/bench_plan] \
        [--json bench_shard_plan.json]

The tracks are built as ``refine`` builds them (the streamed reader, references chosen), then
``plan_shards`` runs and every shard is cut by ``shard_work`` (what the client does before it submits it,
reading the shard's keypoints from the database), one after the other and let go, as in a run. Reported:
seconds of each step, peak RSS before and after planning (``ru_maxrss``), the shards and the decodes per
image. No network runs, so the images are empty files.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

from bench_scale import cpu_name, generate_database, make_images

from xrefine_sfm.refinement.engine import _read_tracks
from xrefine_sfm.refinement.refine_options import RefineOptions
from xrefine_sfm.refinement.report import RefinementReport
from xrefine_sfm.refinement.run_context import RunContext
from xrefine_sfm.refinement.shards import plan_shards, shard_work


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def main(num_images: int, shard_size: int, work: Path, json_path: Path | None) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    database, images = work / f"plan_{num_images}.db", work / f"images_{num_images}"
    database.unlink(missing_ok=True)
    workload = generate_database(database, num_images)
    make_images(images, num_images)
    options = RefineOptions(quiet=True, dry_run=True)
    report = RefinementReport(str(database), None, str(images), {}, None, "cpu", "fp32")
    started = time.perf_counter()
    contents, by_id, tracks, scales = _read_tracks(database, database, images, options, report)
    tracks_seconds = time.perf_counter() - started
    rss_tracks = peak_rss_mb()
    started = time.perf_counter()
    plan = plan_shards(tracks, shard_size)
    plan_seconds = time.perf_counter() - started
    run = RunContext(tracks, contents, by_id, images, scales, None, options, report)
    started = time.perf_counter()
    for index in range(len(plan)):
        shard_work(run, plan, index)
    cut_seconds = time.perf_counter() - started
    result = {
        "cpu": cpu_name(),
        "command": " ".join(sys.argv),
        "workload": workload,
        "keypoints_in_tracks": len(tracks),
        "shard_size": shard_size,
        "shards": len(plan),
        "decodes_per_image": plan.decodes_per_image,
        "read_and_tracks_seconds": tracks_seconds,
        "plan_seconds": plan_seconds,
        "cut_seconds": cut_seconds,
        "peak_rss_mb_after_tracks": rss_tracks,
        "peak_rss_mb_after_plan_and_cut": peak_rss_mb(),
    }
    print(json.dumps(result, indent=2))
    if json_path is not None:
        json_path.write_text(json.dumps(result, indent=2) + "\n")
    database.unlink()
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--images", type=int, default=10000, help="images of the generated database")
    parser.add_argument("--shard-size", type=int, default=100_000, help="track keypoints per shard")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_plan"), help="scratch folder")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    main(args.images, args.shard_size, args.work, args.json)
