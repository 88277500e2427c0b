"""Run the whole pipeline on the default synthetic scene, without and with XRefine, and print the table.

The scene (an indoor room, 12 images at 1200 px, laser scans, ETH3D layout) is rendered once into the cache
folder and re-used. The ETH3D triangulation protocol then runs twice on it: raw SIFT keypoints and keypoints
refined along their tracks; accuracy and completeness at 1/2/5 cm are printed and plotted.
"""

from __future__ import annotations

import os
from pathlib import Path

from . import logger
from .eth3d.benchmark import main as run_benchmark
from .eth3d.report import explanation
from .eth3d.runner import RunConfig
from .network.weights import shipped_weights
from .refinement.engine import DEFAULT_WEIGHTS
from .synthetic import generate_scene

SCENE = {"preset": "indoor", "num_images": 12, "width": 1200, "seed": 0}
SCENE_NAME = "demo_indoor_v1"
OFFICIAL_SECOND_ONLY = "xrefine_small_general_adjust_only_second_keypoint.pth"


def default_cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "xrefine-sfm"


def demo_weights(weights: str | None) -> str | None:
    """The weights given, else the shipped default, else the official checkpoint in XREFINE_REFERENCE_DIR."""
    if weights:
        return weights
    if DEFAULT_WEIGHTS in shipped_weights():
        return DEFAULT_WEIGHTS
    reference = os.environ.get("XREFINE_REFERENCE_DIR")
    if reference and (Path(reference) / "weights" / OFFICIAL_SECOND_ONLY).is_file():
        return str(Path(reference) / "weights" / OFFICIAL_SECOND_ONLY)
    return None


def ensure_scene(cache_dir: Path, quiet: bool) -> Path:
    scene_dir = cache_dir / "scenes" / SCENE_NAME
    if (scene_dir / "ground_truth" / "scene.json").is_file():
        logger.info("re-using the demo scene in %s", scene_dir)
        return scene_dir
    logger.info("rendering the demo scene into %s (once)", scene_dir)
    return Path(generate_scene(scene_dir, quiet=quiet, overwrite=True, **SCENE))


def main(
    cache_dir: Path | None = None,
    output_dir: Path = Path("outputs/demo"),
    weights: str | None = None,
    overwrite: bool = False,
    quiet: bool = False,
) -> str:
    """Returns the markdown table it printed."""
    cache_dir = Path(cache_dir) if cache_dir else default_cache_dir()
    scene_dir = ensure_scene(cache_dir, quiet)
    weights = demo_weights(weights)
    methods = ("none", "xrefine") if weights else ("none",)
    if not weights:
        logger.warning("no XRefine weights available: showing raw keypoints only (pass --weights PATH)")
    config = RunConfig(methods=methods, weights=weights, overwrite=overwrite, quiet=quiet)
    rows, table = run_benchmark(scene_dir.parent, output_dir, [scene_dir.name], config)
    print("\nETH3D-protocol triangulation of the demo scene (percent; weights: %s)\n" % (weights or "none"))
    print(table)
    print(explanation(rows))
    print(f"plot: {Path(output_dir) / 'results.png'}")
    return table
