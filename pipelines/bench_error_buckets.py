"""Diagnosis: where weights differ on rendered ETH3D runs, by how far each match starts from its truth.

The ETH3D table says which weights triangulate better, not where. This reads finished runs of
``bench_weights_eth3d.py`` (or ``xrefine-sfm eth3d``) on synthetic scenes, whose rendered ground truth gives
every keypoint's exact correspondence, and splits two things by the unrefined error:

- **matches**: every verified match of ``matches.db`` (the inlier matches of its two-view geometries) whose
  truth is visible. Its error is |keypoint in the second image - true correspondence of the keypoint in the
  first|, before (``matches.db``) and after each method's refinement (that method's ``database.db``: the same
  matches, moved keypoints: how well the refined pair corresponds). Per bucket of the error before: the median
  after and the share within 1 px.
- **points**: every triangulated point of each method, by the worst unrefined error in its track: the
  match error above over every pair of its observations' raw keypoints (infinite where a truth is hidden:
  "no truth"). Per bucket: the points and the share accurate at each tolerance among the
  observed ones (``eval_eth3d.evaluate`` labels, per point; ETH3D's accuracy first averages over 1 cm cells,
  so a bucket's shares are not the table's accuracies, but the accurate points of all buckets add up to the
  run's ``num_accurate``).

Real ETH3D scenes have no per-pixel truth, so only scenes with ``ground_truth/`` (``xrefine-sfm synth``) work.

    .venv/bin/python pipelines/bench_error_buckets.py --runs outputs/bench_weights_eth3d \\
        --scene-root /tmp/xrefine_eth3d_scenes --features sift --output outputs/error_buckets

Writes ``buckets.json``, ``buckets.md`` and ``buckets.png`` to ``--output``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, always)
import numpy as np
import pycolmap
from tqdm import tqdm

from eval_eth3d.accuracy import PointLabel
from eval_eth3d.evaluate import DEFAULT_TOLERANCES, evaluate
from eval_eth3d.inputs import load_scans
from xrefine_sfm import XRefineError, logger
from xrefine_sfm.colmap.database import open_database
from xrefine_sfm.eth3d.dataset import Scene
from xrefine_sfm.eth3d.report import tolerance_label
from xrefine_sfm.synthetic import SceneGroundTruth

RAW = "none"  # the runner's method folder of the unrefined keypoints (its database is matches.db)


@dataclass
class Pooled:
    """Per-match and per-point arrays of all scenes, concatenated in scene order."""

    before: list[np.ndarray] = field(default_factory=list)
    after: dict[str, list[np.ndarray]] = field(default_factory=dict)
    worst: dict[str, list[np.ndarray]] = field(default_factory=dict)
    labels: dict[str, list[np.ndarray]] = field(default_factory=dict)


def read_keypoints(path: Path) -> dict[int, np.ndarray]:
    """image id -> (N, 2) keypoint positions of a COLMAP database."""
    db = open_database(str(path))
    try:
        return {
            image.image_id: db.read_keypoints(image.image_id)[:, :2].astype(np.float64)
            for image in db.read_all_images()
        }
    finally:
        db.close()


def read_verified_matches(path: Path) -> tuple[dict[int, str], list[tuple[int, int, np.ndarray]]]:
    """Image names and (image1, image2, (M, 2) inlier keypoint indices) of every two-view geometry."""
    db = open_database(str(path))
    try:
        names = {image.image_id: image.name for image in db.read_all_images()}
        pairs = []
        for pair_id, geometry in zip(*db.read_two_view_geometries()):
            matches = np.asarray(geometry.inlier_matches)
            if len(matches):
                pairs.append((*pycolmap.pair_id_to_image_pair(pair_id), matches))
        return names, pairs
    finally:
        db.close()


def match_errors(
    truth: SceneGroundTruth, names: dict[int, str], pairs: list, keypoints: dict[int, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Per match: |second-image keypoint - true correspondence of the first-image keypoint| (inf where that
    truth is hidden) and whether it is visible. With refined keypoints both ends may have moved (towards the
    track's reference), so this is how well the refined pair corresponds."""
    errors, valid = [], []
    for image1, image2, matches in pairs:
        target, ok = truth.correspondences(names[image1], keypoints[image1][matches[:, 0]], names[image2])
        errors.append(
            np.where(
                ok, np.linalg.norm(np.nan_to_num(target) - keypoints[image2][matches[:, 1]], axis=1), np.inf
            )
        )
        valid.append(ok)
    if not errors:
        return np.zeros(0), np.zeros(0, bool)
    return np.concatenate(errors), np.concatenate(valid)


