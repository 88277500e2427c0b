"""One refinement pass: decode each image once, cut its members' patches, run the network, place the members.

Each step is a function with its inputs and outputs explicit; what the steps of a run share is a
``RunContext`` and the fixed inputs of a pass are a frozen ``PassLayout``. ``decode`` runs in threads (``ImageDecoder``) at the working resolution and ``cut_patches``
writes the members' patches into an on-disk store (``patch_store``); tracks whose last image is decoded go to
the network (``infer_chunk``, one ``refine_tracks`` call per chunk of whole tracks), while later images keep
decoding only if that leaves the network its cores (GPU, or spare CPU cores); ``place_chunk`` turns the
network's offsets into keypoints (``place_members``), gathered in a ``PassResult``. In the ``resample`` mode a
second pass of the same kind runs with the roles swapped (``swapped_pass``: ``--symmetric`` and
``--min-similarity``).
"""

from __future__ import annotations

import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..colmap.database import DatabaseContents, ImageInfo
from ..network.images import load_image, working_size
from ..network.inference import InferenceOptions, refine_tracks
from ..network.model import RGB_TO_GRAY, XRefineNet
from ..network.patches import extract_patches, extract_patches_bilinear, patch_base, patch_to_image
from .gates import gate_members, patch_similarity
from .patch_store import PatchStore
from .refine_options import RefineOptions
from .report import RefinementReport
from .run_context import RunContext
from .tracks import Tracks

DECODE_WORKERS = 2  # images decoded ahead of the network (OpenCV releases the GIL while decoding)
CHUNK_BATCHES = 8  # tracks go to the network in chunks of at least this many batches (whole tracks)


@dataclass(frozen=True)
class PatchGrids:
    """Each node's patch sampling grid: ``step`` [N] its sample spacing in working pixels and ``angle`` [N]
    its turn in radians (``patches.patch_to_image``). Plain patches have 1 and 0; a member detected at
    another scale or orientation than its reference gets the ratio of the two scales and the difference of
    the two orientations (``engine._patch_grids``): its patch shows it as the reference's scale and upright."""

    step: np.ndarray
    angle: np.ndarray

    @classmethod
    def plain(cls, num: int) -> PatchGrids:
        return cls(np.ones(num), np.zeros(num))

    @property
    def resampled(self) -> np.ndarray:
        """[N] bool: the nodes whose patch is resampled (cut bilinearly, centred exactly on the node)."""
        return (self.step != 1) | (self.angle != 0)

    def of(self, nodes: np.ndarray) -> PatchGrids:
        return PatchGrids(self.step[nodes], self.angle[nodes])

    def count(self, report: RefinementReport) -> None:
        """The report's counts of members refined at their reference's scale and turned to its orientation."""
        report.keypoints_rescaled = int((self.step != 1).sum())
        report.keypoints_rotated = int((self.angle != 0).sum())


