"""Benchmark: how accurate the labels of ``xrefine-sfm train-samples`` are, on rendered scenes with exact truth.

Real photos have no ground truth, so the labels of their samples (the reference's ray at the depth of its
track's bundle-adjusted point, projected into the member's camera) are checked where the truth is known:
each rendered scene's photos go through the same path as a real photo set (``photo_sets.main``: SIFT,
exhaustive matching, incremental mapping from scratch with the true focal length as the prior, a
SIMPLE_RADIAL camera, the same track filters and sample builder). For every sample the truth is the exact
projection of the reference's surface point into the member image (ray casting of the rendered mesh with the
true poses); image-space labels do not depend on the reconstruction's gauge. Rows:
- ``label``: the label of the sub-pixel reference (``gt2_exact``) against the truth;
- ``label, pixel centre``: the label of the reference's pixel centre (``gt2``, what the network is trained to
  reach from pixel-grid starts) against the truth of that pixel centre;
- ``detection``: the member's own SIFT detection (the keypoint the label corrects) against the truth;
- ``noisy member``: the label plus the caches' Gaussian noise against the truth (the synthetic recipe).
Labels are useful only if they are clearly closer to the truth than the detections they correct.
Renders are cleaner than photos (their tracks reproject to ~0.15 px, real sets' to ~0.5 px), so every scene
also runs as ``<scene>-changed``: each photo with a random exposure, gamma, blur, noise and JPEG change of the
photo warps (``photometric.PhotoChange``), saved as JPEG quality 95 like the real training sets; the changes
move no image content, so the truth stays exact while the detections get noisier.

    .venv/bin/python pipelines/bench_track_labels.py --output outputs/bench_track_labels.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from xrefine_sfm.synthetic import SceneGroundTruth
from xrefine_sfm.synthetic.generate import IMAGE_DIR
from xrefine_sfm.training import photo_sets
from xrefine_sfm.training.cache import photo_set_shard
from xrefine_sfm.training.photometric import PhotoChange, apply
from xrefine_sfm.training.samples import KINDS, SampleSet
from xrefine_sfm.training.scenes import SceneSpec, render_scenes

SCENES = ("indoor:3100", "outdoor:3101")
IMAGES, WIDTH = 8, 800


def truth(gt: SceneGroundTruth, samples: SampleSet, pairs: list, xy1: np.ndarray) -> np.ndarray:
    """The exact image-2 position of the surface seen at image-1 positions ``xy1`` (NaN where occluded)."""
    folder = Path(IMAGE_DIR).name
    out = np.full_like(xy1, np.nan)
    for row, (name1, name2) in enumerate(pairs):
        index = np.flatnonzero(samples.pair == row)
        if len(index):
            out[index] = gt.correspondences(f"{folder}/{name1}", xy1[index], f"{folder}/{name2}")[0]
    return out


def stats(errors: np.ndarray) -> dict:
    errors = errors[np.isfinite(errors)]
    return {
        "count": int(len(errors)),
        "median": float(np.median(errors)),
        "p90": float(np.percentile(errors, 90)),
        "mean": float(np.mean(errors)),
    }


def label_errors(gt: SceneGroundTruth, samples: SampleSet, pairs: list) -> dict[str, np.ndarray]:
    """Per-sample distances to the truth of the labels and of the members they correct (px)."""
    reference = samples.base1 + samples.offset1
    exact = truth(gt, samples, pairs, reference)
    centre = truth(gt, samples, pairs, samples.base1)
    member = samples.base2 + samples.offset2
    detected = samples.kind == KINDS.index("real-detected")
    return {
        "label": np.linalg.norm(samples.base2 + samples.gt2_exact - exact, axis=1),
        "label, pixel centre": np.linalg.norm(samples.base2 + samples.gt2 - centre, axis=1),
        "detection": np.linalg.norm(member - exact, axis=1)[detected],
        "noisy member": np.linalg.norm(member - exact, axis=1)[~detected],
    }


def changed_photos(scene_dir: Path, images: Path, seed: int) -> None:
    """The scene's photos with the photo warps' photometric changes, as JPEG quality 95."""
    images.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for path in sorted((scene_dir / IMAGE_DIR).iterdir()):
        changed = apply(cv2.imread(str(path)), PhotoChange.sample(rng), rng)
        cv2.imwrite(str(images / path.name), changed, [cv2.IMWRITE_JPEG_QUALITY, 95])


def run_scene(spec: SceneSpec, changed: bool, scene_root: Path, work: Path, threads: int) -> tuple[str, dict]:
    (scene_dir,) = render_scenes(scene_root, [spec])
    gt = SceneGroundTruth.load(scene_dir)
    name = f"{spec.name}-changed" if changed else spec.name
    photos = work / "photos" / name
    photos.mkdir(parents=True, exist_ok=True)
    if changed and not (photos / "images").exists():
        changed_photos(scene_dir, photos / "images", spec.seed)
    elif not (photos / "images").exists():
        (photos / "images").symlink_to(scene_dir / IMAGE_DIR)
    output = work / "caches" / name
    start = time.perf_counter()
    focal = gt.camera(gt.image_names[0]).fx
    report = photo_sets.main(photos, output, focal=[f"{focal:.6f}"], threads=threads, quiet=True)
    shard = photo_set_shard(output, "second", name, "train")
    samples = SampleSet.load(shard)
    pairs = json.loads(shard.with_suffix(".json").read_text())["pairs"]
    errors = label_errors(gt, samples, pairs)
    return name, {
        "reconstruction": {
            k: v for k, v in report["sets"][name]["reconstruction"].items() if k not in ("cameras", "options")
        },
        "samples": report["sets"][name]["samples"],
        "errors": {row: stats(values) for row, values in errors.items()},
        "pooled": {row: values.tolist() for row, values in errors.items()},
        "seconds": time.perf_counter() - start,
    }


def markdown(result: dict) -> str:
    lines = [
        "| scene | registered | points | reprojection px mean | samples | label px median / p90 / mean "
        "| label, pixel centre | detection px median / p90 / mean | label / detection median |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, scene in result["scenes"].items():
        rec, e = scene["reconstruction"], scene["errors"]
        lines.append(
            f"| {name} | {rec['registered']} / {rec['images']} | {rec['points']:,} "
            f"| {rec['reprojection_px']['mean']:.3f} | {scene['samples']['samples']:,} | "
            + " | ".join(
                f"{e[k]['median']:.3f} / {e[k]['p90']:.3f} / {e[k]['mean']:.3f}"
                for k in ("label", "label, pixel centre", "detection")
            )
            + f" | {e['label']['median'] / e['detection']['median']:.2f} |"
        )
    lines.append("")
    lines.append("| all scenes | count | median px | p90 px | mean px |")
    lines.append("|---|---|---|---|---|")
    for name, s in result["pooled"].items():
        lines.append(f"| {name} | {s['count']:,} | {s['median']:.3f} | {s['p90']:.3f} | {s['mean']:.3f} |")
    return "\n".join(lines) + "\n"


def parse_spec(text: str, images: int, width: int) -> SceneSpec:
    preset, _, seed = text.partition(":")
    return SceneSpec(preset, int(seed), images, width)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--scenes", nargs="+", default=list(SCENES), metavar="PRESET:SEED", help="rendered scenes to check"
    )
    parser.add_argument("--images", type=int, default=IMAGES, help="images per scene")
    parser.add_argument("--width", type=int, default=WIDTH, help="image width in px")
    parser.add_argument(
        "--work", type=Path, default=Path("/tmp/xrefine_bench_track_labels"), help="scenes, caches, links"
    )
    parser.add_argument("--threads", type=int, default=1, help="COLMAP threads")
    parser.add_argument("--output", type=Path, default=Path("outputs/bench_track_labels.json"))
    args = parser.parse_args(argv)
    scenes = {}
    for text in args.scenes:
        for changed in (False, True):
            spec = parse_spec(text, args.images, args.width)
            name, scenes[name] = run_scene(spec, changed, args.work / "scenes", args.work, args.threads)
    pooled = {
        f"{row}{suffix}": stats(
            np.concatenate(
                [np.asarray(s["pooled"][row]) for k, s in scenes.items() if k.endswith("-changed") == changed]
            )
        )
        for suffix, changed in (("", False), (", changed photos", True))
        for row in ("label", "label, pixel centre", "detection", "noisy member")
    }
    for scene in scenes.values():
        del scene["pooled"]
    result = {
        "command": "pipelines/bench_track_labels.py " + " ".join(argv or []),
        "scenes": scenes,
        "pooled": pooled,
    }
    import doc_tables  # pipelines/, this script's folder, is on sys.path

    doc_tables.write_results(args.output, result, markdown(result))
    return result


if __name__ == "__main__":
    main()
