"""N-view refinement of a COLMAP database: every track member moves towards its track's fixed reference.

``refine_database`` runs the whole job, each step a function with its inputs and outputs explicit; once the
tracks are built, what the later steps share is one ``RunContext`` (one pass of the network over the tracks
is ``refinement.passes``):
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
from contextlib import nullcontext
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import XRefineError, __version__, logger
from ..colmap.atomic import DatabaseUpdate
from ..colmap.database import (
    RUNS_TABLE,
    DatabaseContents,
    ImageInfo,
)
from ..colmap.database_stream import StoredKeypoints, StreamedDatabase, open_streamed
from ..colmap.keypoints_rows import KeypointsChange
from ..network.images import check_image_folder, missing_images, working_size
from ..network.model import XRefineNet
from ..network.weights import load_weights, shipped_weights
from ..sfm.reconstruction_tracks import GEOMETRY_STRATEGIES, ModelObservations, read_observations
from .database_tracks import database_tracks
from .fusion import fused_pass
from .gates import scale_change_ok
from .options import (
    as_record,
    with_changes,
)
from .passes import (
    PatchGrids,
    _node_xy,
    keep_forward,
    refine_pass,
    swapped_pass,
    ungated,
)
from .refine_options import DEFAULT_MAX_EDGE as DEFAULT_MAX_EDGE
from .refine_options import DEFAULT_REFERENCE_MODE as DEFAULT_REFERENCE_MODE
from .refine_options import DEFAULT_WEIGHTS, RefineOptions
from .refine_options import REFERENCE_MODES as REFERENCE_MODES
from .report import RefinementReport
from .run_context import RunContext
from .shards import planned
from .tracks import MODEL_STRATEGIES, Tracks


def load_network(options: RefineOptions) -> XRefineNet:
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
    label: str | None = None,
    **option_changes,
) -> RefinementReport:
    """Refine the tracked keypoints of ``database`` (in place, or into ``output``) and report what changed.

    ``label`` names the input on the progress bar (default: the database's file name).
    ``option_changes`` override fields of ``options`` or of its ``InferenceOptions``
    (``refine_database(db, images, weights=path, threads=1)``); ``model`` overrides ``options.weights``
    (for callers that refine several databases with one network).
    """
    options = with_changes(options or RefineOptions(), **option_changes)
    options.check()
    database, image_path = Path(database), Path(image_path)
    output = Path(output) if output is not None else None
    check_image_folder(image_path)
    update = DatabaseUpdate(
        database, output, options.backup, options.dry_run, options.overwrite, options.write
    )  # checks targets
    if model is None and not options.dry_run:
        model = load_network(options)  # before any heavy work: a wrong path should fail at once
    report = _new_report(database, output, image_path, options, model)
    with _cluster(options) as cluster, update:  # connected first: an unreachable scheduler writes nothing
        report.previous_runs = len(update.runs)
        if not options.dry_run and not options.refine_again:
            _refuse_refined(database, update.runs)
        contents, images, tracks, scales = _read_tracks(
            update.work_path, database, image_path, options, report
        )
        if options.dry_run:
            report.keypoints_unchanged = report.keypoints_total
            if options.cluster.enabled:  # the shards a cluster would refine; none is started
                report.cluster = {
                    "where": "no cluster (a dry run)",
                    **planned(tracks, options.cluster.shard_size)[1],
                }
            return report
        run = RunContext(tracks, contents, images, image_path, scales, model, options, report)
        label = label or database.name
        if cluster is None:
            refinement = _refine_passes(run, label)
        else:  # the same passes, shard by shard on the workers
            refinement = Refinement(*cluster.refine(run, label, _refine_passes))
        refinement.count(report, tracks)
        if len(refinement.moved) == 0 and output is None:
            return report  # nothing to write: the database and its backups stay as they are
        with report.timed("write"):
            _write_refined(update, run, refinement)
        report.written = True
        report.backup = str(update.backup_path) if update.backup_path else None
        report.backup_rows = update.rows
    return report


def _cluster(options: RefineOptions):
    """The Dask cluster of ``options.cluster`` as a context (``dask_runner``), or none: this process refines."""
    if not options.cluster.enabled or options.dry_run:
        return nullcontext()
    from .dask_runner import DaskRefiner  # distributed: only for a run on a cluster

    return DaskRefiner.connect(options.cluster)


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
        stream = open_streamed(work_path, database, options.matches)
    contents = DatabaseContents(stream.images, stream.keypoints)  # keypoints read image by image
    images = {im.image_id: im for im in contents.images}
    report.num_images = len(images)
    report.num_pairs = len(stream.pair_ids)
    report.keypoints_total = sum(stream.keypoint_counts.values())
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
    matched = sorted(observations.image_ids) if observations is not None else stream.matched_image_ids
    skipped = _check_images(contents, image_path, options.skip_missing, matched)
    report.images_skipped = [images[i].name for i in sorted(skipped)]
    with report.timed("tracks"):
        tracks, scales, report.keypoints_outside = _build_tracks(
            contents, images, skipped, options, stream if observations is None else observations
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


def _refine_passes(run: RunContext, label: str) -> Refinement:
    """``options.passes`` passes, under one progress bar labelled ``label`` (each network run a step); a
    later pass re-cuts the member patches at the refined positions. With
    ``swapped_run`` each pass runs ungated and ``swapped_pass`` gates its own estimate. Members whose
    detection scale or orientation differs too much from their reference's are refined on patches resampled
    to the reference's scale and orientation (``_patch_grids``) and keep their forward placement. With ``fusion`` > 1 each pass is a
    ``fused_pass`` instead: every keypoint placed by a solve over several alignments per keypoint, then
    swapped-checked as above."""
    tracks, options = run.tracks, run.options
    current = run  # a later pass starts from the keypoints the pass before refined
    kept = np.ones(len(tracks), bool)  # by the gates in every pass, so still where the database had them
    forward = ungated(options) if options.swapped_run else options
    grids = _patch_grids(run)
    resampled = np.flatnonzero(grids.resampled)
    grids.count(run.report)
    runs = options.passes * (2 if options.swapped_run else 1)
    with tqdm(total=runs, desc=f"refining {label}", unit="run", disable=options.quiet) as progress:
        for _ in range(options.passes):
            if options.fusion > 1:  # runs its own swapped check, in each reference's frame
                result = fused_pass(current, _patch_grids, options.fusion, progress)
            else:
                result = refine_pass(replace(current, options=forward), grids, progress)
                if options.swapped_run:
                    others = replace(result, accepted=result.accepted & ~grids.resampled)
                    checked = swapped_pass(current, others, progress)
                    result = keep_forward(current, checked, result, resampled)
            moved, new_xy = result.moved, result.new_xy[result.moved]
            kept &= result.gated
            if options.passes > 1:  # one pass is its own result
                refined, _ = _updated_keypoints(tracks, current.contents, moved, new_xy)
                keypoints = {**current.contents.keypoints, **refined}
                current = replace(current, contents=replace(current.contents, keypoints=keypoints))
    if options.passes > 1:  # what moved and where to, against the database's keypoints
        moved = _changed_nodes(tracks, run.contents, current.contents)
        new_xy = _node_xy(tracks, current.contents, moved)
    return Refinement(moved, new_xy, result.confidence[~tracks.is_reference], kept)


def _write_refined(update: DatabaseUpdate, run: RunContext, refinement: Refinement) -> None:
    """Write the moved keypoints (one image's array at a time) and commit, with this run's record."""
    if isinstance(run.contents.keypoints, StoredKeypoints):  # read from the file that is written next
        run.contents.keypoints.close()
    shifts = np.empty(len(refinement.moved))
    image_ids, change = _keypoints_change(run.tracks, refinement.moved, refinement.new_xy, shifts)
    logger.info("writing %d refined keypoints of %d images", len(refinement.moved), len(image_ids))
    update.write(image_ids, change, _run_record(run.report, run.options))
    run.report.set_shifts(shifts)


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


def _changed_nodes(tracks: Tracks, before: DatabaseContents, after: DatabaseContents) -> np.ndarray:
    nodes = np.arange(len(tracks))
    return nodes[np.any(_node_xy(tracks, before, nodes) != _node_xy(tracks, after, nodes), axis=1)]


def _build_tracks(
    contents: DatabaseContents,
    images: dict[int, ImageInfo],
    skipped: set[int],
    options: RefineOptions,
    source: StreamedDatabase | ModelObservations,
) -> tuple[Tracks, np.ndarray, int]:
    """Tracks over the images that are not skipped (from the database's matches as they stream past, or
    from a model's 3D points when ``source`` holds its observations), references selected; each node's
    working scale; and how many matched keypoints were left out of the tracks because their patch cannot be cut (``_outside_keypoints``)."""
    outside = _outside_keypoints(contents, images, options.max_edge)
    observations = source if isinstance(source, ModelObservations) else None
    if observations is None:
        built = database_tracks(source, skipped, outside, options.min_track_length)
        tracks = built.tracks
        left_out = _log_outside(contents, images, built.outside_image, built.outside_keypoint)
        node_observations, described = None, f"{built.num_pairs} image pairs ({options.matches} matches)"
    else:
        out = outside(observations.image_id, observations.keypoint) & ~np.isin(
            observations.image_id, list(skipped)
        )
        left_out = _log_outside(contents, images, observations.image_id[out], observations.keypoint[out])
        tracks, node_observations = observations.subset(~out).tracks(skipped, options.min_track_length)
        described = f"the 3D points of {options.tracks_from}"
    # Detection scales and references before the working scales: the [N] float64 arrays and the [N, 2]
    # one never all at once (10^5 images: 1.5 x 10^8 nodes), the working scales looked up by image.
    image_scales = _image_scales(tracks, images, options.max_edge)
    detection_scales = _detection_scales(tracks, contents, image_scales=image_scales)
    if options.reference == "scale" and np.isnan(detection_scales).any():
        logger.warning("some keypoints have no scale (2 columns): references are chosen by degree")
    cost = (
        node_observations.reference_cost(options.reference, image_scales.mean(axis=1)[tracks.image_id])
        if options.reference in MODEL_STRATEGIES
        else None
    )
    tracks.select_references(options.reference, detection_scales, cost)
    del detection_scales, cost
    scales = image_scales[tracks.image_id]
    logger.info("%d tracks with %d keypoints from %s", tracks.num_tracks, len(tracks), described)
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
    matched: list[int],
) -> set[int]:
    """Ids of the ``matched`` (or observing) images whose files are missing (an error unless
    ``skip_missing``)."""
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


def _patch_grids(run: RunContext) -> PatchGrids:
    """Each node's patch grid (``passes.PatchGrids``). Its step is the ratio of a member's detection scale to
    its reference's where that exceeds ``max_scale_change`` (either way), else 1; its angle the difference
    of their detection orientations where that exceeds ``max_rotation_change`` degrees, else 0.

    Measured on the Sacre Coeur photos (SIFT, held-out reprojection): members beyond sqrt(2) of their
    reference's scale ended 0.04 px worse in median on plain patches than left alone, and improved the mean
    from 0.935 to 0.895 px on patches at the reference's scale. The network only saw both patches upright:
    on the training photos its p90 doubled on members turned >= 30 deg (docs/refinement.md). Only in the
    ``resample`` mode, whose placement is exact for a patch centred on the member.
    """
    tracks, options = run.tracks, run.options
    grids = PatchGrids.plain(len(tracks))
    if options.reference_mode != "resample":
        return grids
    member = ~tracks.is_reference
    reference = tracks.reference_of_node()
    if options.max_scale_change:
        detection = _detection_scales(tracks, run.contents, run.scales)
        far = ~scale_change_ok(detection, detection[reference], options.max_scale_change) & member
        grids.step[far] = detection[far] / detection[reference][far]
    if options.max_rotation_change:
        orientation = _detection_orientations(tracks, run.contents)
        turn = np.angle(np.exp(1j * (orientation - orientation[reference])))  # wrapped to (-pi, pi]
        far = (np.abs(turn) > np.deg2rad(options.max_rotation_change)) & member  # NaN (2 columns): False
        grids.angle[far] = turn[far]
    return grids


def _image_scales(tracks: Tracks, images: dict[int, ImageInfo], max_edge: int) -> np.ndarray:
    """[max image id + 1, 2] (w_work / w, h_work / h) of each image with nodes (0 for the others): a node's
    working scale is its image's row."""

    def scale(im: ImageInfo) -> tuple[float, float]:
        w, h = working_size(im.width, im.height, max_edge)
        return w / im.width, h / im.height

    ids = np.unique(tracks.image_id)
    table = np.zeros((int(ids.max(initial=0)) + 1, 2))
    table[ids] = np.array([scale(images[i]) for i in ids.tolist()], np.float64).reshape(len(ids), 2)
    return table


def _detection_scales(
    tracks: Tracks,
    contents: DatabaseContents,
    scales: np.ndarray | None = None,
    image_scales: np.ndarray | None = None,
) -> np.ndarray:
    """[N] each node's detection scale at the working resolution; NaN where the keypoints have 2 columns.
    The working scales are the nodes' ``scales`` [N, 2], or their images' rows of ``image_scales``
    (``_image_scales``: then no [N] array of them is made).

    4 columns are (x, y, scale, orientation); 6 are (x, y, a11, a12, a21, a22), scale as COLMAP computes it.
    """
    mean = image_scales.mean(axis=1) if image_scales is not None else None

    def working_scale(image_id: int, nodes: np.ndarray, kps: np.ndarray) -> np.ndarray | None:
        detected = _scale_of_shape(kps)
        if detected is None:
            return None
        return detected * (mean[image_id] if mean is not None else scales[nodes].mean(axis=1))

    return _per_detection(tracks, contents, working_scale)


def _detection_orientations(tracks: Tracks, contents: DatabaseContents) -> np.ndarray:
    """[N] each node's detection orientation in radians (x toward y); NaN where the keypoints have 2
    columns. As COLMAP computes it: the 4th column, or atan2(a21, a11) of the 6-column affine shape. The
    working resolution keeps the aspect ratio, so it keeps the orientation too."""
    return _per_detection(tracks, contents, lambda image_id, nodes, kps: _orientation_of_shape(kps))


def _scale_of_shape(kps: np.ndarray) -> np.ndarray | None:
    if kps.shape[1] == 4:
        return kps[:, 2]
    if kps.shape[1] == 6:
        return 0.5 * (np.hypot(kps[:, 2], kps[:, 4]) + np.hypot(kps[:, 3], kps[:, 5]))
    return None


def _orientation_of_shape(kps: np.ndarray) -> np.ndarray | None:
    if kps.shape[1] == 4:
        return kps[:, 3]
    if kps.shape[1] == 6:
        return np.arctan2(kps[:, 4], kps[:, 2])
    return None


def _per_detection(tracks: Tracks, contents: DatabaseContents, of_shape) -> np.ndarray:
    """[N] ``of_shape(image id, its nodes, their keypoint rows [K, columns] float64)`` (None: NaN), image by
    image.

    Nodes are grouped by image through one argsort and the images' node counts: the temporary arrays are 8
    bytes per node, not 35 (10^5 images: 1.5 x 10^8 nodes).
    """
    out = np.full(len(tracks), np.nan)
    order = np.argsort(tracks.image_id, kind="stable")
    counts = np.bincount(tracks.image_id)
    ends = np.cumsum(counts)
    for image_id in np.flatnonzero(counts).tolist():
        nodes = order[ends[image_id] - counts[image_id] : ends[image_id]]
        kps = contents.keypoints[image_id][tracks.keypoint[nodes]].astype(np.float64)
        value = of_shape(image_id, nodes, kps)
        if value is not None:
            out[nodes] = value
    return out


def _updated_keypoints(
    tracks: Tracks, contents: DatabaseContents, moved: np.ndarray, new_xy: np.ndarray
) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """Full keypoint arrays of the images with moved nodes (all columns, only x, y of those changed) and
    each moved node's shift in full-resolution pixels."""
    shifts = np.empty(len(moved))
    image_ids, change = _keypoints_change(tracks, moved, new_xy, shifts)
    return {i: change(i, contents.keypoints[i]) for i in image_ids}, shifts


def _keypoints_change(
    tracks: Tracks, moved: np.ndarray, new_xy: np.ndarray, shifts: np.ndarray
) -> tuple[list[int], KeypointsChange]:
    """The images with moved nodes and ``change(image_id, keypoints)``: a copy of that image's keypoints
    with the moved x, y (all other columns kept), filling ``shifts`` [len(moved)] with their shifts in
    full-resolution pixels. The write applies it one image at a time: all arrays at once would be 19 GB at
    10^5 images x 8k keypoints x 6 columns."""
    member_image = tracks.image_id[moved]
    order = np.argsort(member_image, kind="stable")
    ids, starts = np.unique(member_image[order], return_index=True)
    ends = np.r_[starts[1:], len(order)]
    span = {
        image_id: (start, end) for image_id, start, end in zip(ids.tolist(), starts.tolist(), ends.tolist())
    }

    def change(image_id: int, keypoints: np.ndarray) -> np.ndarray:
        rows = order[slice(*span[image_id])]
        kps = np.array(keypoints)  # a copy: a stored blob is read-only
        index = tracks.keypoint[moved[rows]]
        new = new_xy[rows].astype(np.float32)
        shifts[rows] = np.hypot(*(new.astype(np.float64) - kps[index, :2].astype(np.float64)).T)
        kps[index, :2] = new
        return kps

    return ids.tolist(), change