def place_members(
    reference_xy: np.ndarray,
    member_xy: np.ndarray,
    delta: np.ndarray,
    confidence: np.ndarray,
    options: RefineOptions,
    grids: PatchGrids | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """New member positions [M, 2] (working pixels) and which members to move [M] bool.

    Every rule for turning the network's output into keypoints lives here. The network's offset is always
    measured from the centre of the member's pixel. What it aligned the member to depends on the reference
    mode: the reference's pixel centre (``official``, ``offset``, ``snap``) or the reference itself
    (``resample``, whose reference patch was cut at the sub-pixel position). Members whose confidence is
    below ``min_confidence`` or that would move farther than ``max_shift`` keep their position
    (``gates.gate_members``). A member whose patch was resampled (``grids`` [M], see ``PatchGrids``) was
    centred exactly on it, and its delta is in the patch's pixels: scaled and turned back into the image's.
    """
    placed = patch_base(member_xy) + delta
    if grids is not None:
        resampled = grids.resampled
        grid = grids.of(resampled)
        placed[resampled] = member_xy[resampled] + patch_to_image(delta[resampled], grid.step, grid.angle)
    if options.reference_mode == "offset":
        placed += reference_xy - patch_base(reference_xy)
    return placed, gate_members(placed, member_xy, confidence, options)


def inside_image(placed: np.ndarray, image_size: np.ndarray) -> np.ndarray:
    """[M] bool: ``placed`` (full resolution) lies in its image. A keypoint pushed out of its image stays
    where it was: its patch was mostly padding."""
    return (placed >= 0).all(axis=1) & (placed <= image_size).all(axis=1)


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


def _node_xy(tracks: Tracks, contents: DatabaseContents, nodes: np.ndarray) -> np.ndarray:
    """[len(nodes), 2] float64 x, y of the given nodes, gathered image by image."""
    xy = np.empty((len(nodes), 2))
    ids = tracks.image_id[nodes]
    order = np.argsort(ids, kind="stable")
    unique, starts = np.unique(ids[order], return_index=True)
    for image_id, rows in zip(unique.tolist(), np.split(order, starts[1:])):
        xy[rows] = contents.keypoints[image_id][tracks.keypoint[nodes[rows]], :2]
    return xy


def _per_node(tracks: Tracks, images: dict[int, ImageInfo], value) -> np.ndarray:
    """[N, 2] ``value(image)`` (a pair) of each node's image, computed once per image."""
    ids = np.unique(tracks.image_id)
    table = np.array([value(images[i]) for i in ids.tolist()], np.float64).reshape(len(ids), 2)
    return table[np.searchsorted(ids, tracks.image_id)]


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
    patch_grids: PatchGrids  # plain, or for members detected unlike their reference, resampled

    @classmethod
    def build(cls, run: RunContext, patch_grids: PatchGrids | None = None) -> PassLayout:
        tracks = run.tracks
        by_image = _nodes_by_image(tracks)
        return cls(
            tracks,
            by_image,
            _node_xy(tracks, run.contents, np.arange(len(tracks))) * run.scales,
            run.scales,
            _per_node(tracks, run.images, lambda im: (im.width, im.height)),
            tracks.reference_of_node(),
            *_processing_order(tracks, by_image),
            run.options.reference_mode == "resample",
            PatchGrids.plain(len(tracks)) if patch_grids is None else patch_grids,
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
    resampled = stored[layout.patch_grids.resampled[stored]]
    if len(resampled):
        grid = layout.patch_grids.of(resampled)
        patches = extract_patches_bilinear(pixels, layout.xy_work[resampled], grid.step, grid.angle)
        store.write(layout.slot[resampled], np.round(patches * 255))  # the store's uint8, like the others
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
    """Images decoding ahead of the network, ``in_flight`` (the pool's threads) at a time and one more
    queued, in ``layout.by_image`` order."""

    def __init__(
        self,
        pool: ThreadPoolExecutor,
        layout: PassLayout,
        images: dict[int, ImageInfo],
        image_path: Path,
        max_edge: int,
        store: PatchStore,
        in_flight: int = DECODE_WORKERS,
    ):
        self.pool, self.layout, self.images = pool, layout, images
        self.image_path, self.max_edge, self.store = image_path, max_edge, store
        self.in_flight = in_flight
        self.pending: deque = deque()
        self.submitted = 0
        self.fill()

    def fill(self) -> None:
        """Queue images until ``in_flight + 1`` are pending (or none are left)."""
        while len(self.pending) < self.in_flight + 1 and self.submitted < len(self.layout.by_image):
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
    placed, accept = place_members(
        xy[layout.reference[members]], xy[members], delta, confidence, options, layout.patch_grids.of(members)
    )
    placed /= layout.scales[members]
    inside = inside_image(placed, layout.image_size[members])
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
    # [T, 1, 11, 11] float16 each track's reference patch cut at the reference (``resample`` mode), for
    # the swapped run's similarity check; None in the other modes
    reference_patches: np.ndarray | None = None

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
    run: RunContext, patch_grids: PatchGrids | None = None, progress: tqdm | None = None
) -> PassResult:
    """Decode images in threads, cut patches into a store, and run the network on every track whose images
    are all decoded, chunk by chunk; only one chunk of patches is ever read from the store. ``patch_grids``:
    see ``PassLayout``; ``progress``: the run's one bar (``engine``), which counts this network run and
    shows its image."""
    tracks, model, options, report = run.tracks, run.model, run.options, run.report
    layout = PassLayout.build(run, patch_grids)
    result = PassResult.empty(len(tracks))
    resampled = np.zeros((tracks.num_tracks if layout.resample else 0, 1, 11, 11), np.float16)
    chunk = CHUNK_BATCHES * options.inference.resolved_batch_size(options.inference.resolve_device(), model)
    overlap = decoding_overlaps_inference(options.inference)
    last = len(layout.by_image) - 1
    done = 0
    workers = decode_threads(options.inference)
    with PatchStore(len(tracks)) as store, ThreadPoolExecutor(workers) as pool:
        decoder = ImageDecoder(pool, layout, run.images, run.image_path, options.max_edge, store, workers)
        try:
            for rank in range(last + 1):
                if progress is not None:
                    progress.set_postfix_str(f"image {rank + 1}/{last + 1}")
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
    if progress is not None:
        progress.update()
    if layout.resample:
        result.reference_patches = resampled
    return result


@dataclass
class SwappedRun:
    """What the network gives with the roles swapped (``run_swapped``), for the ``members`` [M] it ran on."""

    members: np.ndarray  # [M] nodes
    back: np.ndarray  # [M, 2] where each member's reference would move, its working px
    similarity: np.ndarray  # [M] the member's patch at its refined position against the reference's


def run_swapped(run: RunContext, forward: PassResult, progress: tqdm | None = None) -> SwappedRun:
    """The swapped run of the accepted members of ``forward`` (``backward_tracks``, one more
    ``refine_pass``): the refined member's patch, cut bilinearly at its refined position p, as the reference
    and the reference's pixel-centred patch as the member. If the refined member is off by e, the
    reference moves by about +e (``back``)."""
    tracks, contents, scales, options = run.tracks, run.contents, run.scales, run.options
    members = np.flatnonzero(forward.accepted & ~tracks.is_reference)
    refs = tracks.reference_of_node()[members]
    ref_xy = _node_xy(tracks, contents, refs)
    back_tracks, back_contents = backward_tracks(tracks, contents, members, refs, forward.new_xy[members])
    back_scales = np.stack([scales[members], scales[refs]], axis=1).reshape(-1, 2)
    swapped = replace(run, tracks=back_tracks, contents=back_contents, scales=back_scales)
    backward = refine_pass(replace(swapped, options=ungated(options)), progress=progress)
    similarity = patch_similarity(
        forward.reference_patches[tracks.track[members]], backward.reference_patches[: len(members)]
    )
    return SwappedRun(members, (backward.new_xy[1::2] - ref_xy) * scales[refs], similarity)


def swapped_pass(run: RunContext, forward: PassResult, progress: tqdm | None = None) -> PassResult:
    """The members of an ungated ``forward`` pass checked by running the network with the roles swapped
    (``run_swapped``), which gives two things:
    - ``symmetric``: p - back / 2 splits the difference between the two directions (measured on the real
      stereo pair and rendered planes: pipelines/bench_gates.py); without it the member stays at p;
    - the member's patch at p, whose similarity to the forward run's reference patch ``min_similarity``
      judges (``gates.patch_similarity``).
    The gates then judge the final estimate (working pixels) and every member pushed out of its image stays
    where it was.
    """
    tracks, contents, scales, options, report = run.tracks, run.contents, run.scales, run.options, run.report
    swapped = run_swapped(run, forward, progress)
    members, back, similarity = swapped.members, swapped.back, swapped.similarity
    start = _node_xy(tracks, contents, members)
    member_scale = scales[members]
    placed = forward.new_xy[members] * member_scale
    if options.symmetric:
        placed -= 0.5 * back
    accept = gate_members(placed, start * member_scale, forward.confidence[members], options, similarity)
    placed /= member_scale
    size = _per_node(tracks, run.images, lambda im: (im.width, im.height))[members]
    result = PassResult.empty(len(tracks))
    result.confidence[:] = forward.confidence
    result.new_xy[members] = placed
    result.accepted[members] = accept & inside_image(placed, size)
    result.gated[members] = ~accept
    report.swapped_checked = len(members)
    report.keypoints_dissimilar = int((similarity < options.min_similarity).sum())
    report.symmetric_shift_px_median = (
        float(np.median(np.hypot(*back.T))) / 2 if options.symmetric and len(members) else None
    )
    return result


def keep_forward(run: RunContext, checked: PassResult, forward: PassResult, nodes: np.ndarray) -> PassResult:
    """``checked`` with the members ``nodes`` placed where the ungated ``forward`` pass put them, judged by
    the confidence and shift gates: the members refined on resampled patches (``PatchGrids``), which the
    swapped run (cut at the image's own scale and orientation) cannot judge."""
    nodes = nodes[forward.accepted[nodes]]
    scales = run.scales[nodes]
    start = _node_xy(run.tracks, run.contents, nodes) * scales
    accept = gate_members(forward.new_xy[nodes] * scales, start, forward.confidence[nodes], run.options)
    checked.new_xy[nodes] = forward.new_xy[nodes]
    checked.accepted[nodes] = accept
    checked.gated[nodes] = ~accept
    return checked


def ungated(options: RefineOptions) -> RefineOptions:
    """``options`` without the confidence and shift gates: the passes of ``swapped_pass`` (its estimate is
    gated once both directions are known)."""
    return replace(options, min_confidence=0.0, max_shift=None)


def backward_tracks(
    tracks: Tracks, contents: DatabaseContents, members: np.ndarray, refs: np.ndarray, refined_xy: np.ndarray
) -> tuple[Tracks, DatabaseContents]:
    """The swapped runs of ``swapped_pass`` as tracks of two nodes: member ``members[j]`` at
    ``refined_xy[j]`` (full resolution) as the reference of track j, its reference ``refs[j]`` as the member.

    A reference serves every member of its track, so its node repeats; each node gets its own keypoint index
    in a ``DatabaseContents`` holding only these positions (float64, the refined ones unrounded).
    """
    num = len(members)
    image_id = np.stack([tracks.image_id[members], tracks.image_id[refs]], axis=1).ravel()
    xy = np.stack([refined_xy, _node_xy(tracks, contents, refs)], axis=1).reshape(-1, 2)
    back = Tracks(
        image_id=image_id,
        keypoint=np.zeros(2 * num, np.int64),
        track=np.repeat(np.arange(num, dtype=np.int64), 2),
        offsets=np.arange(0, 2 * num + 1, 2, dtype=np.int64),
        degree=np.ones(2 * num, np.int64),
        is_reference=np.tile([True, False], num),
    )
    keypoints = {}
    for image, nodes in _nodes_by_image(back):
        back.keypoint[nodes] = np.arange(len(nodes))
        keypoints[image] = xy[nodes]
    return back, replace(contents, keypoints=keypoints)


def decode_threads(inference: InferenceOptions) -> int:
    """Images decoded at a time: ``DECODE_WORKERS``, or ``threads`` where fewer are set, so that `--threads
    1` (a Dask worker of one thread, a process beside other jobs) keeps to one core. Decoding does not
    overlap the network on such cores, but two decoding threads made a worker with `--threads 1` use 1.23
    cores: 1 + its share of time spent decoding (pipelines/bench_workers.py, docs/cluster.md)."""
    return min(DECODE_WORKERS, inference.threads or DECODE_WORKERS)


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
