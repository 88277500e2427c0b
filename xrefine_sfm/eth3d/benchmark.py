"""Run the ETH3D triangulation benchmark (features, matching, refinement, triangulation, evaluation)."""

from __future__ import annotations

import json
from pathlib import Path

from eval_eth3d.outputs import check_outputs

from .. import XRefineError, logger
from .dataset import find_scenes
from .report import write_reports
from .runner import RunConfig, check_method, run_scene


def main(
    dataset_root: Path, output_dir: Path, scenes: list[str] | None = None, config: RunConfig | None = None
) -> tuple[list[dict], str]:
    """Run every (scene, features, method) and write the aggregated tables; returns (rows, markdown)."""
    config = config or RunConfig()
    for method in config.methods:
        check_method(method)
    if any(m != "none" for m in config.methods) and not config.weights:
        from ..network.weights import shipped_weights

        if not shipped_weights():
            raise XRefineError(
                "--weights is required for --refine xrefine: pass an official "
                "*_adjust_only_second_keypoint.pth or weights in our format"
            )
    output_dir = Path(output_dir)
    check_outputs(  # (a folder in the dataset would be found as a scene; earlier results are resumed)
        [("--output", output_dir / f"results.{ext}") for ext in ("json", "md", "csv", "png")],
        sealed=[("--dataset-root", dataset_root)],
        overwrite=True,
        created=("--output",),
        error=XRefineError,
    )
    found = find_scenes(dataset_root, scenes)
    output_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for scene in found:
        for features in config.features:
            for method in config.methods:
                results.append(run_scene(scene, output_dir, features, method, config))
    (output_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    rows, table = write_reports(results, output_dir)
    logger.info("wrote %s/results.{json,md,csv,png}", output_dir)
    return rows, table
