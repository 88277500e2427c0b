"""N-view refinement of a COLMAP database: every track member moves towards its track's fixed reference.

``refine_database`` runs the whole job, each step a function with its inputs and outputs explicit:
1. check and lock the database, work on a private copy (``atomic.DatabaseUpdate``);
2. read images, keypoints and matches, build tracks and pick references (``_read_tracks``);
3. per pass (``refine_pass``, its fixed inputs in a ``PassLayout``): ``decode`` each image once, in threads
   (``ImageDecoder``), at the working resolution, ``cut_patches`` of its track members into an on-disk
   store (``patch_store``); tracks whose last image is decoded go to the network, while later images keep
   decoding only if that leaves the network its cores (GPU, or spare CPU cores);
4. ``infer_chunk``: one ``refine_tracks`` call per chunk of whole tracks; ``place_chunk``: the network's
   offsets as keypoints (``place_members``), gathered in a ``PassResult``;
5. ``_write_refined``: x, y of the refined members back; references, keypoints in no track, all other
   columns, descriptors and matches stay bit-identical; record the run in the copy (``xrefine_runs``) and
   commit it atomically. A database that an earlier run refined is refused unless ``refine_again``; a run
   in place that refines nothing writes nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from xrefine_sfm.refinement.options import (
    as_record,
    at_least,
    between,
    nested,
    option,
    positive,
    with_changes,
)
from xrefine_sfm.refinement.options import check as check_options

from . import XRefineError, __version__, logger
from .atomic import DatabaseUpdate
from .database import MATCH_SOURCES, RUNS_TABLE, DatabaseContents, ImageInfo, read_database, write_keypoints
from .images import load_image, missing_images, working_size
from .inference import InferenceOptions, refine_tracks
from .model import HEADS, RGB_TO_GRAY, XRefineNet
from .model_tracks import GEOMETRY_STRATEGIES, ModelObservations, read_observations
from .patch_store import PatchStore
from .patches import extract_patches, extract_patches_bilinear, patch_base
from .report import RefinementReport
from .tracks import MODEL_STRATEGIES, REFERENCE_STRATEGIES, Tracks, edges_from_pairs
from .weights import load_weights, shipped_weights

DEFAULT_MAX_EDGE = 1600
DEFAULT_WEIGHTS = "xrefine_small_second"  # shipped in xrefine_sfm/weights/ (see its MODEL_CARD.md)
# How a track's reference and the network's offsets become keypoints (see place_members).
REFERENCE_MODES = {
    "resample": "the reference patch is cut by bilinear sampling centred exactly on the sub-pixel reference, "
    "so members are aligned to the reference itself; the reference stays where it is",
    "offset": "members are aligned to the centre of the reference's pixel, then moved by the reference's "
    "offset from that centre; the reference stays where it is",
    "snap": "the reference is moved to the centre of its pixel, which is what the network aligns members to; "
    "the track stays consistent, the reference moves by up to 0.5 px per axis",
    "official": "as the published model: members aligned to the centre of the reference's pixel, the reference "
    "left at its sub-pixel position (inconsistent by up to 0.5 px per axis)",
}
DEFAULT_REFERENCE_MODE = "resample"
DECODE_WORKERS = 2  # images decoded ahead of the network (OpenCV releases the GIL while decoding)
CHUNK_BATCHES = 8  # tracks go to the network in chunks of at least this many batches (whole tracks)


def _max_edge_problem(value: int) -> str | None:
    return None if value == 0 or value >= 16 else "use 0 (full resolution) or at least 16 pixels"


@dataclass
class RefineOptions:
    """Everything that changes what or how ``refine_database`` refines: the library's keyword arguments and
    the CLI's flags (``options.add_arguments``); ``cli`` marks the flags only ``refine`` has."""

    weights: str | Path | None = option(
        None,
        help="shipped weights name (default: xrefine_small_second), or the path of an official "
        "*_adjust_only_second_keypoint.pth checkpoint or of weights in our .pt format",
    )
    head: str | None = option(
        None,
        choices=HEADS,
        check_choices=False,  # load_weights checks it against the weights file
        help="override the head the weights imply (second = refine towards a fixed reference)",
    )
    max_edge: int = option(
        DEFAULT_MAX_EDGE,
        check=_max_edge_problem,
        help="refine at a working resolution with this long edge (px); 0 = full resolution",
    )
    reference: str = option(
        "degree", choices=REFERENCE_STRATEGIES, help="how each track's fixed reference keypoint is chosen"
    )
    reference_mode: str = option(
        DEFAULT_REFERENCE_MODE, choices=REFERENCE_MODES, help="how members are aligned with the reference"
    )
    min_confidence: float = option(
        0.0,
        check=between(0, 1),
        help="keep a member where it was when the network's confidence (how peaked its score "
        "map is: 0 flat .. 1 as sharp as it can be) is below this",
    )
    max_shift: float | None = option(
        None,
        type=float,
        check=positive,
        help="keep a member where it was when it would move farther than this many pixels "
        "(at the working resolution)",
    )
    passes: int = option(
        1,
        check=between(1, 5, "use 1 to 5"),
        help="refinement passes: a second pass re-cuts the member patches at the refined "
        "positions, for twice the time (measured with the shipped weights on rendered "
        "ETH3D-protocol scenes: accuracy at 1 cm +0.6 points with SIFT, +2.0 with XFeat)",
    )
    min_track_length: int = option(
        2,
        check=at_least(2, "a track needs at least 2 keypoints"),
        help="tracks with fewer keypoints are left alone",
    )
    inference: InferenceOptions = nested(InferenceOptions)
    quiet: bool = option(False, help="only warnings and the final summary")
    skip_missing: bool = option(
        False,
        help="refine the other images when some are missing under --image-path (their keypoints "
        "stay unchanged)",
    )
    # Only `refine` (refine-hloc sets these itself).
    overwrite: bool = option(
        False,
        cli="refine",
        help="let --output, --report and --output-model replace what already exists there",
    )
    refine_again: bool = option(
        False,
        cli="refine",
        help="refine a database that xrefine-sfm already refined (each run is recorded in its "
        "xrefine_runs table, which COLMAP ignores): its refined keypoints move once more",
    )
    matches: str = option(
        "verified", cli="refine", choices=MATCH_SOURCES, help="which correspondences form tracks"
    )
    dry_run: bool = option(
        False, cli="refine", help="build the tracks and print their statistics; refine and write nothing"
    )
    backup: bool = option(
        True,
        cli="refine",
        flag="--no-backup",
        help="do not keep a backup (NAME.bak) of the database when refining in place",
    )
    tracks_from: str | Path | None = option(
        None,
        cli="tracks",
        type=Path,
        help="COLMAP model made from this database (its 2D points are the database's keypoints): "
        "its 3D points are the tracks, instead of the database's matches",
    )

    def check(self) -> None:
        """Each option's own check (``options.check``), then the rule between two of them."""
        check_options(self)
        if self.reference in MODEL_STRATEGIES and self.tracks_from is None:
            raise XRefineError(f"--reference {self.reference}: needs a reconstruction (--tracks-from)")


