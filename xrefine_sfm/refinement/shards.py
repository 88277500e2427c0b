"""Tracks cut into shards that workers refine on their own, and their results put back together.

A shard is a set of whole tracks. Its refinement must not depend on anything outside it (which worker runs
it, what else runs, how many workers there are), so that a run gives the same bytes on 1 or 100 workers:
``plan_shards`` depends only on the tracks and ``shard_size``, and ``shard_work`` gives each shard its own
nodes, keypoints and images, numbered from 0, so the network sees the same batches wherever it runs.

Image locality: a worker decodes every image its shard's tracks touch, so an image shared by many shards is
decoded many times. Images are ordered by reverse Cuthill-McKee on the graph of images that share a track
(a reference and a member), which puts images that see the same points next to each other; tracks are then
taken in the order of the mean place of their images and cut into shards of about ``shard_size`` track
keypoints. The shards' tracks then cover a narrow band of images each: on tracks of 2-6 images along a
sequence, 1.6 decodes per image with shards of 8 images' keypoints, against 3.8 in track id order
(``tests/test_refine_dask.py``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import reverse_cuthill_mckee

from ..colmap.database import DatabaseContents, ImageInfo
from .passes import _nodes_by_image
from .report import RefinementReport
from .run_context import RunContext
from .tracks import Tracks

_NODE_CHUNK = 1 << 22  # nodes planned at a time: bounds the planner's temporary arrays (about 170 MB)


@dataclass(frozen=True)
class ShardPlan:
    """Whole tracks of each shard, ascending; shards in the order their images come."""

    tracks: list[np.ndarray]  # [S] track ids of each shard
    decodes: int  # images decoded over all shards (an image counted once per shard that touches it)
    images: int  # images with track keypoints

    @property
    def decodes_per_image(self) -> float:
        return self.decodes / self.images if self.images else 0.0

    def __len__(self) -> int:
        return len(self.tracks)


def planned(tracks: Tracks, shard_size: int) -> tuple[ShardPlan, dict]:
    """``plan_shards`` and what the report's ``cluster`` section says of it: shards, their size, decodes
    per image, seconds it took."""
    started = time.perf_counter()
    plan = plan_shards(tracks, shard_size)
    return plan, {
        "shards": len(plan),
        "shard_size": shard_size,
        "decodes_per_image": round(plan.decodes_per_image, 3),
        "planning_seconds": round(time.perf_counter() - started, 3),
    }


def plan_shards(tracks: Tracks, shard_size: int) -> ShardPlan:
    """Shards of ``shard_size`` track keypoints up to the last track's end (whole tracks), with image
    locality (see the module's docstring). Its arrays are 4 bytes per node (the nodes' dense image index)
    and a few per track; the rest goes in chunks of nodes (10^5 images: 1.5 x 10^8 nodes)."""
    if tracks.num_tracks == 0:
        return ShardPlan([], 0, 0)
    present = np.bincount(tracks.image_id) > 0
    dense = np.cumsum(present, dtype=np.int32) - 1  # image id -> its place among the images with nodes
    node_image = dense[tracks.image_id]
    num_images = int(present.sum())
    del present, dense
    rank = np.empty(num_images, np.int64)
    rank[_image_order(tracks, node_image, num_images)] = np.arange(num_images)
    order = np.argsort(_mean_rank(tracks, rank, node_image), kind="stable")  # ties: track id
    ends = np.cumsum(tracks.lengths[order])
    marks = np.arange(1, ends[-1] // shard_size + 2) * shard_size  # a shard ends with the track over each
    cuts = np.unique(np.minimum(np.searchsorted(ends, marks) + 1, len(order)))
    del ends
    shards = [np.sort(order[a:b]) for a, b in zip([0, *cuts[:-1]], cuts)]
    decodes = sum(len(np.unique(node_image[_shard_nodes(tracks, s)])) for s in shards)
    return ShardPlan(shards, decodes, num_images)


def _node_chunks(tracks: Tracks) -> Iterator[tuple[int, int, int, int]]:
    """(first track, track end, first node, node end) of runs of whole tracks of about ``_NODE_CHUNK``
    nodes."""
    bounds = np.searchsorted(tracks.offsets, np.arange(0, len(tracks), _NODE_CHUNK)[1:])
    starts = [0, *bounds.tolist()]
    ends = [*bounds.tolist(), tracks.num_tracks]
    for a, b in zip(starts, ends):
        if b > a:
            yield a, b, int(tracks.offsets[a]), int(tracks.offsets[b])


def _mean_rank(tracks: Tracks, rank: np.ndarray, node_image: np.ndarray) -> np.ndarray:
    """[T] the mean rank of each track's images: sums of integers, exact in float64 whatever the chunks."""
    sums = np.empty(tracks.num_tracks)
    for a, b, first, end in _node_chunks(tracks):
        weights = rank[node_image[first:end]].astype(np.float64)
        sums[a:b] = np.add.reduceat(weights, tracks.offsets[a:b] - first)
    return sums / tracks.lengths


