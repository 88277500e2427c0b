"""The tracks of a COLMAP database, built while its matches stream past one image pair at a time.

Same tracks as ``Tracks.from_edges`` over all pairs in memory (PixSfM's order: pairs by number of matches,
strongest first, ties by pair id; matches in stored order), but the client holds two int32 slots per match
(``image offset + keypoint``, placed straight at the match's position in that order) instead of every
keypoint and match blob plus int64 edge lists: 10^4 images with 2.5 x 10^7 matches took 6.0 GB before
(``pipelines/bench_scale.py`` has the numbers).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..colmap.database_stream import StreamedDatabase, pair_images
from .tracks import Tracks

# outside(image_id [E], keypoint [E]) -> bool [E]: keypoints kept out of the tracks (engine._outside_keypoints)
Outside = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class DatabaseTracks:
    tracks: Tracks
    num_pairs: int  # image pairs used (none of their images skipped)
    outside_image: np.ndarray  # [K] image and keypoint of each match end left out as ``outside``
    outside_keypoint: np.ndarray  # [K]


def database_tracks(
    database: StreamedDatabase, skipped: set[int], outside: Outside, min_length: int = 2
) -> DatabaseTracks:
    """Tracks over the pairs of ``database`` whose images are not ``skipped``; matches with an end that is
    ``outside`` are left out (the pair's weight stays its number of matches, as in ``from_edges``)."""
    image0, image1 = pair_images(database.pair_ids)
    used = ~np.isin(image0, list(skipped)) & ~np.isin(image1, list(skipped)) & (image0 != image1)
    image_ids = np.array([im.image_id for im in database.images], np.int64)
    image_offset = np.zeros(len(image_ids) + 1, np.int64)
    np.cumsum([database.keypoint_counts[i] for i in image_ids.tolist()], out=image_offset[1:])
    left_out: list[tuple[np.ndarray, np.ndarray]] = []
    # The slots go into the builder in a list it empties: it frees them once it has numbered the nodes.
    slots = list(_ordered_slots(database, used, image_ids, image_offset, outside, left_out))
    tracks = Tracks.from_ordered_slots(slots, image_ids, image_offset, min_length)
    outside_image, outside_keypoint = (
        (np.concatenate([a for a, _ in left_out]), np.concatenate([k for _, k in left_out]))
        if left_out
        else (np.zeros(0, np.int64), np.zeros(0, np.int64))
    )
    return DatabaseTracks(tracks, int(used.sum()), outside_image, outside_keypoint)


def _ordered_slots(
    database: StreamedDatabase,
    used: np.ndarray,
    image_ids: np.ndarray,
    image_offset: np.ndarray,
    outside: Outside,
    left_out: list[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray]:
    """Both ends' slots of every match of the ``used`` pairs, in merge order; the match ends that are
    ``outside`` are appended to ``left_out`` as (image ids, keypoints) and their matches dropped."""
    sizes = np.where(used, database.pair_sizes, 0)
    order = np.lexsort((database.pair_ids, -sizes))  # merge order; unused pairs take no room
    start = np.zeros(len(sizes), np.int64)
    start[order] = np.cumsum(sizes[order]) - sizes[order]
    first_slot = dict(zip(image_ids.tolist(), image_offset[:-1].tolist()))
    dtype = np.int32 if image_offset[-1] < np.iinfo(np.int32).max else np.int64
    slot0 = np.empty(int(sizes.sum()), dtype)
    slot1 = np.empty_like(slot0)
    for pair, (i, j, matches) in enumerate(database.iter_pairs()):
        if not used[pair]:
            continue
        k0, k1 = matches[:, 0].astype(np.int64), matches[:, 1].astype(np.int64)
        out0, out1 = outside(np.array([i]), k0), outside(np.array([j]), k1)  # broadcast: one image
        rows = slice(start[pair], start[pair] + len(matches))
        slot0[rows], slot1[rows] = first_slot[i] + k0, first_slot[j] + k1
        if out0.any() or out1.any():
            slot0[rows][out0 | out1] = -1
            left_out += [(np.full(out0.sum(), i), k0[out0]), (np.full(out1.sum(), j), k1[out1])]
    keep = slot0 >= 0
    return (slot0[keep], slot1[keep]) if not keep.all() else (slot0, slot1)
