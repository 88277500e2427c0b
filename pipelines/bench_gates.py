"""Gating rules for the network's output, compared on the same refined keypoints in one run (issue 26, item 2).

A gate keeps a member at its input position when it distrusts the network's move. Every gate here is applied
to ONE forward pass of the shipped weights with the default placement (``resample`` reference mode, exactly
as ``refine_database`` places members: ``passes.place_members``), so the gates differ only in which members
they keep:

- ``none``: every member moves (the engine with ``--no-symmetric --min-similarity -1``, the default
  before issue 26's gates);
- ``max_shift=S``: keep members that would move farther than S px;
- ``min_confidence=C``: keep members whose confidence is below C;
- ``fb=TAU``: forward-backward check. After refining member m towards reference r, run the network again
  with the roles swapped: m's patch cut bilinearly at its refined position is the reference, r's patch
  (pixel-centred, as a member's) the member; the network's answer is where r "should" be given the refined m.
  Keep m where it was when that is more than TAU px from r (the two directions disagree);
- ``scaled=K``: a scale-aware shift limit, max_shift = K x the start's uncertainty radius (the farthest the
  truth may be from a detection of that kind; ``UNCERTAINTY_PX``);
- ``scaled=1|fb=TAU``: move when the shift is within the start's uncertainty OR the backward run agrees;
- ``sym``: not a gate but an estimate the check gives for free, the member moved back by half the backward
  disagreement (``symmetric``), alone and under the gates ``sym+RULE`` (shift rules judge its own shift);
- ``sym+similarity=T``: the symmetric estimate, members whose refined patch correlates with the reference's
  below T kept (``gates.patch_similarity``); ``sym+similarity=0.8`` is the engine's default;
- ``raw``: every member kept at its start (the input).

Two data sets, each with the starts quantised to the pixel grid, SIFT, and truth + N(0, 1 px):
- the motorcycle stereo pair with dense ground truth, set up by ``pipelines/bench_real.py`` (the same
  keypoints, starts and scores: median / p90 / p99, share ending > 0.5 px worse / better);
- a synthetic check with exact truth, so that nothing is chosen on real photos alone: the rendered planar
  scenes of the tests (``tests/conftest.py``'s ``build_planar_scene``: views of a textured plane related by
  known homographies, 0.45-0.6 zoom, so views differ in scale by up to 1.3x); view 1's SIFT keypoints are the
  references, each other view's members start from the truth as above (its SIFT start is SIFT detected in
  the clean render and matched to the truth: within ~0.15 px, far better than on photos).

Every table also gives each gate's change of the mean error against ``none`` with its paired standard error,
the yardstick for "no worse than ungated beyond noise".

    .venv/bin/python pipelines/bench_gates.py --output outputs/bench_gates
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from xrefine_sfm.network.inference import InferenceOptions, refine_tracks
from xrefine_sfm.network.model import XRefineNet
from xrefine_sfm.network.patches import extract_patches, patch_base
from xrefine_sfm.network.weights import load_weights
from xrefine_sfm.refinement.engine import DEFAULT_WEIGHTS, RefineOptions
from xrefine_sfm.refinement.gates import patch_similarity
from xrefine_sfm.refinement.passes import place_members, reference_patches_resampled

ROOT = Path(__file__).resolve().parents[1]
STARTS = ("quantised", "sift", "gt+N(0,1px)")
# The farthest the truth may lie from a start of each kind (px): a pixel-grid detection is within half a
# pixel's diagonal; N(0, 1 px) noise is within its 90th percentile radius (Rayleigh, sqrt(2 ln 10)); sub-pixel
# SIFT is taken as good as the grid (its error on the real pair is of that size: median 0.35 px).
UNCERTAINTY_PX = {
    "quantised": 0.5 * np.sqrt(2),
    "sift": 0.5 * np.sqrt(2),
    "gt+N(0,1px)": np.sqrt(2 * np.log(10)),
}
MAX_SHIFTS = (1.0, 1.5, 2.0)
MIN_CONFIDENCES = (0.2, 0.4)
FB_TAUS = (0.25, 0.5, 1.0)
SCALED_KS = (1.0, 1.5)
COMBINED = ((0.5, 2.0),)  # (fb tau, max shift): both rules at once
EITHER_TAUS = (0.25, 0.5)  # move when within the start's uncertainty OR confirmed by the backward run
SYM_RULES = ("max_shift=1", "scaled=1", "fb=0.5")
SIMILARITIES = (0.5, 0.8, 0.9, 0.95)  # min_similarity, after the symmetric estimate (0.8: the default)
PLANAR_VIEWS, PLANAR_SEED, NOISE_SEED = 5, 2605, 0
SIFT_WINDOW_PX = 2.0  # planar SIFT members farther than this (either axis) from the truth are not matches


def load_module(path: Path, name: str):
    """A module from a file of a folder that is not a package (pipelines/, tests/)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