def _image_order(tracks: Tracks, node_image: np.ndarray, num_images: int) -> np.ndarray:
    """Images (dense indices) in reverse Cuthill-McKee order of the graph linking each track's reference
    image to its members' images; deterministic for given tracks."""
    reference_image = node_image[np.flatnonzero(tracks.is_reference)]  # [T]
    if len(reference_image) != tracks.num_tracks:
        raise ValueError("references are not selected (call select_references first)")
    keys = []
    for a, b, first, end in _node_chunks(tracks):
        ref = np.repeat(reference_image[a:b], np.diff(tracks.offsets[a : b + 1])).astype(np.int64)
        node = node_image[first:end]
        low, high = np.minimum(ref, node), np.maximum(ref, node)
        keys.append(np.unique((low * num_images + high)[low != high]))
    pairs = np.unique(np.concatenate(keys))
    low, high = pairs // num_images, pairs % num_images
    graph = coo_matrix(
        (np.ones(2 * len(pairs), np.int8), (np.r_[low, high], np.r_[high, low])), shape=(num_images,) * 2
    ).tocsr()
    return np.asarray(reverse_cuthill_mckee(graph, symmetric_mode=True), np.int64)


def _shard_nodes(tracks: Tracks, shard: np.ndarray) -> np.ndarray:
    """The nodes of the tracks ``shard`` (ascending), in track order."""
    lengths = tracks.lengths_of(shard)
    first = np.repeat(tracks.offsets[shard] - (np.cumsum(lengths) - lengths), lengths)
    return first + np.arange(int(lengths.sum()))


@dataclass(frozen=True)
class ShardWork:
    """What one worker needs to refine one shard, numbered on its own: its tracks (0..), each image's
    keypoints that those tracks hold (``keypoint`` indexes these rows), the images and the working scales.
    ``nodes`` stays with the client: the run's node of each shard node."""

    index: int
    nodes: np.ndarray
    tracks: Tracks
    contents: DatabaseContents
    images: dict[int, ImageInfo]
    scales: np.ndarray  # [n, 2]


def shard_work(run: RunContext, plan: ShardPlan, index: int) -> ShardWork:
    """Shard ``index`` of ``plan`` cut out of ``run``: only the keypoints its tracks hold are read (the
    rows of each image in ascending order, so nodes stay in (image, keypoint) order inside a track)."""
    tracks = run.tracks
    shard = plan.tracks[index]
    nodes = _shard_nodes(tracks, shard)
    local = tracks.regrouped(nodes, tracks.lengths_of(shard), tracks.is_reference[nodes])
    keypoints = {}
    for image_id, rows in _nodes_by_image(local):
        original = tracks.keypoint[nodes[rows]]
        kept, local.keypoint[rows] = np.unique(original, return_inverse=True)
        keypoints[image_id] = run.contents.keypoints[image_id][kept]
    images = {i: run.images[i] for i in keypoints}
    contents = DatabaseContents([images[i] for i in keypoints], keypoints)
    return ShardWork(index, nodes, local, contents, images, run.scales[nodes])


