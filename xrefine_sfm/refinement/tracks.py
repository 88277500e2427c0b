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

from array import array
from dataclasses import dataclass

import numpy as np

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
_HOOK_CHUNK = 1 << 22  # edges hooked at a time by ``_components``: bounds its temporary arrays


@dataclass
class Tracks:
    """Nodes grouped by track: track ``t`` owns nodes ``offsets[t]:offsets[t + 1]``, sorted by (image, keypoint).

    Tracks are ordered by their first node, so the layout depends only on the set of tracks.
    """

    image_id: np.ndarray  # [N] int32 (int64 beyond) image of each node
    keypoint: np.ndarray  # [N] int32 (int64 beyond) keypoint index in its image
    track: np.ndarray  # [N] int32 (int64 beyond) track of each node (non-decreasing)
    offsets: np.ndarray  # [T + 1] int64 start of each track in the node arrays
    degree: np.ndarray  # [N] int32 correspondences of the node inside its track
    is_reference: np.ndarray  # [N] bool, exactly one per track once references are selected

    @property
    def num_tracks(self) -> int:
        return len(self.offsets) - 1

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def lengths_of(self, tracks: np.ndarray) -> np.ndarray:
        """The lengths of the ``tracks`` only: ``lengths`` makes an array of all of them (310 MB at 10^5
        images), which once per shard made planning 10^5 images take 213 s."""
        return self.offsets[tracks + 1] - self.offsets[tracks]

    def __len__(self) -> int:
        return len(self.image_id)

    def regrouped(self, nodes: np.ndarray, lengths: np.ndarray, is_reference: np.ndarray) -> Tracks:
        """New tracks made of ``nodes`` of these (consecutive runs of ``lengths``, one per new track), for the
        passes' views of a part of a run (a shard, a star around one anchor). Keypoint indices are left 0:
        each caller numbers them in its own keypoint table."""
        offsets = np.zeros(len(lengths) + 1, np.int64)
        np.cumsum(lengths, out=offsets[1:])
        return Tracks(
            image_id=self.image_id[nodes],
            keypoint=np.zeros(len(nodes), np.int64),
            track=np.repeat(np.arange(len(lengths), dtype=np.int64), lengths),
            offsets=offsets,
            degree=self.degree[nodes],
            is_reference=is_reference,
        )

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
        return cls.from_ordered_slots([slot0, slot1], image_ids, image_offset, min_length)

    @classmethod
    def from_ordered_slots(
        cls,
        slots: list[np.ndarray],
        image_ids: np.ndarray,
        image_offset: np.ndarray,
        min_length: int = 2,
    ) -> Tracks:
        """Tracks from edges already in merge order (strongest first) between keypoint slots: keypoint
        ``k`` of ``image_ids[d]`` (ascending) is slot ``image_offset[d] + k``, ``image_offset`` [D + 1].

        ``slots`` is ``[slot0, slot1]`` (int32 where they fit, as ``database_tracks`` streams them); the list
        is emptied, so that the slots are freed once the nodes are numbered (an argument the caller holds,
        even through ``*args``, would live until the end). Nodes are numbered through a running count over
        all slots (4 bytes per keypoint while it lasts), never a hash or sort of (image, keypoint) keys;
        every array of the nodes and edges is int32 where the counts fit (10^5 images: 1.5 x 10^8 nodes).
        """
        slot0, slot1 = slots
        slots.clear()
        index = _index_dtype(int(image_offset[-1]))
        used = np.zeros(int(image_offset[-1]), bool)
        used[slot0] = True
        used[slot1] = True
        number = np.cumsum(used, dtype=index)  # number[slot] - 1: the node of a matched slot
        node0, node1 = number[slot0], number[slot1]
        del slot0, slot1
        node0 -= 1
        node1 -= 1
        before = np.zeros(len(image_offset), index)  # nodes before each image's first slot
        if len(number):
            before[1:] = np.where(image_offset[1:] > 0, number[np.maximum(image_offset[1:] - 1, 0)], 0)
        del number
        node_image_index = np.repeat(np.arange(len(image_offset) - 1, dtype=index), np.diff(before))
        slots_used = np.flatnonzero(used).astype(index)  # the matched slots, in (image, keypoint) order
        del used
        label = _spanning_forest(node0, node1, node_image_index)
        degree = _degrees(node0, node1, label)
        del node0, node1
        slots_used -= image_offset[:-1].astype(index)[node_image_index]  # now each node's keypoint
        image = np.asarray(image_ids)[node_image_index].astype(
            _index_dtype(int(np.max(image_ids, initial=0)))
        )
        del node_image_index
        columns = [image, slots_used, label, degree]
        del image, slots_used, label, degree
        return cls._assemble(columns, min_length)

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
        label, degree = np.asarray(label, np.int64), np.asarray(degree, np.int64)
        columns = [image_id[order], keypoint[order], label[order], degree[order]]
        return cls._assemble(columns, min_length)

    @classmethod
    def _assemble(cls, columns: list[np.ndarray], min_length: int) -> Tracks:
        """Nodes sorted by (image, keypoint), ``columns`` their [image id, keypoint, label, degree] -> tracks
        ordered by their first node. The list is emptied: each column is freed once it is gathered.

        The columns are int32 where their values fit (node, image, keypoint and track numbers; degrees):
        16 bytes per node instead of 32, which at 10^5 images is 2.4 GB less."""
        label = columns[2]
        num_labels = int(label.max()) + 1 if len(label) else 0
        index = _index_dtype(max(len(label), num_labels))
        sizes = np.bincount(label, minlength=num_labels)
        first = np.full(num_labels, len(label), index)
        np.minimum.at(first, label, np.arange(len(label), dtype=index))
        kept = np.flatnonzero(sizes >= max(min_length, 1))
        del sizes
        track_of_label = np.full(num_labels, -1, index)
        track_of_label[kept[np.argsort(first[kept], kind="stable")]] = np.arange(len(kept), dtype=index)
        del first
        track = track_of_label[label]
        del track_of_label, label
        columns[2] = None
        order = np.argsort(track, kind="stable")  # nodes of dropped labels (-1) first
        nodes = order[len(track) - int(np.count_nonzero(track >= 0)) :]
        track = track[nodes]
        offsets = np.zeros(len(kept) + 1, np.int64)
        np.cumsum(np.bincount(track, minlength=len(kept)), out=offsets[1:])
        gathered = []
        for k in (0, 1, 3):
            gathered.append(_narrow(columns[k], nodes))
            columns[k] = None  # (freed here)
        columns.clear()
        image_id, keypoint, degree = gathered
        return cls(
            image_id=image_id,
            keypoint=keypoint,
            track=track,
            offsets=offsets,
            degree=degree,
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
        # lexsort is stable: the final tie-break is the nodes' (image, keypoint) order inside a track.
        starts = self.offsets[:-1]
        if strategy == "scale" and scale is not None and not np.isnan(scale).any():
            order = np.lexsort((-self.degree, np.asarray(scale, np.float64), self.track))
            chosen = order[starts + (self.lengths - 1) // 2]  # lower median
        elif strategy in MODEL_STRATEGIES:
            order = np.lexsort((-self.degree, np.asarray(cost, np.float64), self.track))
            chosen = order[starts]
        else:
            order = np.lexsort((-self.degree, self.track))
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

    ``node_image`` holds dense image indices, non-decreasing (nodes are numbered in (image, keypoint)
    order). A connected component that holds each image at most once ends up as one track whatever the
    edge order, so only components with a repeated image (usually few) go through the ordered merge loop.
    """
    num_nodes = len(node_image)
    label = _components(node0, node1, num_nodes)
    num_components = int(label.max()) + 1 if num_nodes else 0
    # A component repeats an image when two nodes of one image share its label: sorted (image, label)
    # keys, one 8-byte array sorted in place, then the few equal neighbours.
    key = node_image.astype(np.int64)
    key *= max(num_components, 1)
    key += label
    key.sort()
    repeated = key[1:][key[1:] == key[:-1]] % max(num_components, 1)
    del key
    conflicting = np.zeros(num_components, bool)
    conflicting[repeated] = True
    in_conflict = conflicting[label]
    sub_nodes = np.flatnonzero(in_conflict)
    if len(sub_nodes):
        sub_edges = np.flatnonzero(in_conflict[node0])
        roots = _ordered_merge(
            np.searchsorted(sub_nodes, node0[sub_edges]),
            np.searchsorted(sub_nodes, node1[sub_edges]),
            node_image[sub_nodes],
            label[node0[sub_edges]],
        )
        del sub_edges
        label = label.astype(_index_dtype(num_components + len(sub_nodes)), copy=False)
        label[sub_nodes] = num_components + roots
    return label


def _degrees(node0: np.ndarray, node1: np.ndarray, label: np.ndarray) -> np.ndarray:
    """[N] int32 each node's number of edges inside its track, the edges taken in chunks (whole-array
    labels and bincounts of the edges were 20 bytes per edge at once)."""
    degree = np.zeros(len(label), np.int32)
    for start in range(0, len(node0), _HOOK_CHUNK):
        a, b = node0[start : start + _HOOK_CHUNK], node1[start : start + _HOOK_CHUNK]
        inside = label[a] == label[b]
        np.add.at(degree, a[inside], 1)
        np.add.at(degree, b[inside], 1)
    return degree


def _components(node0: np.ndarray, node1: np.ndarray, num_nodes: int) -> np.ndarray:
    """Connected component of each node along the undirected edges, numbered in order of their smallest
    node, with arrays of the nodes' dtype: each round hooks the larger root of every edge whose ends'
    roots differ onto the smaller one (``np.minimum.at``, edges in chunks), then jumps pointers to the
    roots; it ends when no edge joins two roots. Roots only ever decrease and stay inside their
    component, so that is the partition into components. scipy's ``connected_components`` made float64
    CSR copies of the graph and of its transpose: +720 MB against +490 MB at 10^4 images, 2.9 s against 2.4 s.
    """
    root = np.arange(num_nodes, dtype=node0.dtype)
    while True:
        hooked = False
        for start in range(0, len(node0), _HOOK_CHUNK):
            a = root[node0[start : start + _HOOK_CHUNK]]
            b = root[node1[start : start + _HOOK_CHUNK]]
            differ = a != b
            if differ.any():
                hooked = True
                a, b = a[differ], b[differ]
                np.minimum.at(root, np.maximum(a, b), np.minimum(a, b))
        if not hooked:
            break
        while True:  # every node to its root
            grand = root[root]
            if np.array_equal(grand, root):
                break
            root = grand
    is_root = root == np.arange(num_nodes, dtype=root.dtype)
    number = np.cumsum(is_root, dtype=root.dtype)
    del is_root
    number -= 1
    return number[root]


def _ordered_merge(
    node0: np.ndarray, node1: np.ndarray, node_image: np.ndarray, component: np.ndarray
) -> np.ndarray:
    """Kruskal with the image-set constraint, as a tight Python loop: path halving, union by image-set size,
    image sets kept only for non-singletons. Merges can chain through earlier ones, so it does not
    vectorise; it runs at about 1-2 microseconds per edge on a laptop-class CPU.

    ``component`` [E] is each edge's connected component: no edge joins two, so each is merged alone (its
    edges in their order), batches of whole components at a time, and the image sets of a batch are
    dropped when it ends. Parents and images are 8-byte arrays, not lists of Python ints: together with
    the sets that held every merged component to the end, that was 2-3 GB at 10^5 images.
    """
    parent = array("q", range(len(node_image)))
    node_img = array("q", np.asarray(node_image, np.int64).tobytes())
    images: list[set | None] = [None] * len(node_image)
    order = np.argsort(component, kind="stable")  # by component, merge order inside each
    node0, node1 = node0[order], node1[order]
    change = np.flatnonzero(component[order][1:] != component[order][:-1]) + 1  # where components start
    del order
    start = 0
    while start < len(node0):
        after = np.searchsorted(change, start + _EDGE_CHUNK)  # a batch: whole components, ~_EDGE_CHUNK edges
        end = int(change[after]) if after < len(change) else len(node0)
        made: list[int] = []  # nodes given an image set in this batch
        for a, b in zip(node0[start:end].tolist(), node1[start:end].tolist()):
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
                made.append(a)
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
        for node in made:
            images[node] = None
        start = end
    del images, node_img
    root = np.frombuffer(parent, np.int64).copy()
    del parent
    while True:  # full path compression, vectorised
        grand = root[root]
        if np.array_equal(grand, root):
            return root
        root = grand


def _index_dtype(largest: int) -> type:
    """int32 for counts and indices up to ``largest`` where they fit, else int64."""
    return np.int32 if largest < np.iinfo(np.int32).max else np.int64


def _narrow(values: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """``values[nodes]`` as int32 where the values fit."""
    picked = values[nodes]
    return picked.astype(_index_dtype(int(np.abs(picked).max(initial=0))), copy=False)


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