# --- the network, forward and backward --------------------------------------------------------------------


@dataclass
class Pass:
    """One forward-backward run on pairs: the engine's placement and what the gates read."""

    start: np.ndarray  # [N, 2] member start (float32-rounded, as the database stores it)
    placed: np.ndarray  # [N, 2] where the network puts the member
    inside: np.ndarray  # [N] bool: placed inside the member's image (else the engine keeps it)
    confidence: np.ndarray  # [N]
    back: np.ndarray  # [N, 2] px: where the swapped run would move the reference, from the reference
    similarity: (
        np.ndarray
    )  # [N] the reference's patch against the member's at ``placed`` (gates.patch_similarity)


def run_pairs(
    model: XRefineNet,
    ref_pixels: np.ndarray,
    mem_pixels: np.ndarray,
    ref_xy: np.ndarray,
    mem_xy: np.ndarray,
    inference: InferenceOptions,
) -> Pass:
    """Refine each member (``mem_xy`` in ``mem_pixels``) towards its reference (``ref_xy`` in ``ref_pixels``)
    as the engine does at full resolution, then run the network with the roles swapped."""
    ref_xy = np.asarray(ref_xy, np.float32).astype(np.float64)  # the database's precision
    mem_xy = np.asarray(mem_xy, np.float32).astype(np.float64)
    index = np.arange(len(ref_xy))
    ref_patches = reference_patches_resampled(ref_pixels, ref_xy)
    delta, confidence = refine_tracks(
        model,
        ref_patches.astype(np.float32),
        extract_patches(mem_pixels, mem_xy),
        index,
        inference,
    )
    placed, _ = place_members(ref_xy, mem_xy, delta.astype(np.float64), confidence, RefineOptions())
    height, width = mem_pixels.shape[:2]
    inside = (placed >= 0).all(axis=1) & (placed <= (width, height)).all(axis=1)
    mem_patches = reference_patches_resampled(mem_pixels, placed)
    back_delta, _ = refine_tracks(
        model, mem_patches.astype(np.float32), extract_patches(ref_pixels, ref_xy), index, inference
    )
    back = patch_base(ref_xy) + back_delta.astype(np.float64)
    similarity = patch_similarity(ref_patches, mem_patches)
    return Pass(mem_xy, placed, inside, confidence, back - ref_xy, similarity)


# --- gates (pure) -----------------------------------------------------------------------------------------


def gate_names() -> list[str]:
    """Every gate compared, in table order."""
    return [
        "raw",
        "none",
        *(f"max_shift={s:g}" for s in MAX_SHIFTS),
        *(f"min_confidence={c:g}" for c in MIN_CONFIDENCES),
        *(f"fb={t:g}" for t in FB_TAUS),
        *(f"scaled={k:g}" for k in SCALED_KS),
        *(f"fb={t:g}+max_shift={s:g}" for t, s in COMBINED),
        *(f"scaled=1|fb={t:g}" for t in EITHER_TAUS),
        "sym",
        *(f"sym+{rule}" for rule in SYM_RULES),
        *(f"sym+similarity={t:g}" for t in SIMILARITIES),
    ]