def track_worst_errors(
    truth: SceneGroundTruth,
    names: dict[int, str],
    raw: dict[int, np.ndarray],
    tracks: list[list[tuple[int, int]]],
) -> np.ndarray:
    """Per track of (image id, keypoint index) observations: the largest unrefined match error over all pairs
    of them (from the one in the lower image id to the other; inf where a truth is hidden). Order-free, and
    the same error as the match table's. Batched by image pair: ray casting dominates."""
    rows: dict[tuple[int, int], list[tuple[int, int, int]]] = {}
    for n, track in enumerate(tracks):
        elements = sorted(track)
        for a, (image1, idx1) in enumerate(elements):
            for image2, idx2 in elements[a + 1 :]:
                rows.setdefault((image1, image2), []).append((n, idx1, idx2))
    worst = np.zeros(len(tracks))
    for (image1, image2), items in rows.items():
        index, idx1, idx2 = (np.array(column) for column in zip(*items))
        target, ok = truth.correspondences(names[image1], raw[image1][idx1], names[image2])
        distance = np.where(ok, np.linalg.norm(np.nan_to_num(target) - raw[image2][idx2], axis=1), np.inf)
        np.maximum.at(worst, index, distance)
    return worst


def scene_methods(features_dir: Path, wanted: list[str] | None) -> list[str]:
    """The method folders of one scene's run (raw first), or the wanted ones, which must all be there."""
    found = sorted(p.name for p in features_dir.iterdir() if (p / "triangulation").is_dir())
    if wanted is None:
        return sorted(found, key=lambda m: (m != RAW, m))
    missing = [m for m in wanted if m not in found]
    if missing:
        raise XRefineError(
            f"{features_dir}: no run of {', '.join(missing)} (found: {', '.join(found) or 'none'})"
        )
    return list(wanted)


def find_runs(runs: list[Path], features: str) -> list[Path]:
    """Every ``<run>/<scene>/<features>`` folder that holds a ``matches.db``."""
    found = []
    for run in runs:
        if not Path(run).is_dir():
            raise XRefineError(f"{run}: not a folder (expected the --output of bench_weights_eth3d.py)")
        scenes = sorted(p / features for p in Path(run).iterdir() if (p / features / "matches.db").is_file())
        if not scenes:
            raise XRefineError(
                f"{run}: no <scene>/{features}/matches.db (wrong --features, or not a run folder?)"
            )
        found += scenes
    return found


def collect(
    features_dir: Path, scene: Scene, methods: list[str], tolerances: tuple[float, ...], pooled: Pooled
) -> None:
    """Add one scene's match errors (before and per method) and per-point labels to ``pooled``."""
    truth = SceneGroundTruth.load(scene.root)
    scans = load_scans(scene.mlp_path)
    matches_db = features_dir / "matches.db"
    names, pairs = read_verified_matches(matches_db)
    raw = read_keypoints(matches_db)
    before, valid = match_errors(truth, names, pairs, raw)
    pooled.before.append(before[valid])
    for method in methods:
        moved = raw if method == RAW else read_keypoints(features_dir / method / "database.db")
        if any(moved[i].shape != raw[i].shape for i in raw):
            raise XRefineError(
                f"{features_dir / method / 'database.db'}: keypoints differ in number from "
                f"{matches_db}; not a refined copy of it"
            )
        after = before if method == RAW else match_errors(truth, names, pairs, moved)[0]
        pooled.after.setdefault(method, []).append(after[valid])  # the matches scored before
        reconstruction = pycolmap.Reconstruction(str(features_dir / method / "triangulation"))
        point_ids = sorted(reconstruction.points3D)
        xyz = np.array([reconstruction.points3D[i].xyz for i in point_ids]).reshape(-1, 3)
        tracks = [
            [(e.image_id, e.point2D_idx) for e in reconstruction.points3D[i].track.elements]
            for i in point_ids
        ]
        labels = evaluate(xyz, scans, tolerances, return_labels=True).accuracy_labels
        pooled.worst.setdefault(method, []).append(track_worst_errors(truth, names, raw, tracks))
        pooled.labels.setdefault(method, []).append(labels)


