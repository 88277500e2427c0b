"""The fused pass (``--fusion K``): every keypoint of a track placed by a robust solve over K network
alignments per keypoint, instead of by one alignment to one fixed reference.

With one reference a track inherits that reference's own detection error, and a poor reference spoils all
of its members. Here each track gets K anchors (its reference, then its best-connected other keypoints) and
one *star* per anchor: the anchor as the reference, every other keypoint of the track as a member. One
``refine_pass`` over all stars (``K T`` network runs per track of length T, anchors refined against each
other too; stars of a track complete after the same image, so whole tracks still go to the network
chunk by chunk) gives for each edge (anchor a, member i) the offset o_ai = p_ai - x_i by which the network
moves i when a stays at its start. If the detections are off by e_n, then o_ai ~ e_a - e_i: a translation
synchronisation problem, one per track. ``solve_tracks`` finds the corrections c_n (working pixels) that
satisfy c_i - c_a = o_ai, with a Huber loss on each edge (a wrong alignment is down-weighted, not averaged
in) and a weak Huber prior ``PRIOR_WEIGHT * |c_n|^2`` on every keypoint, which fixes the track's frame
softly at the robust mean of its detections instead of at one view. The local maps between views are taken
as the identity (views at similar scale at the working resolution, what the network assumes too).

Then, as for one reference, the swapped check (``--symmetric``, ``--min-similarity``), on the solved geometry
seen from the track's reference where it started (``swap_in_reference_frame``): each member at
x_i + c_i - c_r, against the reference patch the star pass cut, through ``passes.run_swapped``. That is one
more network run per member (K + 1 in all). Its two results go back into the track: the swapped run's move
of the reference, b_i, is one more observation on the edge (r, i), c_i - c_r = (c_i - c_r)_solved - b_i,
and the track is solved again with it (``--symmetric``; one reference's symmetric step, p - b / 2, is the
same average for a track of two); the similarity gate, which kept occlusion edges and flat patches from
moving on real photos, keeps a dissimilar member where it was detected.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from tqdm import tqdm

from .gates import gate_members
from .passes import (
    PassResult,
    PatchGrids,
    SwappedRun,
    _node_xy,
    _nodes_by_image,
    _per_node,
    inside_image,
    refine_pass,
    run_swapped,
    ungated,
)
from .run_context import RunContext
from .tracks import Tracks

HUBER_DELTA = 0.5  # working px: edges (and priors) with larger residuals count linearly, not squared
PRIOR_WEIGHT = 0.1  # of one edge's weight, on each keypoint's correction: fixes the frame, barely pulls
IRLS_ITERATIONS = 5


def anchor_rank(tracks: Tracks) -> np.ndarray:
    """[N] each node's rank as an anchor of its track: 0 for the reference, then by degree (most matches in
    the track first), ties in (image, keypoint) order, as the ``degree`` reference breaks them."""
    position = np.arange(len(tracks))
    order = np.lexsort((position, -tracks.degree, ~tracks.is_reference, tracks.track))
    rank = np.empty(len(tracks), np.int64)
    rank[order] = position - tracks.offsets[:-1][tracks.track[order]]
    return rank


@dataclass(frozen=True)
class Stars:
    """One track per (track, anchor): the anchor as reference, all other nodes of the track as members."""

    tracks: Tracks  # the star tracks, nodes indexing their own keypoint rows (``star_run``)
    node_of: np.ndarray  # [S] the original node of each star node
    anchor_of: np.ndarray  # [S] the original node of each star node's star reference


def build_stars(tracks: Tracks, fusion: int) -> Stars:
    """The stars of every track: min(``fusion``, length) of them, in track then anchor order."""
    rank = anchor_rank(tracks)
    lengths = tracks.lengths
    num_anchors = np.minimum(lengths, fusion)
    star_track = np.repeat(np.arange(tracks.num_tracks), num_anchors)
    star_rank = np.arange(len(star_track)) - np.repeat(np.cumsum(num_anchors) - num_anchors, num_anchors)
    star_len = lengths[star_track]
    offsets = np.zeros(len(star_track) + 1, np.int64)
    np.cumsum(star_len, out=offsets[1:])
    node_of = np.repeat(tracks.offsets[:-1][star_track] - offsets[:-1], star_len) + np.arange(offsets[-1])
    member_rank = np.repeat(star_rank, star_len)
    is_reference = rank[node_of] == member_rank
    anchor_node = np.flatnonzero(rank < fusion)  # sorted by node, so by track, then place them by rank
    anchor_table = np.full((tracks.num_tracks, fusion), -1, np.int64)
    anchor_table[tracks.track[anchor_node], rank[anchor_node]] = anchor_node
    star = tracks.regrouped(node_of, star_len, is_reference)
    return Stars(star, node_of, anchor_table[star_track, star_rank][star.track])


def star_run(run: RunContext, stars: Stars) -> RunContext:
    """The run over the stars: each star node gets its own keypoint row, a copy of its original's (all
    columns, so detection scales and the scale check work on it as on the database's keypoints)."""
    star = stars.tracks
    keypoints = {}
    for image, nodes in _nodes_by_image(star):
        star.keypoint[nodes] = np.arange(len(nodes))
        original = stars.node_of[nodes]
        keypoints[image] = run.contents.keypoints[image][run.tracks.keypoint[original]]
    return replace(
        run,
        tracks=star,
        contents=replace(run.contents, keypoints=keypoints),
        scales=run.scales[stars.node_of],
        options=ungated(run.options),
    )