@dataclass
class ShardStats:
    """What a shard's passes counted into their report, and where it ran."""

    counts: dict[str, int]  # RefinementReport's counters (``SUMMED``)
    medians: dict[str, tuple[float, int]]  # RefinementReport's medians (``MEDIANS``) and what they were of
    seconds: dict[str, float]
    device: str
    precision: str
    worker: str = ""  # the address of the worker that refined it


@dataclass
class ShardResult:
    """One shard's refinement, in shard node numbers."""

    index: int
    moved: np.ndarray  # [K] shard nodes that move
    new_xy: np.ndarray  # [K, 2] float32 full resolution: what the database stores (``refine_shard`` rounds)
    confidence: np.ndarray  # [n] of the last pass, NaN for references
    kept: np.ndarray  # [n] bool: kept in place by the gates in every pass
    stats: ShardStats


# Report fields the passes fill: counts add up over shards; a median over shards is the count-weighted median
# of the shards' medians (the exact one would need every value back on the client).
SUMMED = (
    "keypoints_rescaled",
    "keypoints_rotated",
    "swapped_checked",
    "keypoints_dissimilar",
    "fused_edges",
    "fused_edges_downweighted",
)
MEDIANS = {"symmetric_shift_px_median": "swapped_checked", "fused_residual_px_median": "fused_edges"}


def shard_stats(report: RefinementReport) -> ShardStats:
    """The counters a shard's ``report`` gathered."""
    return ShardStats(
        {name: getattr(report, name) for name in SUMMED},
        {
            name: (getattr(report, name), getattr(report, weight))
            for name, weight in MEDIANS.items()
            if getattr(report, name) is not None
        },
        {k: v for k, v in report.seconds.items() if v},
        report.device,
        report.precision,
    )


class MergedShards:
    """The shards' results in the run's node numbers, placed as they arrive: 14 bytes per track keypoint
    however many shards there are (a shard's arrays are let go once placed), and the same whatever order
    they arrive in, since each node belongs to one shard. New positions are held in float32, the
    database's keypoint type: the write rounds to it anyway (``engine._keypoints_change``), so the bytes
    written are those of float64 positions, at 8 bytes per keypoint less (1.2 GB at 10^5 images)."""

    def __init__(self, tracks: Tracks):
        self.tracks = tracks
        self.moves = np.zeros(len(tracks), bool)
        self.new_xy = np.zeros((len(tracks), 2), np.float32)
        self.confidence = np.full(len(tracks), np.nan, np.float32)
        self.kept = np.ones(len(tracks), bool)
        self.stats: dict[int, ShardStats] = {}

    def add(self, nodes: np.ndarray, result: ShardResult) -> None:
        """Place shard ``result`` whose shard nodes are the run's ``nodes``."""
        moved = nodes[result.moved]
        self.moves[moved] = True
        self.new_xy[moved] = result.new_xy
        self.confidence[nodes] = result.confidence
        self.kept[nodes] = result.kept
        self.stats[result.index] = result.stats

    def finish(self, report: RefinementReport) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(moved [K] ascending, new_xy [K, 2], confidence [members] in node order, kept [N]) as one
        process's passes give them; the shards' counters added up into ``report``."""
        stats = [self.stats[i] for i in sorted(self.stats)]
        for name in SUMMED:
            setattr(report, name, sum(s.counts[name] for s in stats))
        for name in MEDIANS:
            values = np.array([s.medians[name] for s in stats if name in s.medians], np.float64).reshape(
                -1, 2
            )
            setattr(report, name, _weighted_median(values[:, 0], values[:, 1]) if len(values) else None)
        moved = np.flatnonzero(self.moves)
        return moved, self.new_xy[moved], self.confidence[~self.tracks.is_reference], self.kept


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values, kind="stable")
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])