def symmetric(run: Pass) -> np.ndarray:
    """[N, 2] the member moved by half the backward disagreement: if the refined member is off by e, the
    swapped run moves the reference by about +e, so ``placed - back/2`` splits the difference between the
    two directions (an estimator, not a gate; compared because it costs nothing once the check has run)."""
    return run.placed - 0.5 * run.back


def gate_accepts(run: Pass, uncertainty: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Gate name -> (proposed positions [N, 2], [N] bool the members allowed to move there). Every gate keeps
    members pushed outside their image, as the engine does."""
    shift = np.hypot(*(run.placed - run.start).T)
    fb = np.hypot(*run.back.T)
    ok = run.inside
    rules = {"raw": np.zeros_like(ok), "none": ok}
    rules |= {f"max_shift={s:g}": ok & (shift <= s) for s in MAX_SHIFTS}
    rules |= {f"min_confidence={c:g}": ok & (run.confidence >= c) for c in MIN_CONFIDENCES}
    rules |= {f"fb={t:g}": ok & (fb <= t) for t in FB_TAUS}
    rules |= {f"scaled={k:g}": ok & (shift <= k * uncertainty) for k in SCALED_KS}
    rules |= {f"fb={t:g}+max_shift={s:g}": ok & (fb <= t) & (shift <= s) for t, s in COMBINED}
    rules |= {f"scaled=1|fb={t:g}": ok & ((shift <= uncertainty) | (fb <= t)) for t in EITHER_TAUS}
    out = {name: (run.placed, accept) for name, accept in rules.items()}
    sym = symmetric(run)
    sym_shift = np.hypot(*(sym - run.start).T)
    sym_rules = {
        "sym": ok,
        "sym+max_shift=1": ok & (sym_shift <= 1.0),
        "sym+scaled=1": ok & (sym_shift <= uncertainty),
        "sym+fb=0.5": ok & (fb <= 0.5),
    }
    sym_rules |= {f"sym+similarity={t:g}": ok & (run.similarity >= t) for t in SIMILARITIES}
    return out | {name: (sym, accept) for name, accept in sym_rules.items()}


def gated_positions(start: np.ndarray, proposed: np.ndarray, accept: np.ndarray) -> np.ndarray:
    """[N, 2] final member positions, float32-rounded as the database stores them."""
    return np.where(accept[:, None], proposed, start).astype(np.float32).astype(np.float64)


def paired_change(base_error: np.ndarray, error: np.ndarray) -> tuple[float, float]:
    """Mean of ``error - base_error`` and its standard error (paired, same keypoints)."""
    diff = np.asarray(error, np.float64) - np.asarray(base_error, np.float64)
    if len(diff) < 2:
        return float(diff.mean()) if len(diff) else 0.0, 0.0
    return float(diff.mean()), float(diff.std(ddof=1) / np.sqrt(len(diff)))


def gate_rows(
    bench, run: Pass, truth: np.ndarray, uncertainty: float, classes: np.ndarray | None = None
) -> list[dict]:
    """One row per gate (and patch class, when ``classes`` is given): bench_real's error statistics, the
    share of members moved and the paired change of the mean error against ``none``."""
    start_error = np.linalg.norm(run.start - truth, axis=1)
    accepts = gate_accepts(run, uncertainty)
    errors = {
        g: np.linalg.norm(gated_positions(run.start, p, a) - truth, axis=1) for g, (p, a) in accepts.items()
    }
    subsets = {"all": np.ones(len(truth), bool)}
    if classes is not None:
        subsets |= {name: classes == name for name in bench.PATCH_CLASSES}
    rows = []
    for gate, (_, accept) in accepts.items():
        for subset, keep in subsets.items():
            change, se = paired_change(errors["none"][keep], errors[gate][keep])
            rows.append(
                {
                    "gate": gate,
                    "subset": subset,
                    **bench.error_stats(start_error[keep], errors[gate][keep]),
                    "moved": float(accept[keep].mean()) if keep.any() else None,
                    "mean_change": change,
                    "mean_change_se": se,
                }
            )
    return rows


# --- data -------------------------------------------------------------------------------------------------


def run_stereo(bench, model: XRefineNet, inference: InferenceOptions, limit: int | None) -> dict:
    """bench_real's stereo set-up (same keypoints, starts and seeds), every gate on one forward-backward run."""
    from skimage.data import stereo_motorcycle

    left_rgb, right_rgb, disparity = stereo_motorcycle()
    gray = [cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) for rgb in (left_rgb, right_rgb)]
    starts, counts = bench.stereo_starts(*gray, disparity, limit, np.random.default_rng(bench.NOISE_SEED))
    rows = []
    for name, start in starts.items():
        progress(f"stereo: {name} start ({len(start.left)} keypoints)")
        run = run_pairs(model, left_rgb, right_rgb, start.left[:, :2], start.right[:, :2], inference)
        classes = bench.patch_classes(disparity, start.left[:, :2])
        for row in gate_rows(bench, run, start.truth, UNCERTAINTY_PX[name], classes):
            rows.append({"start": name, **row})
    return {"left_keypoints": counts, "rows": rows}


