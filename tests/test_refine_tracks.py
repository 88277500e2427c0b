"""Track building and reference selection, against hand-made graphs and an independent naive Kruskal."""

from __future__ import annotations

import time

import numpy as np
import pycolmap
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from xrefine_sfm.refinement import tracks as tracks_module
from xrefine_sfm.refinement.engine import refine_database
from xrefine_sfm.refinement.tracks import Tracks, edges_from_pairs


def as_sets(tracks: Tracks) -> set[frozenset]:
    """Tracks as a set of sets of (image, keypoint), independent of any ordering."""
    nodes = list(zip(tracks.image_id.tolist(), tracks.keypoint.tolist()))
    return {frozenset(nodes[tracks.offsets[t] : tracks.offsets[t + 1]]) for t in range(tracks.num_tracks)}


def naive_tracks(edges: list[tuple[int, int, int, int, float]]) -> set[frozenset]:
    """PixSfM's rule written the obvious way: edges by (-weight, pair, input order), merge image-disjoint sets."""
    order = sorted(
        range(len(edges)),
        key=lambda k: (-edges[k][4], min(edges[k][0], edges[k][2]), max(edges[k][0], edges[k][2]), k),
    )
    component: dict[tuple, frozenset] = {}
    for k in order:
        i, a, j, b, _ = edges[k]
        if i == j:
            continue
        ca = component.get((i, a), frozenset([(i, a)]))
        cb = component.get((j, b), frozenset([(j, b)]))
        if ca == cb or {n[0] for n in ca} & {n[0] for n in cb}:
            continue
        merged = ca | cb
        for node in merged:
            component[node] = merged
    return {c for c in set(component.values()) if len(c) >= 2}


def random_edges(rng: np.random.Generator, num_images: int, num_points: int, wrong: float):
    """Matches of scene points seen in random image subsets, plus a fraction of wrong matches."""
    edges = []
    pair_weight = {}
    for p in range(num_points):
        images = rng.choice(num_images, rng.integers(2, min(6, num_images) + 1), replace=False)
        for x in range(len(images)):
            for y in range(x + 1, len(images)):
                if rng.random() < 0.7:
                    edges.append([images[x], p, images[y], p])
    for _ in range(int(wrong * len(edges))):
        i, j = rng.choice(num_images, 2, replace=False)
        edges.append([i, rng.integers(num_points), j, rng.integers(num_points)])
    edges = np.array(edges, np.int64)
    for i, j in zip(np.minimum(edges[:, 0], edges[:, 2]), np.maximum(edges[:, 0], edges[:, 2])):
        pair_weight[(i, j)] = pair_weight.get((i, j), 0) + 1
    weight = np.array([pair_weight[(min(e[0], e[2]), max(e[0], e[2]))] for e in edges], np.float64)
    return edges, weight


def build(edges: np.ndarray, weight: np.ndarray, min_length: int = 2) -> Tracks:
    return Tracks.from_edges(edges[:, 0], edges[:, 1], edges[:, 2], edges[:, 3], weight, min_length)


def test_conflicting_chain_is_cut_at_its_weakest_link():
    # 1:0 - 2:0 - 3:0 - 1:5 is a chain that would put keypoints 0 and 5 of image 1 in one track.
    edges = np.array([[1, 0, 2, 0], [2, 0, 3, 0], [3, 0, 1, 5]])
    weight = np.array([30.0, 20.0, 10.0])
    assert as_sets(build(edges, weight)) == {frozenset({(1, 0), (2, 0), (3, 0)})}
    weight = np.array([10.0, 20.0, 30.0])  # now the link 1:0 - 2:0 is the weakest
    assert as_sets(build(edges, weight)) == {frozenset({(2, 0), (3, 0), (1, 5)})}


