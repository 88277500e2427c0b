"""Fused track solve (``--fusion K``) against single-reference refinement, same run, same weights.

On the held-out synthetic scenes of ``bench_accuracy.py`` (exact geometry), per start (SIFT as detected,
ground truth + N(0, 1 px) for the members) and per K: the track consistency error, |x_j - truth_ij(x_i)|
over every ordered pair of keypoints (i, j) of a track (no keypoint is privileged, as a fused track has no
fixed reference), overall and by track length (2, 3, 4 or more), the member-to-reference error of ``bench_accuracy.py`` (each member against the true
projection of its degree reference as the refined database holds it) and the refinement time per track
keypoint (network and solve, then with image decoding and patch cutting) as ratios to K = 1 in one pass
(today's default, with its checks), one torch thread; each K also with ``--passes 2`` (the patches re-cut
at the refined positions, where the network works near zero offset).

    python pipelines/bench_fusion.py --weights xrefine_small_second --presets indoor
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from bench_accuracy import (
    add_scene_arguments,
    engine_tracks,
    heldout_scenes,
    member_xy,
    read_copy,
    stats,
    truth_of_members,
    write_start,
)

from xrefine_sfm.eth3d.dataset import Scene
from xrefine_sfm.eth3d.runner import RunConfig, build_matches_database
from xrefine_sfm.network.weights import load_weights
from xrefine_sfm.refinement.engine import RefineOptions, refine_database
from xrefine_sfm.refinement.tracks import Tracks
from xrefine_sfm.synthetic import SceneGroundTruth

STARTS = ("sift", "gt+N(0,1px)")
NETWORK = ("inference", "fusion_solve")
LONG_TRACK = 4  # tracks this long or longer are one row of the breakdown by track length  # the network and the solve; decoding and cutting come on top


def pair_errors(
    gt: SceneGroundTruth, names: dict[int, str], tracks: Tracks, keypoints: dict
) -> tuple[np.ndarray, np.ndarray]:
    """|x_j - truth_ij(x_i)| for every ordered pair of nodes (i, j) of a track, where the truth is valid, and
    the length of each pair's track."""
    xy = np.array([keypoints[i][k, :2] for i, k in zip(tracks.image_id, tracks.keypoint)], np.float64)
    src, dst = [], []
    for t in range(tracks.num_tracks):
        nodes = np.arange(tracks.offsets[t], tracks.offsets[t + 1])
        a, b = np.meshgrid(nodes, nodes, indexing="ij")
        keep = a != b
        src.append(a[keep])
        dst.append(b[keep])
    src, dst = np.concatenate(src), np.concatenate(dst)
    errors = np.full(len(src), np.nan)
    pair = tracks.image_id[src] * (tracks.image_id.max() + 1) + tracks.image_id[dst]
    for key in np.unique(pair).tolist():
        rows = np.flatnonzero(pair == key)
        i, j = int(tracks.image_id[src[rows[0]]]), int(tracks.image_id[dst[rows[0]]])
        target, valid = gt.correspondences(names[i], xy[src[rows]], names[j])
        errors[rows[valid]] = np.linalg.norm(xy[dst[rows[valid]]] - target[valid], axis=1)
    valid = ~np.isnan(errors)
    return errors[valid], tracks.lengths[tracks.track[src[valid]]]


def by_length(errors: np.ndarray, lengths: np.ndarray) -> dict[str, dict]:
    """``stats`` of the pair errors of tracks of length 2, 3 and LONG_TRACK or more."""
    groups = {"2": lengths == 2, "3": lengths == 3, f"{LONG_TRACK}+": lengths >= LONG_TRACK}
    return {name: stats(errors[chosen]) for name, chosen in groups.items() if chosen.any()}