def planar_starts(scene, view: int, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, tuple]]:
    """References (view 1's SIFT, inside view ``view`` with a margin) and per start kind (reference rows,
    member starts, truths) in ``view``."""
    height, width = cv2.imread(str(scene.image_dir / scene.names[view]), cv2.IMREAD_GRAYSCALE).shape
    ref = np.unique(scene.keypoints[1][:, :2].astype(np.float64), axis=0)
    truth = scene.transfer(1, ref, view)
    keep = np.all((truth > 6) & (truth < (width - 6, height - 6)), axis=1)
    ref, truth = ref[keep], truth[keep]
    noisy = np.clip(truth + rng.normal(0.0, 1.0, truth.shape), 0.01, (width - 0.01, height - 0.01))
    sift = scene.keypoints[view][:, :2].astype(np.float64)
    nearest = np.argmin(np.linalg.norm(truth[:, None] - sift[None], axis=2), axis=1)
    matched = np.flatnonzero(np.all(np.abs(sift[nearest] - truth) <= SIFT_WINDOW_PX, axis=1))
    all_rows = np.arange(len(ref))
    return ref, {
        "quantised": (all_rows, np.floor(truth) + 0.5, truth),
        "sift": (matched, sift[nearest[matched]], truth[matched]),
        "gt+N(0,1px)": (all_rows, noisy, truth),
    }


def run_planar(bench, model: XRefineNet, inference: InferenceOptions, work: Path) -> dict:
    """The rendered planar scene of the tests: view 1's SIFT keypoints as references, every other view's
    members from each start, pooled over the views, every gate on one forward-backward run per view."""
    conftest = load_module(ROOT / "tests" / "conftest.py", "bench_gates_conftest")
    scene = conftest.build_planar_scene(
        work / "planar", "sift", num_views=PLANAR_VIEWS, noise=0.0, seed=PLANAR_SEED
    )
    rng = np.random.default_rng(NOISE_SEED)
    read = {
        i: cv2.cvtColor(cv2.imread(str(scene.image_dir / n)), cv2.COLOR_BGR2RGB)
        for i, n in scene.names.items()
    }
    pooled: dict[str, list[tuple[Pass, np.ndarray]]] = {name: [] for name in STARTS}
    for view in sorted(scene.names)[1:]:
        ref, starts = planar_starts(scene, view, rng)
        for name, (rows, start, truth) in starts.items():
            pooled[name].append((run_pairs(model, read[1], read[view], ref[rows], start, inference), truth))
    out = []
    for name, runs in pooled.items():
        run = Pass(*(np.concatenate([getattr(r, f) for r, _ in runs]) for f in Pass.__dataclass_fields__))
        truth = np.concatenate([t for _, t in runs])
        progress(f"planar: {name} start ({len(truth)} members)")
        out += [{"start": name, **row} for row in gate_rows(bench, run, truth, UNCERTAINTY_PX[name])]
    return {"views": PLANAR_VIEWS, "seed": PLANAR_SEED, "rows": out}