def place_members(
    reference_xy: np.ndarray,
    member_xy: np.ndarray,
    delta: np.ndarray,
    confidence: np.ndarray,
    options: RefineOptions,
) -> tuple[np.ndarray, np.ndarray]:
    """New member positions [M, 2] (working pixels) and which members to move [M] bool.

    Every rule for turning the network's output into keypoints lives here. The network's offset is always
    measured from the centre of the member's pixel. What it aligned the member to depends on the reference
    mode: the reference's pixel centre (``official``, ``offset``, ``snap``) or the reference itself
    (``resample``, whose reference patch was cut at the sub-pixel position). Members whose confidence is
    below ``min_confidence`` or that would move farther than ``max_shift`` keep their position.
    """
    placed = patch_base(member_xy) + delta
    if options.reference_mode == "offset":
        placed += reference_xy - patch_base(reference_xy)
    accept = confidence >= options.min_confidence
    if options.max_shift is not None:
        accept &= np.hypot(*(placed - member_xy).T) <= options.max_shift
    return placed, accept


def place_references(reference_xy: np.ndarray, options: RefineOptions) -> np.ndarray | None:
    """New reference positions [R, 2] (working pixels), or None when references stay where they are."""
    return patch_base(reference_xy) if options.reference_mode == "snap" else None


