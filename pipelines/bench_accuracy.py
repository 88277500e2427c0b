"""Accuracy benchmark: how close refined track members get to the truth, per reference mode.

On held-out synthetic scenes (exact geometry), for SIFT keypoints, SIFT quantised to the pixel grid,
ground truth + N(0, 1 px) (tracks from SIFT matches) and XFeat keypoints (tracks from XFeat matches): the distance of every non-reference keypoint to the true projection of its
reference's surface point (the reference as the refined database holds it), before refinement, with the
official recipe, with each of our modes, at two working resolutions, and with OpenCV's pyramidal
Lucas-Kanade (towards the reference, same tracks) as a classical baseline. Then the ETH3D-protocol
accuracy/completeness for raw keypoints, the official recipe and our default, for SIFT and XFeat.

    python pipelines/bench_accuracy.py --weights ../shared/reference/weights/xrefine_small_general_adjust_only_second_keypoint.pth
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from xrefine_sfm.colmap.database import open_checked, open_database, read_database, snapshot
from xrefine_sfm.eth3d.benchmark import main as run_eth3d
from xrefine_sfm.eth3d.dataset import Scene
from xrefine_sfm.eth3d.runner import RunConfig, build_matches_database
from xrefine_sfm.network.inference import InferenceOptions
from xrefine_sfm.network.weights import load_weights
from xrefine_sfm.refinement.engine import (
    DEFAULT_REFERENCE_MODE,
    REFERENCE_MODES,
    RefineOptions,
    refine_database,
)
from xrefine_sfm.refinement.tracks import Tracks, edges_from_pairs
from xrefine_sfm.sfm.features import DETECTORS
from xrefine_sfm.synthetic import SceneGroundTruth, generate_scene

HELD_OUT = {"indoor": 9101, "outdoor": 9102}  # seeds used nowhere else
# Where the member keypoints start -> the detector whose matches give the tracks.
STARTS = {"sift": "sift", "sift-quantised": "sift", "gt+N(0,1px)": "sift", "xfeat": "xfeat"}


def read_copy(db: Path, scratch: Path):
    conn = open_checked(db, writable=False)
    copy = scratch / "read_copy.db"
    copy.unlink(missing_ok=True)
    snapshot(conn, copy)
    conn.close()
    return read_database(copy, db)


def engine_tracks(contents) -> Tracks:
    tracks = Tracks.from_edges(*edges_from_pairs(contents.pairs))
    tracks.select_references("degree")
    return tracks


def truth_of_members(
    gt: SceneGroundTruth, names: dict[int, str], tracks: Tracks, keypoints: dict
) -> tuple[np.ndarray, np.ndarray]:
    """True position of each member's reference point in the member's image, and validity."""
    ref = tracks.reference_of_node()
    members = np.flatnonzero(~tracks.is_reference)
    target = np.full((len(members), 2), np.nan)
    pairs = {}
    for n, node in enumerate(members):
        pairs.setdefault((int(tracks.image_id[ref[node]]), int(tracks.image_id[node])), []).append(n)
    for (ri, mi), rows in pairs.items():
        rows = np.array(rows)
        nodes = ref[members[rows]]
        ref_xy = keypoints[ri][tracks.keypoint[nodes], :2].astype(np.float64)
        xy, valid = gt.correspondences(names[ri], ref_xy, names[mi])
        target[rows[valid]] = xy[valid]
    return target, ~np.isnan(target[:, 0])


def member_xy(tracks: Tracks, keypoints: dict) -> np.ndarray:
    members = np.flatnonzero(~tracks.is_reference)
    return np.array([keypoints[tracks.image_id[n]][tracks.keypoint[n], :2] for n in members], np.float64)


def write_start(db: Path, out: Path, start: str, gt: SceneGroundTruth, scratch: Path, rng) -> None:
    """A copy of the matches database whose member keypoints start as ``start`` says."""
    shutil.copyfile(db, out)
    if start in DETECTORS:  # the detector's own keypoints
        return
    contents = read_copy(db, scratch)
    names = {im.image_id: im.name for im in contents.images}
    keypoints = {i: k.copy() for i, k in contents.keypoints.items()}
    if start == "sift-quantised":
        for k in keypoints.values():
            k[:, :2] = np.floor(k[:, :2]) + 0.5
    else:
        tracks = engine_tracks(contents)
        target, valid = truth_of_members(gt, names, tracks, keypoints)
        members = np.flatnonzero(~tracks.is_reference)
        noisy = target + rng.normal(0, 1.0, target.shape)
        for n, node in enumerate(members):
            if valid[n]:
                keypoints[tracks.image_id[node]][tracks.keypoint[node], :2] = noisy[n]
    with open_database(out) as d:
        for i, k in keypoints.items():
            w, h = next((im.width, im.height) for im in contents.images if im.image_id == i)
            k[:, 0] = np.clip(k[:, 0], 0.01, w - 0.01)
            k[:, 1] = np.clip(k[:, 1], 0.01, h - 0.01)
            d.update_keypoints(i, k.astype(np.float32))


def lucas_kanade(scene_dir: Path, tracks: Tracks, names: dict, keypoints: dict) -> np.ndarray:
    """Pyramidal LK (11 px window) from each reference to its member, started at the member's position."""
    ref = tracks.reference_of_node()
    members = np.flatnonzero(~tracks.is_reference)
    out = member_xy(tracks, keypoints)
    images = {}

    def gray(i):
        if i not in images:
            images[i] = cv2.imread(str(scene_dir / "images" / names[i]), cv2.IMREAD_GRAYSCALE)
        return images[i]

    groups = {}
    for n, node in enumerate(members):
        groups.setdefault((int(tracks.image_id[ref[node]]), int(tracks.image_id[node])), []).append(n)
    for (ri, mi), rows in groups.items():
        rows = np.array(rows)
        p0 = np.array([keypoints[ri][tracks.keypoint[ref[members[r]]], :2] for r in rows], np.float32) - 0.5
        p1 = out[rows].astype(np.float32) - 0.5
        p1_new, status, _ = cv2.calcOpticalFlowPyrLK(
            gray(ri),
            gray(mi),
            p0[:, None],
            p1[:, None].copy(),
            winSize=(11, 11),
            maxLevel=2,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        ok = status[:, 0] == 1
        out[rows[ok]] = p1_new[ok, 0] + 0.5
    return out


def stats(err: np.ndarray) -> dict:
    return {
        "median": float(np.median(err)),
        "mean": float(np.mean(err)),
        "p90": float(np.percentile(err, 90)),
        "n": int(len(err)),
    }


def heldout_scenes(output: Path, presets: tuple[str, ...], num_images: int, width: int):
    """(preset, scene folder, ground truth) of each held-out scene under ``output/scenes``, rendered unless
    it is there; ``output`` and its ``scratch`` folder are made first."""
    (output / "scratch").mkdir(parents=True, exist_ok=True)
    for preset in presets:
        scene_dir = output / "scenes" / f"heldout_{preset}"
        if not (scene_dir / "ground_truth" / "scene.json").is_file():
            generate_scene(
                scene_dir,
                preset=preset,
                num_images=num_images,
                width=width,
                seed=HELD_OUT[preset],
                quiet=True,
                overwrite=True,
            )
        yield preset, scene_dir, SceneGroundTruth.load(scene_dir)


def main(
    weights: Path, output: Path, num_images: int, width: int, presets: tuple[str, ...], eth3d: bool = True
) -> dict:
    scratch = output / "scratch"
    model = load_weights(weights)
    rng = np.random.default_rng(0)
    rows = []
    for preset, scene_dir, gt in heldout_scenes(output, presets, num_images, width):
        scene = Scene(scene_dir.name, scene_dir)
        for start, detector in STARTS.items():
            matches_db = output / f"{preset}_{detector}_matches.db"
            if not matches_db.exists():
                build_matches_database(scene, detector, matches_db, RunConfig(quiet=True))
            start_db = output / f"{preset}_{start}.db"
            write_start(matches_db, start_db, start, gt, scratch, rng)
            contents = read_copy(start_db, scratch)
            names = {im.image_id: im.name for im in contents.images}
            tracks = engine_tracks(contents)
            target, valid = truth_of_members(gt, names, tracks, contents.keypoints)
            variants = {"before": member_xy(tracks, contents.keypoints)}
            variants["opencv LK"] = lucas_kanade(scene_dir, tracks, names, contents.keypoints)
            # (mode, max edge, passes, precision): a second pass re-cuts the member patches at the refined
            # positions; the fp32 row shows what the default low-precision encoder (where the CPU has AMX) costs.
            runs = [(m, 1600, 1, "auto") for m in REFERENCE_MODES] + [
                (DEFAULT_REFERENCE_MODE, max(64, width // 2), 1, "auto"),
                (DEFAULT_REFERENCE_MODE, 1600, 2, "auto"),
                (DEFAULT_REFERENCE_MODE, 1600, 1, "fp32"),
            ]
            for mode, max_edge, passes, precision in runs:
                source = start_db
                for p in range(passes):
                    out = output / f"{preset}_{start}_{mode}_{max_edge}_{precision}_pass{p + 1}.db"
                    out.unlink(missing_ok=True)
                    options = RefineOptions(
                        reference_mode=mode,
                        max_edge=max_edge,
                        quiet=True,
                        refine_again=p > 0,
                        inference=InferenceOptions(precision=precision),
                    )
                    refine_database(source, scene_dir / "images", out, options, model)
                    source = out
                refined = read_copy(out, scratch).keypoints
                # The truth follows the reference as the refined database holds it (snap moves it).
                mode_target, mode_valid = truth_of_members(gt, names, tracks, refined)
                label = mode if max_edge >= width else f"{mode} @ max-edge {max_edge}"
                label += f", {passes} passes" if passes > 1 else ""
                label += f", {precision} encoder" if precision != "auto" else ""
                err = np.linalg.norm(member_xy(tracks, refined) - mode_target, axis=1)[mode_valid & valid]
                rows.append({"preset": preset, "start": start, "method": label, **stats(err)})
            for label, xy in variants.items():
                err = np.linalg.norm(xy - target, axis=1)[valid]
                rows.append({"preset": preset, "start": start, "method": label, **stats(err)})
            for r in rows[-(len(runs) + len(variants)) :]:
                print(
                    f"{r['preset']:8s} {r['start']:14s} {r['method']:28s} median {r['median']:.3f}  "
                    f"mean {r['mean']:.3f}  p90 {r['p90']:.3f}  (n={r['n']})",
                    flush=True,
                )
    result = {"weights": str(weights), "rows": rows}
    if eth3d:
        config = RunConfig(
            methods=("none", "xrefine-official", "xrefine"),
            features=("sift", "xfeat"),
            weights=str(weights),
            quiet=True,
        )
        eth_rows, table = run_eth3d(output / "scenes", output / "eth3d", None, config)
        result["eth3d"] = eth_rows
        print(table)
    print(markdown(rows))
    (output / "bench_accuracy.json").write_text(json.dumps(result, indent=2) + "\n")
    (output / "bench_accuracy.md").write_text(markdown(rows))
    return result


def add_scene_arguments(parser: argparse.ArgumentParser, output: Path) -> None:
    """--output (default ``output``), --images, --width, --presets: the held-out scenes (``heldout_scenes``)."""
    parser.add_argument("--output", type=Path, default=output, help="work/result folder")
    parser.add_argument("--images", type=int, default=8, help="images per held-out scene")
    parser.add_argument("--width", type=int, default=960, help="image width of the held-out scenes")
    parser.add_argument("--presets", default="indoor,outdoor", help="comma-separated scene presets")


def markdown(rows: list[dict]) -> str:
    lines = ["| scene | start | method | median px | mean px | p90 px | n |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['preset']} | {r['start']} | {r['method']} | {r['median']:.3f} | {r['mean']:.3f} | "
            f"{r['p90']:.3f} | {r['n']} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, required=True, help="second-only weights to evaluate")
    add_scene_arguments(parser, Path("outputs/bench_accuracy"))
    parser.add_argument("--no-eth3d", action="store_true", help="skip the ETH3D-protocol table")
    args = parser.parse_args()
    main(
        args.weights, args.output, args.images, args.width, tuple(args.presets.split(",")), not args.no_eth3d
    )