def bucket_index(values: np.ndarray, edges: list[float]) -> np.ndarray:
    """Bucket k holds edges[k-1] <= v < edges[k] (edges[-1] = 0, the last bucket is open); inf gets its own."""
    index = np.searchsorted(np.asarray(edges, float), values, side="right")
    return np.where(np.isfinite(values), index, len(edges) + 1)


def bucket_names(edges: list[float]) -> list[str]:
    """'0-1 px', ..., '8+ px' for edges [1, ..., 8]."""
    bounds = [0.0, *edges]
    return [f"{a:g}-{b:g} px" for a, b in zip(bounds[:-1], bounds[1:])] + [f"{bounds[-1]:g}+ px"]


def median(values: np.ndarray) -> float:
    return float(np.median(values)) if len(values) else float("nan")


def share_within_1px(values: np.ndarray) -> float:
    return float(np.mean(values < 1)) if len(values) else float("nan")


def match_table(before: np.ndarray, after: dict[str, np.ndarray], edges: list[float]) -> dict:
    """Counts and before-medians per bucket; per method the median after and the share within 1 px."""
    index = bucket_index(before, edges)
    buckets = range(len(edges) + 1)
    return {
        "buckets": bucket_names(edges),
        "counts": [int((index == k).sum()) for k in buckets],
        "all_before_median": median(before),
        "before_median": [median(before[index == k]) for k in buckets],
        "methods": {
            m: {
                "median": median(a),
                "within_1px": share_within_1px(a),
                "bucket_median": [median(a[index == k]) for k in buckets],
                "bucket_within_1px": [share_within_1px(a[index == k]) for k in buckets],
            }
            for m, a in after.items()
        },
    }


def point_table(worst: np.ndarray, labels: np.ndarray, edges: list[float]) -> dict:
    """Per bucket of the worst track error (plus 'no truth'): points, accurate and observed per tolerance."""
    index = bucket_index(worst, edges)
    buckets = range(len(edges) + 2)
    accurate = labels == PointLabel.ACCURATE
    observed = labels != PointLabel.UNOBSERVED
    rows = {"points": [], "accurate": [], "observed": [], "share_accurate": []}
    for k in buckets:
        inside = index == k
        acc, obs = accurate[inside].sum(axis=0), observed[inside].sum(axis=0)
        rows["points"].append(int(inside.sum()))
        rows["accurate"].append([int(v) for v in acc])
        rows["observed"].append([int(v) for v in obs])
        rows["share_accurate"].append([float(a / o) if o else float("nan") for a, o in zip(acc, obs)])
    total_accurate, total_observed = np.sum(rows["accurate"], axis=0), np.sum(rows["observed"], axis=0)
    rows["total_points"] = int(len(worst))
    rows["total_accurate"] = [int(v) for v in total_accurate]
    rows["total_share_accurate"] = [
        float(a / o) if o else float("nan") for a, o in zip(total_accurate, total_observed)
    ]
    return rows