def reference_patches_resampled(pixels: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """[R, 1, 11, 11] float16 gray patches centred exactly on ``xy`` (the ``resample`` mode's references).

    Gray with the network's own weights (grayscale and bilinear sampling commute), float16 to halve their
    memory: its rounding (< 2.5e-4) is far below one grey level (1/255).
    """
    patches = extract_patches_bilinear(pixels, xy)
    if patches.shape[1] == 3:
        patches = (
            RGB_TO_GRAY[0] * patches[:, 0] + RGB_TO_GRAY[1] * patches[:, 1] + RGB_TO_GRAY[2] * patches[:, 2]
        )[:, None]
    return patches.astype(np.float16)


def load_model(options: RefineOptions) -> XRefineNet:
    """The network of ``options.weights``; without weights, the shipped second-only default."""
    spec = options.weights
    if spec is None:
        shipped = shipped_weights()
        if DEFAULT_WEIGHTS not in shipped:
            names = f"shipped: {', '.join(shipped)}" if shipped else "no weights ship with this version"
            raise XRefineError(
                "no weights given: pass --weights with the path of an official "
                "*_adjust_only_second_keypoint.pth checkpoint or of weights in our .pt format "
                f"({names})"
            )
        spec = DEFAULT_WEIGHTS
    model = load_weights(spec, options.head)
    if model.head != "second":
        logger.warning(
            "%s has the two-view head; refining towards a fixed reference is what the second-only "
            "(*_adjust_only_second_keypoint) weights were trained for",
            spec,
        )
    return model


def refine_database(
    database: str | Path,
    image_path: str | Path,
    output: str | Path | None = None,
    options: RefineOptions | None = None,
    model: XRefineNet | None = None,
    **option_changes,
) -> RefinementReport:
    """Refine the tracked keypoints of ``database`` (in place, or into ``output``) and report what changed.

    ``option_changes`` override fields of ``options`` or of its ``InferenceOptions``
    (``refine_database(db, images, weights=path, threads=1)``); ``model`` overrides ``options.weights``
    (for callers that refine several databases with one network).
    """
    options = with_changes(options or RefineOptions(), **option_changes)
    options.check()
    database, image_path = Path(database), Path(image_path)
    output = Path(output) if output is not None else None
    if not image_path.is_dir():
        raise XRefineError(f"{image_path}: image folder not found")
    update = DatabaseUpdate(
        database, output, options.backup, options.dry_run, options.overwrite
    )  # checks targets
    if model is None and not options.dry_run:
        model = load_model(options)  # before any heavy work: a wrong path should fail at once
    report = _new_report(database, output, image_path, options, model)
    with update:
        report.previous_runs = len(update.runs)
        if not options.dry_run and not options.refine_again:
            _refuse_refined(database, update.runs)
        contents, images, tracks, scales = _read_tracks(
            update.work_path, database, image_path, options, report
        )
        if options.dry_run:
            report.keypoints_unchanged = report.keypoints_total
            return report
        refinement = _refine_passes(tracks, contents, images, image_path, scales, model, options, report)
        refinement.count(report, tracks)
        if len(refinement.moved) == 0 and output is None:
            return report  # nothing to write: the database and its backups stay as they are
        with report.timed("write"):
            _write_refined(update, tracks, contents, refinement, report, options)
        report.written = True
        report.backup = str(update.backup_path) if update.backup_path else None
    return report


def _new_report(
    database: Path, output: Path | None, image_path: Path, options: RefineOptions, model: XRefineNet | None
) -> RefinementReport:
    """The report of a run that is about to start: its options, and the weights, device and precision they
    resolve to (a missing GPU is refused here)."""
    try:
        torch_device = options.inference.resolve_device()
        precision = options.inference.resolved_precision(torch_device)
    except (RuntimeError, ValueError) as err:
        raise XRefineError(str(err)) from None
    return RefinementReport(
        database=str(database),
        output=str(output) if output else None,
        image_path=str(image_path),
        options=as_record(options),
        weights=None if model is None else str(model.metadata.get("source", options.weights)),
        device=str(torch_device),
        precision=precision,
    )


def _read_tracks(
    work_path: Path, database: Path, image_path: Path, options: RefineOptions, report: RefinementReport
) -> tuple[DatabaseContents, dict[int, ImageInfo], Tracks, np.ndarray]:
    """Read the working copy, check the images and build the tracks (references chosen); counted in
    ``report``. Returns the contents, the images by id, the tracks and each node's working scale."""
    with report.timed("read"):
        contents = read_database(work_path, database, options.matches)
    images = {im.image_id: im for im in contents.images}
    report.num_images = len(images)
    report.num_pairs = len(contents.pairs)
    report.keypoints_total = sum(len(k) for k in contents.keypoints.values())
    with report.timed("tracks"):
        observations = (
            read_observations(
                Path(options.tracks_from),
                contents,
                view_geometry=options.reference in GEOMETRY_STRATEGIES,
            )
            if options.tracks_from is not None
            else None
        )
    skipped = _check_images(contents, image_path, options.skip_missing, observations)
    report.images_skipped = [images[i].name for i in sorted(skipped)]
    with report.timed("tracks"):
        tracks, scales, report.keypoints_outside = _build_tracks(
            contents, images, skipped, options, observations
        )
    report.num_tracks = tracks.num_tracks
    report.track_length_histogram = tracks.length_histogram()
    report.keypoints_in_tracks = len(tracks)
    return contents, images, tracks, scales


@dataclass
class Refinement:
    """What all passes did, against the database's keypoints."""

    moved: np.ndarray  # [K] nodes that move
    new_xy: np.ndarray  # [K, 2] their new positions (full resolution)
    confidence: np.ndarray  # [members] of the last pass
    kept: np.ndarray  # [N] bool: members the gates kept in place in every pass

    def count(self, report: RefinementReport, tracks: Tracks) -> None:
        report.keypoints_refined = len(self.moved)
        report.keypoints_gated = int(self.kept.sum())
        report.references_moved = int(tracks.is_reference[self.moved].sum())
        report.keypoints_unchanged = report.keypoints_total - len(self.moved)
        report.set_confidence(self.confidence)


def _refine_passes(
    tracks: Tracks,
    contents: DatabaseContents,
    images: dict[int, ImageInfo],
    image_path: Path,
    scales: np.ndarray,
    model: XRefineNet,
    options: RefineOptions,
    report: RefinementReport,
) -> Refinement:
    """``options.passes`` passes; a later pass re-cuts the member patches at the refined positions."""
    current = contents
    kept = np.ones(len(tracks), bool)  # by the gates in every pass, so still where the database had them
    for _ in range(options.passes):
        result = refine_pass(tracks, current, images, image_path, scales, model, options, report)
        moved, new_xy = result.moved, result.new_xy[result.moved]
        kept &= result.gated
        if options.passes > 1:  # one pass is its own result
            refined, _ = _updated_keypoints(tracks, current, moved, new_xy)
            current = replace(current, keypoints={**current.keypoints, **refined})
    if options.passes > 1:  # what moved and where to, against the database's keypoints
        moved = _changed_nodes(tracks, contents, current)
        new_xy = _node_xy(tracks, current, moved)
    return Refinement(moved, new_xy, result.confidence[~tracks.is_reference], kept)


def _write_refined(
    update: DatabaseUpdate,
    tracks: Tracks,
    contents: DatabaseContents,
    refinement: Refinement,
    report: RefinementReport,
    options: RefineOptions,
) -> None:
    """Write the moved keypoints into the working copy and commit it, with this run's record."""
    refined, shifts = _updated_keypoints(tracks, contents, refinement.moved, refinement.new_xy)
    report.set_shifts(shifts)
    logger.info("writing %d refined keypoints of %d images", len(refinement.moved), len(refined))
    write_keypoints(update.work_path, refined)
    update.commit(_run_record(report, options))


def _refuse_refined(database: Path, runs: list[dict]) -> None:
    """Refining refined keypoints again moves them once more (and a backup would hold refined ones)."""
    refined = [run for run in runs if run["keypoints_refined"]]
    if refined:
        last = refined[-1]
        raise XRefineError(
            f"{database}: already refined by xrefine-sfm {last['version']} at {last['time']} "
            f"({last['keypoints_refined']} keypoints; {len(refined)} run(s) recorded in its "
            f"{RUNS_TABLE} table); pass --refine-again to refine the refined keypoints once more"
        )


def _run_record(report: RefinementReport, options: RefineOptions) -> dict:
    """The row of the ``xrefine_runs`` table that records this run in the database it writes."""
    weights = Path(report.weights) if report.weights else None
    return {
        "time": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "version": __version__,
        "options": json.dumps(asdict(options), default=str, sort_keys=True),
        "weights": report.weights,
        "weights_sha256": _sha256(weights) if weights is not None and weights.is_file() else None,
        "images": report.num_images,
        "tracks": report.num_tracks,
        "keypoints_total": report.keypoints_total,
        "keypoints_refined": report.keypoints_refined,
    }


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _node_xy(tracks: Tracks, contents: DatabaseContents, nodes: np.ndarray) -> np.ndarray:
    """[len(nodes), 2] float64 x, y of the given nodes, gathered image by image."""
    xy = np.empty((len(nodes), 2))
    ids = tracks.image_id[nodes]
    order = np.argsort(ids, kind="stable")
    unique, starts = np.unique(ids[order], return_index=True)
    for image_id, rows in zip(unique.tolist(), np.split(order, starts[1:])):
        xy[rows] = contents.keypoints[image_id][tracks.keypoint[nodes[rows]], :2]
    return xy


def _changed_nodes(tracks: Tracks, before: DatabaseContents, after: DatabaseContents) -> np.ndarray:
    nodes = np.arange(len(tracks))
    return nodes[np.any(_node_xy(tracks, before, nodes) != _node_xy(tracks, after, nodes), axis=1)]


def _build_tracks(
    contents: DatabaseContents,
    images: dict[int, ImageInfo],
    skipped: set[int],
    options: RefineOptions,
    observations: ModelObservations | None = None,
) -> tuple[Tracks, np.ndarray, int]:
    """Tracks over the images that are not skipped (from the database's matches, or from a model's 3D points
    when ``observations`` are given), references selected; each node's working scale; and how many matched
    keypoints were left out of the tracks because their patch cannot be cut (``_outside_keypoints``)."""
    outside = _outside_keypoints(contents, images, options.max_edge)
    if observations is None:
        pairs = [p for p in contents.pairs if p[0] not in skipped and p[1] not in skipped]
        image0, keypoint0, image1, keypoint1, weight = edges_from_pairs(pairs)
        out0, out1 = outside(image0, keypoint0), outside(image1, keypoint1)
        keep = ~(out0 | out1)
        tracks = Tracks.from_edges(
            image0[keep],
            keypoint0[keep],
            image1[keep],
            keypoint1[keep],
            weight[keep],
            min_length=options.min_track_length,
        )
        left_out = _log_outside(
            contents, images, np.r_[image0[out0], image1[out1]], np.r_[keypoint0[out0], keypoint1[out1]]
        )
        node_observations, source = None, f"{len(pairs)} image pairs ({options.matches} matches)"
    else:
        out = outside(observations.image_id, observations.keypoint) & ~np.isin(
            observations.image_id, list(skipped)
        )
        left_out = _log_outside(contents, images, observations.image_id[out], observations.keypoint[out])
        tracks, node_observations = observations.subset(~out).tracks(skipped, options.min_track_length)
        source = f"the 3D points of {options.tracks_from}"
    scales = _working_scales(tracks, images, options.max_edge)
    detection_scales = _detection_scales(tracks, contents, scales)
    if options.reference == "scale" and np.isnan(detection_scales).any():
        logger.warning("some keypoints have no scale (2 columns): references are chosen by degree")
    cost = (
        node_observations.reference_cost(options.reference, scales.mean(axis=1))
        if options.reference in MODEL_STRATEGIES
        else None
    )
    tracks.select_references(options.reference, detection_scales, cost)
    logger.info("%d tracks with %d keypoints from %s", tracks.num_tracks, len(tracks), source)
    if tracks.num_tracks == 0 and observations is not None:
        logger.warning(
            "no tracks: nothing to refine (no 3D point of %s has %d observations)",
            options.tracks_from,
            options.min_track_length,
        )
    elif tracks.num_tracks == 0:
        logger.warning(
            "no tracks: nothing to refine (no %s matches%s)",
            options.matches,
            "; --matches raw uses the unverified ones" if options.matches == "verified" else "",
        )
    return tracks, scales, left_out


def _outside_keypoints(contents: DatabaseContents, images: dict[int, ImageInfo], max_edge: int):
    """``outside(image_id [E], keypoint [E]) -> bool [E]``: the keypoints whose patch cannot be cut as the
    network was trained, because they lie outside [0, w) x [0, h) at the working resolution (as ``decode``
    computes it). There the patch's centre pixel is clamped into the image while the delta's base,
    floor(x) + 0.5, is not: the refined position would be off by a pixel or more. Detectors put keypoints
    there by rounding (hloc's SIFT up to 0.5 px past the border once imported); ``database.validate``
    rejects keypoints far outside."""
    ids = np.array(sorted(contents.keypoints), np.int64)
    flags = []
    for image_id in ids.tolist():
        im = images[image_id]
        work = np.array(working_size(im.width, im.height, max_edge), np.float64)
        xy = contents.keypoints[image_id][:, :2].astype(np.float64) * (work / (im.width, im.height))
        flags.append(((xy < 0) | (xy >= work)).any(axis=1))
    starts = np.r_[0, np.cumsum([len(f) for f in flags])].astype(np.int64)
    flat = np.concatenate(flags) if flags else np.zeros(0, bool)
    return lambda image_id, keypoint: flat[starts[np.searchsorted(ids, image_id)] + keypoint]


def _log_outside(
    contents: DatabaseContents, images: dict[int, ImageInfo], image_id: np.ndarray, keypoint: np.ndarray
) -> int:
    """Log once how many distinct matched keypoints were left unrefined as outside their image (one example
    named); returns the count."""
    nodes = np.unique(np.stack([image_id, keypoint], axis=1), axis=0) if len(image_id) else np.zeros((0, 2))
    if len(nodes):
        first, k = (int(v) for v in nodes[0])
        x, y = contents.keypoints[first][k, :2]
        im = images[first]
        logger.info(
            "%d matched keypoints lie outside their image (e.g. keypoint %d of %r at (%.2f, %.2f) in "
            "the %dx%d image): their patch cannot be cut, they are left unrefined",
            len(nodes),
            k,
            im.name,
            x,
            y,
            im.width,
            im.height,
        )
    return len(nodes)


def _check_images(
    contents: DatabaseContents,
    image_path: Path,
    skip_missing: bool,
    observations: ModelObservations | None = None,
) -> set[int]:
    """Ids of the matched (or, with ``observations``, observing) images whose files are missing (an error
    unless ``skip_missing``)."""
    matched = (
        sorted(observations.image_ids)
        if observations is not None
        else sorted({i for i, _, _ in contents.pairs} | {j for _, j, _ in contents.pairs})
    )
    names = {im.image_id: im.name for im in contents.images}
    missing = set(missing_images(image_path, [names[i] for i in matched]))
    if missing and not skip_missing:
        first = ", ".join(sorted(missing)[:3])
        raise XRefineError(
            f"{image_path}: {len(missing)} of {len(matched)} matched images are missing "
            f"(e.g. {first}); pass --skip-missing to refine the others"
        )
    if missing:
        logger.warning(
            "%s: skipping %d missing images (their keypoints stay unchanged)", image_path, len(missing)
        )
    return {i for i in matched if names[i] in missing}


def _per_node(tracks: Tracks, images: dict[int, ImageInfo], value) -> np.ndarray:
    """[N, 2] ``value(image)`` (a pair) of each node's image, computed once per image."""
    ids = np.unique(tracks.image_id)
    table = np.array([value(images[i]) for i in ids.tolist()], np.float64).reshape(len(ids), 2)
    return table[np.searchsorted(ids, tracks.image_id)]


def _working_scales(tracks: Tracks, images: dict[int, ImageInfo], max_edge: int) -> np.ndarray:
    """[N, 2] per-node (w_work / w, h_work / h) of the node's image."""

    def scale(im: ImageInfo) -> tuple[float, float]:
        w, h = working_size(im.width, im.height, max_edge)
        return w / im.width, h / im.height

    return _per_node(tracks, images, scale)


def _detection_scales(tracks: Tracks, contents: DatabaseContents, scales: np.ndarray) -> np.ndarray:
    """[N] each node's detection scale at the working resolution; NaN where the keypoints have 2 columns.

    4 columns are (x, y, scale, orientation); 6 are (x, y, a11, a12, a21, a22), scale as COLMAP computes it.
    """
    out = np.full(len(tracks), np.nan)
    for image_id, nodes in _nodes_by_image(tracks):
        kps = contents.keypoints[image_id][tracks.keypoint[nodes]].astype(np.float64)
        if kps.shape[1] == 4:
            out[nodes] = kps[:, 2]
        elif kps.shape[1] == 6:
            out[nodes] = 0.5 * (np.hypot(kps[:, 2], kps[:, 4]) + np.hypot(kps[:, 3], kps[:, 5]))
    return out * scales.mean(axis=1)


def _nodes_by_image(tracks: Tracks) -> list[tuple[int, np.ndarray]]:
    """[(image id, node indices of that image)] in image id order."""
    order = np.argsort(tracks.image_id, kind="stable")
    ids, starts = np.unique(tracks.image_id[order], return_index=True)
    return [(int(i), nodes) for i, nodes in zip(ids, np.split(order, starts[1:]))]


@dataclass(frozen=True)
class PassLayout:
    """What one pass knows of the nodes before it starts; every step reads it, none writes it.

    ``order``, ``slot``, ``ready_after`` and ``track_ends`` place the patches in the store so that the
    network reads whole tracks sequentially (``_processing_order``).
    """

    tracks: Tracks
    by_image: list[tuple[int, np.ndarray]]  # the nodes of each image, in decoding order
    xy_work: np.ndarray  # [N, 2] node positions at the working resolution
    scales: np.ndarray  # [N, 2] working / full resolution of each node's image
    image_size: np.ndarray  # [N, 2] full-resolution (width, height) of each node's image
    reference: np.ndarray  # [N] the reference node of each node's track
    order: np.ndarray
    slot: np.ndarray
    ready_after: np.ndarray
    track_ends: np.ndarray
    resample: bool  # reference patches are cut at their sub-pixel positions, outside the store

    @classmethod
    def build(
        cls,
        tracks: Tracks,
        contents: DatabaseContents,
        images: dict[int, ImageInfo],
        scales: np.ndarray,
        reference_mode: str,
    ) -> PassLayout:
        by_image = _nodes_by_image(tracks)
        return cls(
            tracks,
            by_image,
            _node_xy(tracks, contents, np.arange(len(tracks))) * scales,
            scales,
            _per_node(tracks, images, lambda im: (im.width, im.height)),
            tracks.reference_of_node(),
            *_processing_order(tracks, by_image),
            reference_mode == "resample",
        )


def decode(image: ImageInfo, image_path: Path, max_edge: int) -> np.ndarray:
    """The image's pixels at the working resolution."""
    work = working_size(image.width, image.height, max_edge)
    return load_image(image_path / image.name, (image.width, image.height), work)


def cut_patches(
    layout: PassLayout, pixels: np.ndarray, nodes: np.ndarray, store: PatchStore
) -> tuple[np.ndarray, np.ndarray] | None:
    """Write the patches of one image's ``nodes`` into their store slots (disjoint per image, so images are
    cut in parallel). Returns, in the ``resample`` mode, the tracks of the image's references and their
    patches cut at the sub-pixel positions, which do not go to the store."""
    is_ref = layout.tracks.is_reference[nodes]
    stored = nodes[~is_ref] if layout.resample else nodes
    store.write(layout.slot[stored], extract_patches(pixels, layout.xy_work[stored]))
    if not layout.resample:
        return None
    refs = nodes[is_ref]
    return layout.tracks.track[refs], reference_patches_resampled(pixels, layout.xy_work[refs])


def decode_and_cut(
    layout: PassLayout,
    image: ImageInfo,
    nodes: np.ndarray,
    image_path: Path,
    max_edge: int,
    store: PatchStore,
) -> tuple[np.ndarray, np.ndarray] | None:
    """One decoding thread's job: ``decode`` then ``cut_patches``."""
    return cut_patches(layout, decode(image, image_path, max_edge), nodes, store)


class ImageDecoder:
    """Images decoding ahead of the network, ``DECODE_WORKERS`` in flight and one more queued, in
    ``layout.by_image`` order."""

    def __init__(
        self,
        pool: ThreadPoolExecutor,
        layout: PassLayout,
        images: dict[int, ImageInfo],
        image_path: Path,
        max_edge: int,
        store: PatchStore,
    ):
        self.pool, self.layout, self.images = pool, layout, images
        self.image_path, self.max_edge, self.store = image_path, max_edge, store
        self.pending: deque = deque()
        self.submitted = 0
        self.fill()

    def fill(self) -> None:
        """Queue images until ``DECODE_WORKERS + 1`` are pending (or none are left)."""
        while len(self.pending) < DECODE_WORKERS + 1 and self.submitted < len(self.layout.by_image):
            image_id, nodes = self.layout.by_image[self.submitted]
            self.pending.append(
                self.pool.submit(
                    decode_and_cut,
                    self.layout,
                    self.images[image_id],
                    nodes,
                    self.image_path,
                    self.max_edge,
                    self.store,
                )
            )
            self.submitted += 1

    def next(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Wait for the oldest pending image; what ``decode_and_cut`` returned for it."""
        return self.pending.popleft().result()

    def wait_all(self) -> None:
        for future in self.pending:
            future.result()

    def cancel(self) -> None:
        for future in self.pending:
            future.cancel()


@dataclass
class ChunkPlacement:
    """Where one chunk's network output puts its members (full resolution) and, in ``snap``, references."""

    members: np.ndarray  # [M] nodes
    placed: np.ndarray  # [M, 2]
    accepted: np.ndarray  # [M] bool: moved (passed the gates and stayed inside the image)
    gated: np.ndarray  # [M] bool: kept in place by the confidence/shift gates
    confidence: np.ndarray  # [M]
    references: np.ndarray  # [R] nodes
    snapped: np.ndarray | None  # [R, 2], or None when references stay where they are


def infer_chunk(
    layout: PassLayout,
    nodes: np.ndarray,
    patches: np.ndarray,
    resampled: np.ndarray,
    model: XRefineNet,
    inference: InferenceOptions,
) -> tuple[np.ndarray, np.ndarray]:
    """The network's deltas and confidences of the members among ``nodes`` (whole tracks, store order),
    from their ``patches`` read from the store and, in ``resample``, the ``resampled`` reference patches."""
    is_ref = layout.tracks.is_reference[nodes]
    track = layout.tracks.track[nodes]
    local_track = np.cumsum(np.r_[True, track[1:] != track[:-1]]) - 1
    refs = nodes[is_ref]
    ref_patches = (
        resampled[layout.tracks.track[refs]].astype(np.float32) if layout.resample else patches[is_ref]
    )
    return refine_tracks(model, ref_patches, patches[~is_ref], local_track[~is_ref], inference)


def place_chunk(
    layout: PassLayout, nodes: np.ndarray, delta: np.ndarray, confidence: np.ndarray, options: RefineOptions
) -> ChunkPlacement:
    """The chunk's new keypoints at full resolution, by ``place_members`` and ``place_references``."""
    is_ref = layout.tracks.is_reference[nodes]
    refs, members = nodes[is_ref], nodes[~is_ref]
    xy = layout.xy_work
    placed, accept = place_members(xy[layout.reference[members]], xy[members], delta, confidence, options)
    placed /= layout.scales[members]
    # A keypoint pushed out of its image stays where it was: its patch was mostly padding.
    inside = (placed >= 0).all(axis=1) & (placed <= layout.image_size[members]).all(axis=1)
    snapped = place_references(xy[refs], options)
    return ChunkPlacement(
        members,
        placed,
        accept & inside,
        ~accept,
        confidence,
        refs,
        None if snapped is None else snapped / layout.scales[refs],
    )


@dataclass
class PassResult:
    """Every node's outcome of one pass, filled chunk by chunk."""

    new_xy: np.ndarray  # [N, 2] full resolution, where ``accepted``
    accepted: np.ndarray  # [N] bool: the node moves
    gated: np.ndarray  # [N] bool: the gates kept the member in place
    confidence: np.ndarray  # [N] float32, NaN for references

    @classmethod
    def empty(cls, num: int) -> PassResult:
        return cls(
            np.empty((num, 2)), np.zeros(num, bool), np.zeros(num, bool), np.full(num, np.nan, np.float32)
        )

    def record(self, chunk: ChunkPlacement) -> None:
        self.new_xy[chunk.members] = chunk.placed
        self.accepted[chunk.members] = chunk.accepted
        self.gated[chunk.members] = chunk.gated
        self.confidence[chunk.members] = chunk.confidence
        if chunk.snapped is not None:
            self.new_xy[chunk.references] = chunk.snapped
            self.accepted[chunk.references] = True

    @property
    def moved(self) -> np.ndarray:
        return np.flatnonzero(self.accepted)


def _infer_slots(
    layout: PassLayout,
    store: PatchStore,
    start: int,
    stop: int,
    chunk: int,
    resampled: np.ndarray,
    model: XRefineNet,
    options: RefineOptions,
    result: PassResult,
) -> None:
    """Infer and place the tracks in store slots ``start:stop`` into ``result``, chunk by chunk (whole
    tracks) even when many tracks complete at once."""
    while start < stop:
        end = _chunk_stop(layout.track_ends, start, chunk, stop)
        nodes = layout.order[start:end]
        delta, conf = infer_chunk(layout, nodes, store.read(start, end), resampled, model, options.inference)
        result.record(place_chunk(layout, nodes, delta, conf, options))
        start = end


def refine_pass(
    tracks: Tracks,
    contents: DatabaseContents,
    images: dict[int, ImageInfo],
    image_path: Path,
    scales: np.ndarray,
    model: XRefineNet,
    options: RefineOptions,
    report: RefinementReport,
) -> PassResult:
    """Decode images in threads, cut patches into a store, and run the network on every track whose images
    are all decoded, chunk by chunk; only one chunk of patches is ever read from the store."""
    layout = PassLayout.build(tracks, contents, images, scales, options.reference_mode)
    result = PassResult.empty(len(tracks))
    resampled = np.zeros((tracks.num_tracks if layout.resample else 0, 1, 11, 11), np.float16)
    chunk = CHUNK_BATCHES * options.inference.resolved_batch_size(options.inference.resolve_device(), model)
    overlap = decoding_overlaps_inference(options.inference)
    last = len(layout.by_image) - 1
    done = 0
    with PatchStore(len(tracks)) as store, ThreadPoolExecutor(DECODE_WORKERS) as pool:
        decoder = ImageDecoder(pool, layout, images, image_path, options.max_edge, store)
        try:
            for rank in tqdm(range(last + 1), desc="refine", unit="img", disable=options.quiet):
                with report.timed("decode_patches"):
                    references = decoder.next()
                decoder.fill()
                if references is not None:
                    resampled[references[0]] = references[1]
                ready = int(layout.ready_after[rank])
                if ready - done >= chunk or (rank == last and ready > done):
                    if not overlap:  # images in flight would compete with the network for the cores
                        with report.timed("decode_patches"):
                            decoder.wait_all()
                    with report.timed("inference"):
                        _infer_slots(layout, store, done, ready, chunk, resampled, model, options, result)
                    done = ready
        except BaseException:
            decoder.cancel()
            raise
    return result


def decoding_overlaps_inference(inference: InferenceOptions) -> bool:
    """Whether images keep decoding while the network runs: only when that does not take cores from it (a GPU
    network, or CPU threads that leave cores free). Measured on 2 cores, 262k track keypoints: overlapping made
    tracks of 2 take 4.9 s instead of 3.4 s (torch's threads wait on busy cores), tracks of 64 3.9 instead of 3.7.
    """
    if inference.resolve_device().type == "cuda":
        return True
    threads = inference.threads or torch.get_num_threads()
    return threads + DECODE_WORKERS <= (os.cpu_count() or 1)


def _chunk_stop(track_ends: np.ndarray, start: int, chunk: int, ready: int) -> int:
    """End of the inference chunk from slot ``start``: the first track end at least ``chunk`` slots on, at
    most ``ready``. Only one chunk of patches is ever read from the store, so memory stays bounded even when
    most tracks complete with the last image."""
    index = int(np.searchsorted(track_ends, start + chunk))
    return ready if index == len(track_ends) else min(ready, int(track_ends[index]))


def _processing_order(
    tracks: Tracks, by_image: list[tuple[int, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where each node waits in the patch store, so that the network can read whole tracks sequentially.

    Tracks are ordered by the image after which they are complete (images decode in ``by_image`` order),
    the nodes of a track contiguous. Returns ``order`` (node of each slot), ``slot`` (slot of each node) and
    ``ready_after`` [images]: how many leading slots hold complete tracks once images 0..r are decoded, and
    ``track_ends``: the slot after each track, in processing order.
    """
    image_rank = np.zeros(len(tracks), np.int64)
    for rank, (_, nodes) in enumerate(by_image):
        image_rank[nodes] = rank
    complete_after = (
        np.maximum.reduceat(image_rank, tracks.offsets[:-1]) if tracks.num_tracks else np.zeros(0, np.int64)
    )
    track_order = np.argsort(complete_after, kind="stable")
    lengths = tracks.lengths[track_order]
    first_slot = np.cumsum(lengths) - lengths
    order = np.repeat(tracks.offsets[:-1][track_order] - first_slot, lengths) + np.arange(len(tracks))
    slot = np.empty(len(tracks), np.int64)
    slot[order] = np.arange(len(tracks))
    ready_after = np.cumsum(np.bincount(complete_after, weights=tracks.lengths, minlength=len(by_image)))
    return order, slot, ready_after.astype(np.int64), np.cumsum(lengths)


def _updated_keypoints(
    tracks: Tracks, contents: DatabaseContents, moved: np.ndarray, new_xy: np.ndarray
) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """Full keypoint arrays of the images with moved nodes (all columns, only x, y of those changed) and
    each moved node's shift in full-resolution pixels."""
    refined: dict[int, np.ndarray] = {}
    shifts = np.empty(len(moved))
    member_image = tracks.image_id[moved]
    order = np.argsort(member_image, kind="stable")
    ids, starts = np.unique(member_image[order], return_index=True)
    for image_id, rows in zip(ids.tolist(), np.split(order, starts[1:])):
        kps = contents.keypoints[image_id].copy()
        index = tracks.keypoint[moved[rows]]
        new = new_xy[rows].astype(np.float32)
        shifts[rows] = np.hypot(*(new.astype(np.float64) - kps[index, :2].astype(np.float64)).T)
        kps[index, :2] = new
        refined[image_id] = kps
    return refined, shifts