def main(
    weights: str,
    output: Path,
    num_images: int,
    width: int,
    presets: tuple[str, ...],
    ks: tuple[int, ...],
    passes_list: tuple[int, ...] = (1,),
):
    scratch = output / "scratch"
    model = load_weights(weights)
    rng = np.random.default_rng(0)
    rows = []
    for preset, scene_dir, gt in heldout_scenes(output, presets, num_images, width):
        matches_db = output / f"{preset}_sift_matches.db"
        if not matches_db.exists():
            build_matches_database(
                Scene(scene_dir.name, scene_dir), "sift", matches_db, RunConfig(quiet=True)
            )
        for start in STARTS:
            start_db = output / f"{preset}_{start}.db"
            write_start(matches_db, start_db, start, gt, scratch, rng)
            contents = read_copy(start_db, scratch)
            names = {im.image_id: im.name for im in contents.images}
            tracks = engine_tracks(contents)
            variants = {"before": (contents.keypoints, None)}
            for passes in passes_list:
                for k in ks:
                    label = f"fusion {k}" + (f", {passes} passes" if passes > 1 else "")
                    out = output / f"{preset}_{start}_fusion{k}_passes{passes}.db"
                    out.unlink(missing_ok=True)
                    options = RefineOptions(fusion=k, passes=passes, quiet=True)
                    report = refine_database(start_db, scene_dir / "images", out, options, model, threads=1)
                    network = sum(report.seconds.get(p, 0.0) for p in NETWORK)
                    seconds = np.array([network, network + report.seconds["decode_patches"]])
                    variants[label] = (
                        read_copy(out, scratch).keypoints,
                        seconds / report.keypoints_in_tracks,
                    )
            baseline = variants.get("fusion 1", (None, None))[1]
            for label, (keypoints, per_keypoint) in variants.items():
                timed = per_keypoint is not None
                target, valid = truth_of_members(gt, names, tracks, keypoints)
                member = np.linalg.norm(member_xy(tracks, keypoints) - target, axis=1)[valid]
                pairs, lengths = pair_errors(gt, names, tracks, keypoints)
                row = {
                    "preset": preset,
                    "start": start,
                    "method": label,
                    "pairs": stats(pairs),
                    "pairs_by_track_length": by_length(pairs, lengths),
                    "members": stats(member),
                    "us_per_keypoint": (1e6 * per_keypoint).tolist() if timed else None,
                    "time_ratio": (per_keypoint / baseline).tolist()
                    if timed and baseline is not None
                    else None,
                }
                rows.append(row)
                print(line(row), flush=True)
    print(markdown(rows))
    (output / "bench_fusion.json").write_text(json.dumps({"weights": weights, "rows": rows}, indent=2) + "\n")
    (output / "bench_fusion.md").write_text(markdown(rows))
    return rows


def line(row: dict) -> str:
    pairs, members = row["pairs"], row["members"]
    us = row["us_per_keypoint"]
    timing = f"network+solve {us[0]:.0f}, with decoding {us[1]:.0f} us/kp" if us else ""
    return (
        f"{row['preset']:8s} {row['start']:12s} {row['method']:9s} pairs {pairs['median']:.3f} / "
        f"{pairs['p90']:.3f}  members {members['median']:.3f} / {members['p90']:.3f}  {timing}"
    )


def markdown(rows: list[dict]) -> str:
    header = ["scene", "start", "method", "pairs median / p90 px", "members median / p90 px"]
    header += ["pairs median / p90 px by track length", "time per keypoint: network + solve / with decoding"]
    table = [header, ["---"] * len(header)]
    for r in rows:
        ratio = " / ".join(f"{x:.2f}x" for x in r["time_ratio"]) if r["time_ratio"] else ""
        errors = [f"{r[kind]['median']:.3f} / {r[kind]['p90']:.3f}" for kind in ("pairs", "members")]
        lengths = ", ".join(
            f"{n}: {e['median']:.3f} / {e['p90']:.3f}" for n, e in r["pairs_by_track_length"].items()
        )
        table.append([r["preset"], r["start"], r["method"], *errors, lengths, ratio])
    return "".join("| " + " | ".join(cells) + " |\n" for cells in table)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--weights", default="xrefine_small_second", help="second-only weights (name or path)"
    )
    add_scene_arguments(parser, Path("outputs/bench_fusion"))
    parser.add_argument("--fusion", default="1,2,3", help="comma-separated K (1 = single reference, first)")
    parser.add_argument("--passes", default="1,2", help="comma-separated --passes of each K (first: 1)")
    args = parser.parse_args()
    main(
        args.weights,
        args.output,
        args.images,
        args.width,
        tuple(args.presets.split(",")),
        tuple(int(k) for k in args.fusion.split(",")),
        tuple(int(p) for p in args.passes.split(",")),
    )