def test_equal_weights_resolve_by_image_pair_then_order():
    edges = np.array([[2, 0, 3, 0], [1, 0, 2, 0], [1, 5, 3, 0]])
    weight = np.ones(3)
    # Pair (1, 2) comes before (1, 3) and (2, 3): 1:0-2:0, then (1,3): 1:5-3:0, then (2,3) conflicts.
    assert as_sets(build(edges, weight)) == {frozenset({(1, 0), (2, 0)}), frozenset({(1, 5), (3, 0)})}


@pytest.mark.parametrize("seed", range(4))
def test_matches_naive_kruskal_and_never_repeats_an_image(seed):
    rng = np.random.default_rng(seed)
    edges, weight = random_edges(rng, num_images=8, num_points=300, wrong=0.15)
    tracks = build(edges, weight)
    assert as_sets(tracks) == naive_tracks([(*e, w) for e, w in zip(edges.tolist(), weight.tolist())])
    for t in range(tracks.num_tracks):
        images = tracks.image_id[tracks.offsets[t] : tracks.offsets[t + 1]]
        assert len(np.unique(images)) == len(images)
    assert np.all(np.diff(tracks.track) >= 0) and np.array_equal(np.bincount(tracks.track), tracks.lengths)


@pytest.mark.parametrize("seed", range(3))
def test_components_in_small_chunks_are_scipys(monkeypatch, seed):
    """The array union-find (edges hooked a chunk at a time) gives scipy's connected components, numbered
    alike (by smallest node), on random graphs and on a path whose edges come largest node first."""
    monkeypatch.setattr(tracks_module, "_HOOK_CHUNK", 97)
    rng = np.random.default_rng(seed)
    n = 5000
    path = np.arange(n - 1, 0, -1, dtype=np.int32)
    for node0, node1 in [
        (rng.integers(0, n, 3000, dtype=np.int32), rng.integers(0, n, 3000, dtype=np.int32)),
        (path, path - 1),
    ]:
        graph = coo_matrix((np.ones(len(node0)), (node0, node1)), shape=(n, n))
        expected = connected_components(graph, directed=False)[1]
        labels = tracks_module._components(node0, node1, n)
        assert labels.dtype == np.int32 and np.array_equal(labels, expected)


@pytest.mark.parametrize("seed", range(3))
def test_small_merge_batches_give_the_same_tracks(monkeypatch, seed):
    """Conflicting components merged a few edges (whole components) at a time, their image sets dropped
    after each batch, and edges hooked in chunks: still PixSfM's tracks."""
    monkeypatch.setattr(tracks_module, "_EDGE_CHUNK", 5)
    monkeypatch.setattr(tracks_module, "_HOOK_CHUNK", 13)
    rng = np.random.default_rng(100 + seed)
    edges, weight = random_edges(rng, num_images=10, num_points=400, wrong=0.2)
    tracks = build(edges, weight)
    assert as_sets(tracks) == naive_tracks([(*e, w) for e, w in zip(edges.tolist(), weight.tolist())])


def test_track_columns_are_int32_and_the_slots_are_handed_over():
    """16 bytes per node instead of 32; the builder empties the list of slots it is given, so that they
    can be freed before the spanning forest (10^5 images: 1.8 GB)."""
    # Image 7 holds slots 0-2, image 9 slots 3-5: 7:0-9:0, 7:1-9:1, then 7:2-9:1 repeats image 7.
    slots = [np.array([0, 1, 2], np.int32), np.array([3, 4, 4], np.int32)]
    tracks = Tracks.from_ordered_slots(slots, np.array([7, 9]), np.array([0, 3, 6]))
    assert slots == []
    assert as_sets(tracks) == {frozenset({(7, 0), (9, 0)}), frozenset({(7, 1), (9, 1)})}
    for name in ("image_id", "keypoint", "track", "degree"):
        assert getattr(tracks, name).dtype == np.int32, name