@dataclass
class TrackSolution:
    """What ``solve_tracks`` found: each node's correction and each edge's final residual and weight."""

    correction: np.ndarray  # [N, 2]
    residual: np.ndarray  # [E] |c_i - c_a - o_ai|
    weight: np.ndarray  # [E] Huber weight of the last iteration (1: inlier)


def _huber_weight(residual: np.ndarray, delta: float) -> np.ndarray:
    return np.minimum(1.0, delta / np.maximum(residual, 1e-12))


def solve_tracks(
    track: np.ndarray,
    anchor: np.ndarray,
    member: np.ndarray,
    offset: np.ndarray,
    delta: float = HUBER_DELTA,
    prior: float = PRIOR_WEIGHT,
    iterations: int = IRLS_ITERATIONS,
) -> TrackSolution:
    """Corrections c [N, 2] with c[member] - c[anchor] ~ offset [E, 2] for edges inside each track.

    ``track`` [N] is each node's track (non-decreasing); nodes without edges keep c = 0. Minimises, by
    iteratively reweighted least squares, sum_e huber(|c_i - c_a - o_e|) + prior * sum_n huber(|c_n|); the
    x and y coordinates decouple, so each track is one T x T system per axis, solved batched per length.
    """
    num = len(track)
    correction = np.zeros((num, 2))
    edge_weight = np.ones(len(anchor))
    node_weight = np.full(num, prior)
    groups = _length_groups(track, anchor, member)
    for _ in range(iterations):
        for nodes, g, a, i, edges in groups:
            count, length = nodes.shape
            w = edge_weight[edges]
            cell = (g * length)[:, None] * length + np.c_[
                i * length + i, a * length + a, i * length + a, a * length + i
            ]
            values = np.c_[w, w, -w, -w]
            system = np.bincount(cell.ravel(), values.ravel(), count * length * length)
            system = system.reshape(count, length, length)
            diagonal = np.arange(length)
            system[:, diagonal, diagonal] += node_weight[nodes]
            rhs = np.empty((count, length, 2))
            for axis in range(2):
                wo = w * offset[edges, axis]
                rhs[..., axis] = np.bincount(
                    np.r_[g * length + i, g * length + a], np.r_[wo, -wo], count * length
                ).reshape(count, length)
            correction[nodes] = np.linalg.solve(system, rhs)
        residual = np.linalg.norm(correction[member] - correction[anchor] - offset, axis=1)
        edge_weight = _huber_weight(residual, delta)
        node_weight = prior * _huber_weight(np.linalg.norm(correction, axis=1), delta)
    return TrackSolution(correction, residual, edge_weight)


def _length_groups(track: np.ndarray, anchor: np.ndarray, member: np.ndarray) -> list[tuple[np.ndarray, ...]]:
    """Tracks of one length at a time: their nodes [G, L], and each of their edges' track row, anchor and
    member index inside the track, and index into the edge arrays."""
    offsets = (
        np.r_[0, np.cumsum(np.bincount(track))].astype(np.int64) if len(track) else np.zeros(1, np.int64)
    )
    lengths = np.diff(offsets)
    local = np.arange(len(track)) - offsets[track]
    edge_track = track[member]
    groups = []
    for length in np.unique(lengths[lengths > 0]).tolist():
        tracks_here = np.flatnonzero(lengths == length)
        row = np.full(len(lengths), -1, np.int64)
        row[tracks_here] = np.arange(len(tracks_here))
        edges = np.flatnonzero(row[edge_track] >= 0)
        nodes = offsets[tracks_here][:, None] + np.arange(length)
        groups.append((nodes, row[edge_track[edges]], local[anchor[edges]], local[member[edges]], edges))
    return groups