# --- output -------------------------------------------------------------------------------------------------


def progress(message: str) -> None:
    print(f"[bench_gates {time.strftime('%H:%M:%S')}] {message}", flush=True)


def table(rows: list[dict], subsets: tuple[str, ...] = ("all",)) -> list[str]:
    """Markdown rows of one section (bench_real's columns, moved share, paired mean change vs none)."""
    lines = [
        "| start | gate | patches | n | median | p90 | p99 | mean | Δmean vs none ± SE | moved | "
        "> 0.5 px worse | > 0.5 px better |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["subset"] not in subsets or not r["n"]:
            continue
        lines.append(
            f"| {r['start']} | {r['gate']} | {r['subset']} | {r['n']} | {r['median']:.3f} | {r['p90']:.3f} | "
            f"{r['p99']:.3f} | {r['mean']:.3f} | {r['mean_change']:+.3f} ± {r['mean_change_se']:.3f} | "
            f"{100 * r['moved']:.0f} % | {100 * r['worse']:.1f} % | {100 * r['better']:.1f} % |"
        )
    return lines


def markdown(result: dict) -> str:
    cpu = result["cpu"]
    lines = [
        f"# bench_gates ({cpu['model_name']}, AMX {'yes' if cpu['amx'] else 'no'}, {result['wall_s']:.0f} s)",
        "",
        f"Command: `{result['command']}`. Shipped weights {DEFAULT_WEIGHTS}, resample placement, one pass; "
        "`none` lets every member move, `sym+similarity=0.8` is the default, `raw` the input. Δmean: paired change of the mean error against `none` "
        "(same keypoints) and its standard error.",
        "",
        "## Stereo (motorcycle), error to the truth in px",
        "",
        *table(result["stereo"]["rows"]),
        "",
        "### Split by patch class",
        "",
        *table(result["stereo"]["rows"], ("smooth", "discontinuous", "invalid-in-patch")),
        "",
        f"## Synthetic planar scene ({result['planar']['views']} views, seed {result['planar']['seed']}), "
        "error to the truth in px",
        "",
        *table(result["planar"]["rows"]),
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--output", type=Path, default=ROOT / "outputs" / "bench_gates", help="folder for the table and JSON"
    )
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)"
    )
    parser.add_argument(
        "--stereo-keypoints",
        type=int,
        default=None,
        help="subsample the stereo keypoints to this many (default: all)",
    )
    args = parser.parse_args(argv)
    started = time.perf_counter()
    bench = load_module(ROOT / "pipelines" / "bench_real.py", "bench_real")
    model = load_weights(DEFAULT_WEIGHTS)
    inference = InferenceOptions(threads=args.threads)
    result = {
        "command": " ".join(["bench_gates.py", *(sys.argv[1:] if argv is None else argv)]),
        "cpu": bench.cpu_info(),
        "gates": gate_names(),
        "uncertainty_px": UNCERTAINTY_PX,
        "stereo": run_stereo(bench, model, inference, args.stereo_keypoints),
    }
    with tempfile.TemporaryDirectory() as work:
        result["planar"] = run_planar(bench, model, inference, Path(work))
    result["wall_s"] = time.perf_counter() - started
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "bench_gates.json").write_text(json.dumps(result, indent=2) + "\n")
    text = markdown(result)
    (args.output / "bench_gates.md").write_text(text)
    print(text)
    return result


if __name__ == "__main__":
    main()