def test_deterministic_and_independent_of_pair_order():
    rng = np.random.default_rng(7)
    edges, weight = random_edges(rng, num_images=6, num_points=200, wrong=0.1)
    pairs = {}
    for e in edges.tolist():
        key = (min(e[0], e[2]), max(e[0], e[2]))
        pairs.setdefault(key, []).append([e[1], e[3]] if e[0] < e[2] else [e[3], e[1]])
    listed = [(i, j, np.array(m)) for (i, j), m in pairs.items()]
    first = Tracks.from_edges(*edges_from_pairs(listed))
    first.select_references()
    for perm_seed in range(3):
        shuffled = [listed[k] for k in np.random.default_rng(perm_seed).permutation(len(listed))]
        again = Tracks.from_edges(*edges_from_pairs(shuffled))
        again.select_references()
        for name in ("image_id", "keypoint", "track", "offsets", "degree", "is_reference"):
            assert np.array_equal(getattr(first, name), getattr(again, name)), name


def test_min_track_length_and_histogram():
    # Tracks of length 2, 3 and 4 (stars around image 1).
    edges = np.array([[1, 0, 2, 0], [1, 1, 2, 1], [1, 1, 3, 1], [1, 2, 2, 2], [1, 2, 3, 2], [1, 2, 4, 2]])
    weight = np.ones(len(edges))
    assert build(edges, weight).length_histogram() == {2: 1, 3: 1, 4: 1}
    long = build(edges, weight, min_length=3)
    assert long.length_histogram() == {3: 1, 4: 1} and len(long) == 7
    assert build(edges, weight, min_length=5).num_tracks == 0


def test_degree_reference_is_the_best_connected_keypoint():
    # Track over images 1..4: 3:7 is matched to all others, 1:0 and 2:0 also to each other.
    edges = np.array([[3, 7, 1, 0], [3, 7, 2, 0], [3, 7, 4, 0], [1, 0, 2, 0]])
    tracks = build(edges, np.ones(4))
    tracks.select_references("degree")
    assert tracks.num_tracks == 1
    ref = np.flatnonzero(tracks.is_reference)
    assert (tracks.image_id[ref][0], tracks.keypoint[ref][0]) == (3, 7)
    assert tracks.degree.tolist() == [2, 2, 3, 1]  # nodes in image order 1, 2, 3, 4


def test_degree_ties_go_to_the_lowest_image_id():
    edges = np.array([[5, 1, 2, 3]])  # both nodes have degree 1
    tracks = build(edges, np.ones(1))
    tracks.select_references("degree")
    assert tracks.image_id[tracks.is_reference].tolist() == [2]


def test_scale_reference_is_the_median_scale():
    edges = np.array([[1, 0, 2, 0], [2, 0, 3, 0], [3, 0, 4, 0], [4, 0, 5, 0]])
    tracks = build(edges, np.ones(4))
    scale = np.array([1.0, 8.0, 2.0, 4.0, 3.0])  # per node, nodes in image order 1..5
    tracks.select_references("scale", scale)
    assert tracks.image_id[tracks.is_reference].tolist() == [5]  # scale 3 is the median
    tracks.select_references("scale", np.full(5, np.nan))  # no scales: falls back to degree
    assert tracks.image_id[tracks.is_reference].tolist() == [2]


def test_self_matches_are_ignored_and_labels_build_tracks():
    edges = np.array([[1, 0, 1, 1], [1, 0, 2, 0]])
    assert as_sets(build(edges, np.ones(2))) == {frozenset({(1, 0), (2, 0)})}
    # From 3D-point labels (e.g. a reconstruction): any label values, any node order.
    tracks = Tracks.from_labels(
        np.array([3, 1, 2, 1]), np.array([0, 4, 9, 5]), np.array([70, 70, 70, 12]), np.zeros(4, np.int64)
    )
    assert as_sets(tracks) == {frozenset({(1, 4), (2, 9), (3, 0)})}


