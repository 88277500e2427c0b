"""Members turned in the image plane against their reference, with and without --max-rotation-change (issue 33).

The rendered planar scenes of the tests (``tests/conftest.py``'s ``build_planar_scene``: exact homographies):
4 views of a textured plane at zoom 0.5, views 2 and 4 turned by each ``--turns`` angle against views 1 and 3,
OpenCV SIFT (6 columns, matched by their true positions) moved by N(0, 0.5 px). Each scene is refined by
``refine_database`` (one process, the shipped weights) once per ``--thresholds`` value (0: off, the default)
and every member is scored against the true position of its reference (as tests/test_refine_accuracy.py).

Rows: the members whose SIFT orientation is more than ``TURNED_DEG`` off their reference's (``turned``), and
those of them whose orientation difference agrees with the true turn within ``AGREE_DEG`` (``agreeing``):
matching by position pairs some keypoints with SIFT's other orientation at the same place, which a
descriptor match would not pair (ratio test); the option turns those the wrong way. Median / p90 px.

    .venv/bin/python pipelines/bench_rotation.py --threads 1 --output outputs/bench_rotation
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from xrefine_sfm.colmap.database import read_database
from xrefine_sfm.refinement.engine import RefineOptions, refine_database

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the scene builder and the scoring of the tests
sys.path.insert(0, str(ROOT / "pipelines"))  # this script's folder, also when a test loads it from its path
import doc_tables  # noqa: E402
from conftest import build_planar_scene  # noqa: E402
from test_refine_accuracy import member_errors, reference_tracks  # noqa: E402

TURNED_DEG = 20.0
AGREE_DEG = 15.0
NOISE_PX = 0.5
SEED = 3


def _wrapped(angle: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * angle))


def _orientations(scene, tracks, nodes: np.ndarray) -> np.ndarray:
    a = np.array([scene.keypoints[i][k, 2:] for i, k in zip(tracks.image_id[nodes], tracks.keypoint[nodes])])
    return np.arctan2(a[:, 2], a[:, 0])


def _stats(errors: np.ndarray) -> list[float]:
    return [float(np.median(errors)), float(np.percentile(errors, 90))] if len(errors) else [np.nan, np.nan]


def run_turn(work: Path, turn_deg: float, thresholds: list[float], threads: int | None) -> dict:
    """One scene turned by ``turn_deg``: the members' errors at the start and for each threshold."""
    turn = np.deg2rad(turn_deg)
    scene = build_planar_scene(
        work, "sift", noise=NOISE_PX, zooms=(0.5,) * 4, num_views=4, seed=SEED, angles=(0.0, turn, 0.0, turn)
    )
    tracks = reference_tracks(scene, work)
    members = np.flatnonzero(~tracks.is_reference)
    refs = tracks.reference_of_node()[members]
    measured = _wrapped(_orientations(scene, tracks, members) - _orientations(scene, tracks, refs))
    view = {i: np.arctan2(h[1, 0], h[0, 0]) for i, h in scene.homographies.items()}
    truth = np.array([view[i] for i in tracks.image_id[members]]) - np.array(
        [view[i] for i in tracks.image_id[refs]]
    )
    turned = np.abs(measured) > np.deg2rad(TURNED_DEG)
    agreeing = turned & (np.abs(_wrapped(measured - truth)) < np.deg2rad(AGREE_DEG))
    runs = {"start": member_errors(scene, tracks, scene.keypoints)}
    for threshold in thresholds:
        out = work / f"refined_{threshold:g}.db"
        refine_database(
            scene.database,
            scene.image_dir,
            out,
            RefineOptions(quiet=True),
            threads=threads,
            max_rotation_change=threshold,
        )
        runs[f"{threshold:g}"] = member_errors(scene, tracks, read_database(out, out, "verified").keypoints)
    return {
        "turn_deg": turn_deg,
        "members": len(members),
        "turned": int(turned.sum()),
        "agreeing": int(agreeing.sum()),
        "rows": {
            name: {run: _stats(errors[rows]) for run, errors in runs.items()}
            for name, rows in (("turned", turned), ("agreeing", agreeing), ("others", ~turned))
        },
    }


def _bench_real():
    """pipelines/bench_real.py (its ``cpu_info``): the folder is scripts, not a package."""
    spec = importlib.util.spec_from_file_location("bench_real", ROOT / "pipelines" / "bench_real.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_real"] = module
    spec.loader.exec_module(module)
    return module


def markdown(result: dict) -> str:
    runs = ["start", *(f"{t:g}" for t in result["thresholds"])]
    header = " | ".join("off (default)" if r == "0" else r for r in runs)
    lines = [f"| view turn | members | {header} |", "|---|---|" + "---|" * len(runs)]
    for scene in result["scenes"]:
        for name in ("turned", "agreeing", "others"):
            cells = " | ".join("{:.3f} / {:.3f}".format(*scene["rows"][name][r]) for r in runs)
            count = scene[name] if name != "others" else scene["members"] - scene["turned"]
            lines.append(f"| {scene['turn_deg']:g} deg | {name} ({count}) | {cells} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output", type=Path, default=ROOT / "outputs" / "bench_rotation", help="folder")
    parser.add_argument("--turns", type=float, nargs="+", default=[20, 40, 90, 180], help="view turns, deg")
    parser.add_argument(
        "--thresholds", type=float, nargs="+", default=[0, 20, 30], help="--max-rotation-change values"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as work:
        scenes = [
            run_turn(Path(work) / f"turn_{turn:g}", turn, args.thresholds, args.threads)
            for turn in args.turns
        ]
    result = {
        "command": " ".join(["bench_rotation.py", *(sys.argv[1:] if argv is None else argv)]),
        "cpu": _bench_real().cpu_info(),
        "thresholds": args.thresholds,
        "scenes": scenes,
        "wall_s": time.perf_counter() - started,
    }
    doc_tables.write_results(args.output / "bench_rotation.json", result, markdown(result))
    return result


if __name__ == "__main__":
    main()