def markdown(summary: dict) -> str:
    """The match table (median after, share within 1 px) and the point table (points: share accurate)."""
    matches, points = summary["matches"], summary["points"]
    labels = [tolerance_label(t) for t in summary["tolerances"]]
    head = ["method", "all"] + matches["buckets"]
    lines = [
        f"Verified {summary['features']} matches of {summary['num_scenes']} scenes by their error before "
        "refinement: median px after (share within 1 px)",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
        "| matches | " + " | ".join(f"{n:,}" for n in [sum(matches["counts"]), *matches["counts"]]) + " |",
        "| unrefined | "
        + " | ".join(f"{v:.3f}" for v in [matches["all_before_median"], *matches["before_median"]])
        + " |",
    ]
    for method, row in matches["methods"].items():
        cells = [f"{row['median']:.3f} ({100 * row['within_1px']:.0f} %)"] + [
            f"{m:.3f} ({100 * w:.0f} %)" for m, w in zip(row["bucket_median"], row["bucket_within_1px"])
        ]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    head = ["method", "all"] + points["buckets"]
    lines += [
        "",
        f"Triangulated points by the worst unrefined error in their track: points, share accurate at "
        f"{' / '.join(labels)} among observed (%)",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for method, row in points["methods"].items():
        cells = [(row["total_points"], row["total_share_accurate"])] + list(
            zip(row["points"], row["share_accurate"])
        )
        lines.append(
            f"| {method} | "
            + " | ".join(f"{n:,}: " + " / ".join(f"{100 * s:.1f}" for s in shares) for n, shares in cells)
            + " |"
        )
    return "\n".join(lines) + "\n"


def plot(summary: dict, path: Path) -> None:
    """Per match bucket the share of the error left (median after / median before), and per point bucket the
    share accurate at the middle tolerance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    matches, points = summary["matches"], summary["points"]
    middle = len(summary["tolerances"]) // 2
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    x = np.arange(len(matches["buckets"]))
    before = np.array(matches["before_median"])
    for method, row in matches["methods"].items():
        axes[0].plot(x, np.array(row["bucket_median"]) / before, marker="o", label=method)
    axes[0].set_xticks(x, matches["buckets"], rotation=30, fontsize=8)
    axes[0].set_ylabel("median error after / before")
    axes[0].set_title("verified matches by their error before", fontsize=10)
    x = np.arange(len(points["buckets"]))
    for method, row in points["methods"].items():
        axes[1].plot(x, [100 * s[middle] for s in row["share_accurate"]], marker="o", label=method)
    axes[1].set_xticks(x, points["buckets"], rotation=30, fontsize=8)
    axes[1].set_ylabel(f"accurate at {tolerance_label(summary['tolerances'][middle])} [%]")
    axes[1].set_title("points by the worst unrefined error in their track", fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(
    runs: list[Path],
    scene_root: Path,
    output: Path,
    features: str = "sift",
    methods: list[str] | None = None,
    edges: tuple[float, ...] = (1, 2, 3, 4, 6, 8),
    tolerances: tuple[float, ...] = DEFAULT_TOLERANCES,
    quiet: bool = False,
) -> dict:
    """Pool every scene of ``runs`` (their ground truth under ``scene_root``) and write the two tables."""
    edges = sorted(float(e) for e in edges)
    if not edges or edges[0] <= 0 or len(set(edges)) != len(edges):
        raise XRefineError(f"--edges {edges}: need distinct positive bucket bounds in px")
    tolerances = tuple(sorted(tolerances))
    folders = find_runs(runs, features)
    chosen = scene_methods(folders[0], methods)
    pooled = Pooled()
    for features_dir in tqdm(folders, disable=quiet, desc="scenes", unit="scene"):
        scene = Scene(features_dir.parent.name, Path(scene_root) / features_dir.parent.name)
        scene_methods(features_dir, chosen)
        collect(features_dir, scene, chosen, tolerances, pooled)
    before = np.concatenate(pooled.before)
    after = {m: np.concatenate(pooled.after[m]) for m in chosen}
    point_rows = {
        m: point_table(np.concatenate(pooled.worst[m]), np.concatenate(pooled.labels[m]), edges)
        for m in chosen
    }
    summary = {
        "runs": [str(r) for r in runs],
        "features": features,
        "num_scenes": len(folders),
        "scenes": [str(f.parent) for f in folders],
        "tolerances": list(tolerances),
        "edges": edges,
        "matches": match_table(before, after, edges),
        "points": {"buckets": bucket_names(edges) + ["no truth"], "methods": point_rows},
    }
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    (output / "buckets.json").write_text(json.dumps(summary, indent=1) + "\n")
    table = markdown(summary)
    (output / "buckets.md").write_text(table)
    plot(summary, output / "buckets.png")
    return {**summary, "table": table}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--runs",
        type=Path,
        nargs="+",
        required=True,
        help="output folders of bench_weights_eth3d.py / xrefine-sfm eth3d (pooled)",
    )
    parser.add_argument(
        "--scene-root",
        type=Path,
        required=True,
        help="folder holding the rendered scenes of those runs (with ground_truth/)",
    )
    parser.add_argument("--features", default="sift", help="the runs' detector folder (sift, xfeat)")
    parser.add_argument(
        "--methods",
        nargs="+",
        default=None,
        help="method folders to compare (default: all in the first scene; 'none' is raw)",
    )
    parser.add_argument(
        "--edges",
        type=float,
        nargs="+",
        default=[1, 2, 3, 4, 6, 8],
        help="bucket bounds in px of the unrefined error (the last bucket is open)",
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/error_buckets"), help="output folder")
    parser.add_argument("--quiet", action="store_true", help="no progress bar, only warnings")
    args = parser.parse_args()
    if args.quiet:
        logger.setLevel("WARNING")
    try:
        result = main(
            args.runs, args.scene_root, args.output, args.features, args.methods, args.edges, quiet=args.quiet
        )
    except XRefineError as err:
        raise SystemExit(f"error: {err}") from None
    print(result["table"])
    print(f"wrote {args.output}/buckets.{{json,md,png}}")