def test_a_million_edges_in_seconds():
    """Tracks of 8 over 200 images, each keypoint matched to the next two of its track (~1.6M edges)."""

    rng = np.random.default_rng(0)
    num_tracks, length, num_images = 125_000, 8, 200
    images = (np.arange(num_tracks)[:, None] * 7 + np.arange(length) * 23) % num_images
    keypoints = np.repeat(np.arange(num_tracks)[:, None], length, axis=1)
    cols = [(a, a + d) for d in (1, 2) for a in range(length - d)]
    e = np.array([[images[:, a], keypoints[:, a], images[:, b], keypoints[:, b]] for a, b in cols])
    edges = e.transpose(0, 2, 1).reshape(-1, 4)
    bad = rng.integers(0, len(edges), len(edges) // 100)  # 1% wrong matches cause conflicts to resolve
    edges[bad, 3] = rng.integers(0, num_tracks, len(bad))
    start = time.perf_counter()
    tracks = build(edges, rng.integers(15, 500, len(edges)).astype(float))
    elapsed = time.perf_counter() - start
    assert len(edges) > 1_500_000 and tracks.num_tracks > 0.95 * num_tracks
    assert elapsed < 10, f"{elapsed:.1f} s"


def test_decoding_overlaps_the_network_only_with_cores_to_spare(monkeypatch):
    """Decoding threads next to torch's threads on too few cores slowed short tracks by 15-40% (2 cores)."""
    from xrefine_sfm.network.inference import InferenceOptions
    from xrefine_sfm.refinement.passes import DECODE_WORKERS, decoding_overlaps_inference

    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert not decoding_overlaps_inference(InferenceOptions(threads=2))
    assert not decoding_overlaps_inference(InferenceOptions(threads=1))
    monkeypatch.setattr("os.cpu_count", lambda: 2 + DECODE_WORKERS)
    assert decoding_overlaps_inference(InferenceOptions(threads=2))
    assert not decoding_overlaps_inference(InferenceOptions(threads=3))


def test_one_thread_decodes_one_image_at_a_time(grid_db, tmp_path, monkeypatch):
    """`--threads 1` keeps a run to one core (a Dask worker of one thread used 1.23 cores with two decoding
    threads); with 2 threads two images decode at once. Decoding threads change no pixel: the keypoints
    differ only by torch's rounding with 1 or 2 threads."""
    import threading

    from xrefine_sfm.refinement import passes

    lock, running, most = threading.Lock(), [0], [0]
    decode_and_cut = passes.decode_and_cut

    def counted(*args):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        try:
            time.sleep(0.02)  # so that images queued together would overlap
            return decode_and_cut(*args)
        finally:
            with lock:
                running[0] -= 1

    monkeypatch.setattr(passes, "decode_and_cut", counted)
    outputs = {}
    for threads in (1, 2):
        most[0] = 0
        outputs[threads] = tmp_path / f"refined_{threads}.db"
        refine_database(grid_db.database, grid_db.image_dir, outputs[threads], threads=threads, quiet=True)
        assert most[0] == threads
    assert _same_keypoints(outputs[1], outputs[2])


def _same_keypoints(a, b) -> bool:
    with pycolmap.Database.open(a) as da, pycolmap.Database.open(b) as db:
        return all(
            np.allclose(da.read_keypoints(im.image_id), db.read_keypoints(im.image_id), rtol=0, atol=1e-4)
            for im in da.read_all_images()
        )


def test_inference_chunks_stay_bounded_when_all_tracks_complete_at_the_last_image():
    """Tracks that all end in the last decoded image must still go to the network chunk by chunk, on track
    boundaries, covering every slot once (otherwise the whole patch store is read into memory at once)."""
    from xrefine_sfm.refinement.passes import _chunk_stop, _nodes_by_image, _processing_order

    rng = np.random.default_rng(1)
    edges, lengths = [], []
    for point in range(300):  # tracks of 2..6 images, every one through image 9 (decoded last)
        images = np.r_[rng.choice(9, rng.integers(1, 6), replace=False), 9]
        edges += [[images[0], point, j, point] for j in images[1:]]
        lengths.append(len(images))
    tracks = build(np.array(edges, np.int64), np.ones(len(edges)))
    order, slot, ready_after, track_ends = _processing_order(tracks, _nodes_by_image(tracks))
    assert ready_after[:-1].max() == 0 and ready_after[-1] == len(tracks) == sum(lengths)
    assert len(track_ends) == tracks.num_tracks  # each slot range [previous end, end) is one whole track
    slot_track = [
        set(tracks.track[order[a:b]].tolist()) for a, b in zip(np.r_[0, track_ends[:-1]], track_ends)
    ]
    assert all(len(t) == 1 for t in slot_track) and len(set.union(*slot_track)) == tracks.num_tracks
    chunk, done, pieces = 40, 0, []
    while done < len(tracks):
        stop = _chunk_stop(track_ends, done, chunk, len(tracks))
        pieces.append((done, stop))
        done = stop
    assert pieces[0][0] == 0 and pieces[-1][1] == len(tracks)
    assert all(a[1] == b[0] for a, b in zip(pieces, pieces[1:]))
    assert all(set(p) <= set(track_ends.tolist()) | {0} for p in pieces)  # whole tracks
    assert max(stop - start for start, stop in pieces) < chunk + 6 and len(pieces) >= len(tracks) // (
        chunk + 6
    )
    assert _chunk_stop(track_ends, 0, chunk, 17) == 17  # never beyond what is ready


