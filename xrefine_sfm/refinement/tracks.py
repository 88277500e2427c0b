"""Feature tracks: which keypoints of different images show the same scene point, and which one is the reference.

A track is a set of (image, keypoint) nodes with at most one keypoint per image. ``Tracks`` holds them as
plain arrays, nodes grouped by track, so any source can fill it: the correspondence graph of a COLMAP
database (``Tracks.from_edges``), hloc matches, or the observations of a reconstruction's 3D points.

Building from an edge list follows PixSfM's ``ComputeTrackLabels``: a maximum spanning forest (Kruskal) over
the edges, strongest first, that merges two components only when their image sets are disjoint. A
conflicting chain (two keypoints of one image) is thus cut at its weakest link instead of producing a
track that the refinement could not use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

REFERENCE_STRATEGIES = {
    "degree": "the keypoint with the most correspondences inside its track (ties: lowest image id)",
    "scale": "the keypoint whose detection scale is the median of its track, so that no member is refined "
    "against a reference at a very different scale (needs 4/6-column keypoints; else as degree)",
    "lowest-error": "the observation with the lowest reprojection error in the model (only with --tracks-from)",
    "frontal": "the observation that sees the surface most head-on: smallest angle between the viewing ray and "
    "the surface normal estimated from the model's neighbouring 3D points (only with --tracks-from)",
    "highest-resolution": "the observation with the most working-resolution pixels per metre at the point: "
    "focal length over depth (only with --tracks-from)",
}
# Strategies that rank the observations of a reconstruction's points by a per-node cost (lower is better).
MODEL_STRATEGIES = ("lowest-error", "frontal", "highest-resolution")

_EDGE_CHUNK = 1 << 16  # edges converted to Python ints at a time: bounds the memory of the merge loop


@dataclass
class Tracks:
    """Nodes grouped by track: track ``t`` owns nodes ``offsets[t]:offsets[t + 1]``, sorted by (image, keypoint).

    Tracks are ordered by their first node, so the layout depends only on the set of tracks.
    """

    image_id: np.ndarray  # [N] int64 image of each node
    keypoint: np.ndarray  # [N] int64 keypoint index in its image
    track: np.ndarray  # [N] int64 track of each node (non-decreasing)
    offsets: np.ndarray  # [T + 1] int64 start of each track in the node arrays
    degree: np.ndarray  # [N] int64 correspondences of the node inside its track
    is_reference: np.ndarray  # [N] bool, exactly one per track once references are selected

    @property
    def num_tracks(self) -> int:
        return len(self.offsets) - 1

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def __len__(self) -> int:
        return len(self.image_id)

    def length_histogram(self) -> dict[int, int]:
        """Track length -> number of tracks."""
        values, counts = np.unique(self.lengths, return_counts=True)
        return {int(v): int(c) for v, c in zip(values, counts)}

    @classmethod
    def from_edges(
        cls,
        image0: np.ndarray,
        keypoint0: np.ndarray,
        image1: np.ndarray,
        keypoint1: np.ndarray,
        weight: np.ndarray,
        min_length: int = 2,
    ) -> Tracks:
        """Tracks from correspondences ``(image0[k], keypoint0[k]) <-> (image1[k], keypoint1[k])``.

        Edges are taken by descending ``weight`` (for a database: the pair's number of matches), ties by
        image pair (lower ids first, as COLMAP's pair id), then in the given order; tracks shorter than
        ``min_length`` are dropped.
        """
        image0, image1 = np.asarray(image0, np.int64), np.asarray(image1, np.int64)
        keypoint0, keypoint1 = np.asarray(keypoint0, np.int64), np.asarray(keypoint1, np.int64)
        weight = np.asarray(weight, np.float64)
        valid = image0 != image1  # a keypoint cannot correspond to one of its own image
        if not valid.all():
            image0, image1, keypoint0, keypoint1, weight = (
                a[valid] for a in (image0, image1, keypoint0, keypoint1, weight)
            )
        # Each keypoint's slot among all keypoints up to each image's highest matched index.
        image_ids = _sorted_unique(np.concatenate([image0, image1]))
        index0, index1 = np.searchsorted(image_ids, image0), np.searchsorted(image_ids, image1)
        max_keypoint = np.full(len(image_ids), -1, np.int64)
        np.maximum.at(max_keypoint, index0, keypoint0)
        np.maximum.at(max_keypoint, index1, keypoint1)
        image_offset = np.zeros(len(image_ids) + 1, np.int64)
        np.cumsum(max_keypoint + 1, out=image_offset[1:])
        pair = np.minimum(index0, index1) * len(image_ids) + np.maximum(index0, index1)
        order = np.lexsort((pair, -weight))
        slot0 = image_offset[index0[order]] + keypoint0[order]
        slot1 = image_offset[index1[order]] + keypoint1[order]
        return cls.from_ordered_slots(slot0, slot1, image_ids, image_offset, min_length)

    @classmethod
    def from_ordered_slots(
        cls,
        slot0: np.ndarray,
        slot1: np.ndarray,
        image_ids: np.ndarray,
        image_offset: np.ndarray,
        min_length: int = 2,
    ) -> Tracks:
        """Tracks from edges already in merge order (strongest first) between keypoint slots: keypoint
        ``k`` of ``image_ids[d]`` (ascending) is slot ``image_offset[d] + k``, ``image_offset`` [D + 1].

        Slots may be int32 (``database_tracks`` streams them so). Nodes are numbered through a running
        count over all slots (4 bytes per keypoint while it lasts), never a hash or sort of (image,
        keypoint) keys: the slow part of building tracks (``searchsorted`` instead took 0.4 s more per
        2 x 10^6 edges).
        """
        used = np.zeros(int(image_offset[-1]), bool)
        used[slot0] = True
        used[slot1] = True
        slots = np.flatnonzero(used)  # the matched keypoints, in (image, keypoint) order: the nodes
        number = np.cumsum(used, dtype=np.int32 if len(slots) < np.iinfo(np.int32).max else np.int64)
        del used
        node0, node1 = number[slot0] - 1, number[slot1] - 1
        del number, slot0, slot1  # freed here when the caller passed them without keeping them
        node_image_index = np.searchsorted(image_offset, slots, side="right") - 1
        label = _spanning_forest(node0, node1, node_image_index)
        narrow = label.astype(node0.dtype)  # labels < 2 x nodes: compared per edge at half the memory
        inside = narrow[node0] == narrow[node1]
        del narrow
        degree = np.bincount(node0[inside], minlength=len(slots))
        degree += np.bincount(node1[inside], minlength=len(slots))
        del node0, node1, inside
        keypoint = slots - image_offset[node_image_index]
        del slots
        image = np.asarray(image_ids, np.int64)[node_image_index]
        del node_image_index
        return cls._assemble(image, keypoint, label, degree, min_length)

    @classmethod
    def from_labels(
        cls,
        image_id: np.ndarray,
        keypoint: np.ndarray,
        label: np.ndarray,
        degree: np.ndarray,
        min_length: int = 2,
    ) -> Tracks:
        """Tracks from a track label per node (non-negative integers, e.g. a 3D point id); nodes must be unique
        (image, keypoint) pairs, at most one per image and label."""
        image_id, keypoint = np.asarray(image_id, np.int64), np.asarray(keypoint, np.int64)
        order = np.lexsort((keypoint, image_id))
        return cls._assemble(
            image_id[order],
            keypoint[order],
            np.asarray(label, np.int64)[order],
            np.asarray(degree, np.int64)[order],
            min_length,
        )

    @classmethod
    def _assemble(
        cls,
        image_id: np.ndarray,
        keypoint: np.ndarray,
        label: np.ndarray,
        degree: np.ndarray,
        min_length: int,
    ) -> Tracks:
        """Nodes sorted by (image, keypoint) with a label each -> tracks ordered by their first node."""
        num_labels = int(label.max()) + 1 if len(label) else 0
        sizes = np.bincount(label, minlength=num_labels)
        first = np.full(num_labels, len(label), np.int64)
        np.minimum.at(first, label, np.arange(len(label)))
        kept = np.flatnonzero(sizes >= max(min_length, 1))
        track_of_label = np.full(num_labels, -1, np.int64)
        track_of_label[kept[np.argsort(first[kept], kind="stable")]] = np.arange(len(kept))
        nodes = np.flatnonzero(track_of_label[label] >= 0)
        nodes = nodes[np.argsort(track_of_label[label[nodes]], kind="stable")]
        track = track_of_label[label[nodes]]
        offsets = np.zeros(len(kept) + 1, np.int64)
        np.cumsum(np.bincount(track, minlength=len(kept)), out=offsets[1:])
        return cls(
            image_id=image_id[nodes],
            keypoint=keypoint[nodes],
            track=track,
            offsets=offsets,
            degree=degree[nodes],
            is_reference=np.zeros(len(nodes), bool),
        )

    def select_references(
        self, strategy: str = "degree", scale: np.ndarray | None = None, cost: np.ndarray | None = None
    ) -> None:
        """Mark one reference per track (see ``REFERENCE_STRATEGIES``); ``scale`` [N] is each node's
        detection scale in working-resolution pixels (NaN where unknown), used by ``scale``; ``cost`` [N] each
        node's cost under a model strategy (``MODEL_STRATEGIES``: lowest wins), needed by those."""
        if strategy not in REFERENCE_STRATEGIES:
            raise ValueError(
                f"unknown reference strategy {strategy!r}; choose from {', '.join(REFERENCE_STRATEGIES)}"
            )
        if strategy in MODEL_STRATEGIES and cost is None:
            raise ValueError(f"the {strategy} reference needs a reconstruction's cost of every node")
        position = np.arange(len(self))  # (image, keypoint) order inside a track: the final tie-break
        starts = self.offsets[:-1]
        if strategy == "scale" and scale is not None and not np.isnan(scale).any():
            order = np.lexsort((position, -self.degree, np.asarray(scale, np.float64), self.track))
            chosen = order[starts + (self.lengths - 1) // 2]  # lower median
        elif strategy in MODEL_STRATEGIES:
            order = np.lexsort((position, -self.degree, np.asarray(cost, np.float64), self.track))
            chosen = order[starts]
        else:
            order = np.lexsort((position, -self.degree, self.track))
            chosen = order[starts]
        self.is_reference[:] = False
        self.is_reference[chosen] = True

    def reference_of_node(self) -> np.ndarray:
        """[N] index of the reference node of each node's track."""
        refs = np.flatnonzero(self.is_reference)
        if len(refs) != self.num_tracks:
            raise ValueError("references are not selected (call select_references first)")
        return refs[self.track]


def _spanning_forest(node0: np.ndarray, node1: np.ndarray, node_image: np.ndarray) -> np.ndarray:
    """Track label per node after merging along the edges in order, only between disjoint image sets.

    ``node_image`` holds dense image indices. A connected component that holds each image at most once
    ends up as one track whatever the edge order, so only components with a repeated image (usually few)
    go through the ordered merge loop.
    """
    num_nodes = len(node_image)
    graph = coo_matrix((np.ones(len(node0), np.int8), (node0, node1)), shape=(num_nodes, num_nodes))
    num_components, label = connected_components(graph, directed=False)
    label = label.astype(np.int64)
    num_images = int(node_image.max()) + 1 if num_nodes else 1
    distinct = _sorted_unique(label * num_images + node_image)
    images_per_component = np.bincount(distinct // num_images, minlength=num_components)
    conflicting = images_per_component < np.bincount(label, minlength=num_components)
    sub_nodes = np.flatnonzero(conflicting[label])
    if len(sub_nodes):
        local = np.full(num_nodes, -1, np.int64)
        local[sub_nodes] = np.arange(len(sub_nodes))
        sub_edges = conflicting[label[node0]]
        roots = _ordered_merge(local[node0[sub_edges]], local[node1[sub_edges]], node_image[sub_nodes])
        label[sub_nodes] = num_components + roots
    return label


def _ordered_merge(node0: np.ndarray, node1: np.ndarray, node_image: np.ndarray) -> np.ndarray:
    """Kruskal with the image-set constraint, as a tight Python loop: path halving, union by image-set size,
    image sets kept only for non-singletons. Merges can chain through earlier ones, so it does not
    vectorise; it runs at about 1-2 microseconds per edge on a laptop-class CPU."""
    parent = list(range(len(node_image)))
    images: list[set | None] = [None] * len(node_image)
    node_img = node_image.tolist()
    for start in range(0, len(node0), _EDGE_CHUNK):
        for a, b in zip(
            node0[start : start + _EDGE_CHUNK].tolist(), node1[start : start + _EDGE_CHUNK].tolist()
        ):
            while parent[a] != a:
                parent[a] = a = parent[parent[a]]
            while parent[b] != b:
                parent[b] = b = parent[parent[b]]
            if a == b:
                continue
            set_a, set_b = images[a], images[b]
            if set_a is None and set_b is None:  # two single keypoints of different images
                parent[b] = a
                images[a] = {node_img[a], node_img[b]}
            elif set_b is None:
                if node_img[b] not in set_a:
                    parent[b] = a
                    set_a.add(node_img[b])
            elif set_a is None:
                if node_img[a] not in set_b:
                    parent[a] = b
                    set_b.add(node_img[a])
            else:
                if len(set_a) < len(set_b):
                    a, b, set_a, set_b = b, a, set_b, set_a
                if set_a.isdisjoint(set_b):
                    parent[b] = a
                    set_a |= set_b
                    images[b] = None
    del images
    root = np.asarray(parent, np.int64)
    del parent
    while True:  # full path compression, vectorised
        grand = root[root]
        if np.array_equal(grand, root):
            return root
        root = grand


def _sorted_unique(values: np.ndarray) -> np.ndarray:
    """np.unique via a plain sort (several times faster than numpy's hashing unique on millions of ints)."""
    values = np.sort(values)
    return values[np.concatenate([[True], values[1:] != values[:-1]])] if len(values) else values


def edges_from_pairs(pairs: list[tuple[int, int, np.ndarray]]) -> tuple[np.ndarray, ...]:
    """``[(image_i, image_j, matches [M, 2])]`` -> edge arrays ``(image0, kp0, image1, kp1, weight)``,
    weight = the pair's number of matches (COLMAP's measure of how well two images are connected)."""
    if not pairs:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty, empty, np.zeros(0, np.float64)
    counts = np.array([len(m) for _, _, m in pairs], np.int64)
    matches = np.concatenate([np.asarray(m, np.int64).reshape(-1, 2) for _, _, m in pairs])
    image0 = np.repeat(np.array([i for i, _, _ in pairs], np.int64), counts)
    image1 = np.repeat(np.array([j for _, j, _ in pairs], np.int64), counts)
    return image0, matches[:, 0], image1, matches[:, 1], np.repeat(counts.astype(np.float64), counts)