def fused_pass(
    run: RunContext,
    patch_grids: Callable[[RunContext], PatchGrids],
    fusion: int,
    progress: tqdm | None = None,
) -> PassResult:
    """Every node of ``run``'s tracks placed by the fused solve (references included), judged by the
    confidence and shift gates and, with ``options.swapped_run``, by the swapped check, whose back offsets
    (``--symmetric``) are solved with the track; ``patch_grids`` gives the stars' patch grids
    (``engine._patch_grids``: members far from their anchor's detection scale or orientation are cut at the
    anchor's)."""
    tracks, options, report = run.tracks, run.options, run.report
    stars = build_stars(tracks, fusion)
    stars_run = star_run(run, stars)
    grids = patch_grids(stars_run)
    grids.count(report)
    star_result = refine_pass(stars_run, grids, progress)
    edges = np.flatnonzero(star_result.accepted & ~stars.tracks.is_reference)
    anchor, member = stars.anchor_of[edges], stars.node_of[edges]
    scales = run.scales
    start = _node_xy(tracks, run.contents, np.arange(len(tracks))) * scales
    offset = star_result.new_xy[edges] * scales[member] - start[member]
    with report.timed("fusion_solve"):
        solution = solve_tracks(tracks.track, anchor, member, offset)
    confidence = np.full(len(tracks), np.nan, np.float32)
    counts = np.bincount(member, minlength=len(tracks))
    has_edge = counts > 0
    confidence[has_edge] = (
        np.bincount(member, star_result.confidence[edges], minlength=len(tracks))[has_edge] / counts[has_edge]
    )
    gate_confidence = np.nan_to_num(confidence, nan=1.0)
    size = _per_node(tracks, run.images, lambda im: (im.width, im.height))
    similarity = None
    if options.swapped_run:
        solved = start + solution.correction
        primary = stars.anchor_of == tracks.reference_of_node()[stars.node_of]  # the reference's stars
        primary_resampled = np.zeros(len(tracks), bool)
        primary_resampled[stars.node_of[primary]] = grids.resampled[primary]
        checked = has_edge & ~tracks.is_reference & ~primary_resampled  # gates never undone
        checked &= gate_members(solved, start, gate_confidence, options) & inside_image(solved / scales, size)
        first_star = np.cumsum(np.minimum(tracks.lengths, fusion)) - np.minimum(tracks.lengths, fusion)
        reference_patches = star_result.reference_patches[first_star]
        swapped = swap_in_reference_frame(run, solution.correction, checked, reference_patches, progress)
        similarity = np.ones(len(tracks))
        similarity[swapped.members] = swapped.similarity
        report.swapped_checked = len(swapped.members)
        report.keypoints_dissimilar = int((swapped.similarity < options.min_similarity).sum())
        if options.symmetric:
            anchor, member, offset = with_back_edges(tracks, anchor, member, offset, solution, swapped)
            report.symmetric_shift_px_median = (
                float(np.median(np.hypot(*swapped.back.T))) / 2 if len(swapped.members) else None
            )
            with report.timed("fusion_solve"):
                solution = solve_tracks(tracks.track, anchor, member, offset)
    placed = start + solution.correction
    accept = has_edge & gate_members(placed, start, gate_confidence, options, similarity)
    result = PassResult.empty(len(tracks))
    result.new_xy[:] = placed / scales
    result.accepted[:] = accept & inside_image(result.new_xy, size)
    result.gated[:] = has_edge & ~accept & ~tracks.is_reference
    result.confidence[:] = confidence
    report.fused_edges = len(anchor)
    report.fused_edges_downweighted = int((solution.weight < 1).sum())
    report.fused_residual_px_median = float(np.median(solution.residual)) if len(anchor) else None
    return result


def swap_in_reference_frame(
    run: RunContext,
    correction: np.ndarray,
    checked: np.ndarray,
    reference_patches: np.ndarray,
    progress: tqdm | None = None,
) -> SwappedRun:
    """The swapped run of the ``checked`` [N] bool members of a solved track.

    ``passes.run_swapped`` needs a reference that stays where it is, whose patch (``reference_patches``
    [T], cut at the reference's start by the star pass) the member's is compared with. So each member is
    checked at x_i + c_i - c_r (``correction`` [N, 2], working px): the solved geometry of the track seen
    from its reference's start.
    """
    tracks, scales = run.tracks, run.scales
    shift = correction[tracks.reference_of_node()]  # the frame's move, the reference's own correction
    forward = PassResult.empty(len(tracks))
    forward.new_xy[:] = _node_xy(tracks, run.contents, np.arange(len(tracks))) + (correction - shift) / scales
    forward.accepted[:] = checked
    forward.reference_patches = reference_patches
    return run_swapped(run, forward, progress)


def with_back_edges(
    tracks: Tracks,
    anchor: np.ndarray,
    member: np.ndarray,
    offset: np.ndarray,
    solution: TrackSolution,
    swapped: SwappedRun,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The edges (``anchor``, ``member``, ``offset``) with one more per swapped member i: with i where the
    solve put it relative to its reference r, the swapped run moved r by b_i, so c_i - c_r = d_i - b_i,
    where d_i = c_i - c_r solved. Measured on the rendered scenes (pipelines/bench_fusion.py, SIFT as
    detected): all-pairs p90 1-2 % lower than the symmetric half-step on the solved members alone."""
    nodes = swapped.members
    references = tracks.reference_of_node()[nodes]
    back_offset = solution.correction[nodes] - solution.correction[references] - swapped.back
    return np.r_[anchor, references], np.r_[member, nodes], np.r_[offset, back_offset]