def test_images_decode_in_order_with_a_bounded_queue(monkeypatch):
    """The engine's decoding step keeps at most DECODE_WORKERS + 1 images pending (their pixels in memory),
    and hands them back in ``by_image`` order whatever order the threads finish in."""
    from concurrent.futures import ThreadPoolExecutor
    from types import SimpleNamespace

    from xrefine_sfm.refinement import passes

    def fake_decode_and_cut(layout, image, nodes, image_path, max_edge, store):
        time.sleep(0.01 * (image % 3))  # finish out of order
        return image

    monkeypatch.setattr(passes, "decode_and_cut", fake_decode_and_cut)
    layout = SimpleNamespace(by_image=[(i, np.array([i])) for i in range(10)])
    with ThreadPoolExecutor(passes.DECODE_WORKERS) as pool:
        decoder = passes.ImageDecoder(pool, layout, {i: i for i in range(10)}, None, 0, None)
        got = []
        for _ in range(10):
            assert len(decoder.pending) <= passes.DECODE_WORKERS + 1
            got.append(decoder.next())
            decoder.fill()
    assert got == list(range(10)) and not decoder.pending


def test_inference_reads_the_store_one_chunk_of_whole_tracks_at_a_time(monkeypatch):
    """The inference step reads slot ranges that end on track ends and records every chunk's placement."""
    from types import SimpleNamespace

    from xrefine_sfm.refinement import passes

    reads, recorded = [], []
    store = SimpleNamespace(read=lambda a, b: reads.append((a, b)) or np.zeros(b - a))
    monkeypatch.setattr(passes, "infer_chunk", lambda layout, nodes, *rest: (nodes, None))
    monkeypatch.setattr(passes, "place_chunk", lambda layout, nodes, delta, conf, options: delta)
    track_ends = np.array([3, 5, 9, 12, 20])
    layout = SimpleNamespace(track_ends=track_ends, order=np.arange(20) + 100)
    result = SimpleNamespace(record=lambda chunk: recorded.append(chunk.tolist()))
    options = SimpleNamespace(inference=None)
    passes._infer_slots(layout, store, 3, 20, 4, None, None, options, result)
    assert reads == [(3, 9), (9, 20)]  # first track end at least 4 slots on, at most 20
    assert recorded == [list(range(103, 109)), list(range(109, 120))]
