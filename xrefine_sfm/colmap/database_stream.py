"""Reading a COLMAP database a piece at a time: each image's keypoints when asked, the matches of one image
pair after another.

``read_database`` holds every keypoint and match in memory at once (6 GB for 10^4 images and 2.5 x 10^7
matches, ``pipelines/bench_scale.py``). Refinement needs an image's keypoints only while it checks them or
cuts its patches, and the matches only while it builds the tracks, so the client reads them from here and
keeps what the tracks hold. Read with ``sqlite3`` from a private copy (as ``read_database``, never the
user's file); the blobs are COLMAP's: keypoints rows x cols float32, matches rows x 2 uint32.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import XRefineError
from .database import (
    ImageInfo,
    check_blobs,
    check_image_keypoints,
    check_not_empty,
    check_pair_matches,
    keypoint_array,
    match_table,
    missing_camera,
    warn_unconfigured,
)

PAIR_ID_FACTOR = 2147483647  # COLMAP's kMaxNumImages: pair_id = i * PAIR_ID_FACTOR + j, with i < j
UNDEFINED_CONFIG = 0  # pycolmap.TwoViewGeometryConfiguration.UNDEFINED


def pair_images(pair_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(image i, image j) of each COLMAP pair id, as ``pycolmap.pair_id_to_image_pair``, for arrays."""
    pair_ids = np.asarray(pair_ids, np.int64)
    return pair_ids // PAIR_ID_FACTOR, pair_ids % PAIR_ID_FACTOR


class StoredKeypoints(Mapping):
    """Image id -> its keypoints [N, 2|4|6] float32, read from the database file at each access (nothing
    is kept): what ``DatabaseContents.keypoints`` holds in memory, at the cost of one blob read (0.1 ms
    for 2,000 keypoints; a new connection per read would cost 0.5 ms more, re-reading the schema)."""

    def __init__(self, path: Path, image_ids: list[int]):
        self.path = Path(path)
        self._ids = set(image_ids)
        self._order = list(image_ids)
        self._conn = _connect(self.path, shared=True)
        self._lock = threading.Lock()  # decoding threads read keypoints too

    def __getitem__(self, image_id: int) -> np.ndarray:
        if image_id not in self._ids:
            raise KeyError(image_id)
        with self._lock:
            row = self._conn.execute(
                "SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (int(image_id),)
            ).fetchone()
        return _keypoints(row)

    def __iter__(self) -> Iterator[int]:
        return iter(self._order)

    def __len__(self) -> int:
        return len(self._order)

    def close(self) -> None:
        """Let go of the file before it is written and committed: an open reader of a WAL database keeps
        its ``-wal`` file beside it, which ``DatabaseUpdate.commit`` refuses to leave behind."""
        with self._lock:
            self._conn.close()


@dataclass
class StreamedDatabase:
    """A checked database whose keypoints and matches stay in its file until they are needed."""

    path: Path  # the private copy read
    label: Path  # the user's database, named in errors
    match_table: str  # two_view_geometries or matches
    images: list[ImageInfo]  # by image id
    keypoints: StoredKeypoints
    keypoint_counts: dict[int, int]  # image id -> its number of keypoints
    pair_ids: np.ndarray  # [P] int64 ascending: the pairs with matches
    pair_sizes: np.ndarray  # [P] int64 their numbers of matches

    @property
    def matched_image_ids(self) -> list[int]:
        return sorted(set(np.concatenate(pair_images(self.pair_ids)).tolist()))

    def iter_pairs(self) -> Iterator[tuple[int, int, np.ndarray]]:
        """``(image i, image j, matches [M, 2] uint32)`` for each of ``pair_ids`` in order, its keypoint
        indices checked; one pair's blob in memory at a time."""
        conn = _connect(self.path)
        try:
            rows = conn.execute(
                f"SELECT pair_id, rows, data FROM {self.match_table} WHERE rows > 0 ORDER BY pair_id"
            )
            for pair_id, num, data in rows:
                i, j = divmod(pair_id, PAIR_ID_FACTOR)
                matches = np.frombuffer(data, np.uint32).reshape(num, 2)
                check_pair_matches(i, j, matches, self.keypoint_counts, self.label)
                yield i, j, matches
        finally:
            conn.close()


def open_streamed(path: Path, label: Path, matches: str = "verified") -> StreamedDatabase:
    """The images and the pair sizes of a private copy ``path``, every keypoint checked as
    ``database.validate`` does (image by image); the match indices are checked as ``iter_pairs`` reads
    them. Errors name ``label``."""
    table = match_table(matches)
    check_blobs(path, label, table)
    try:
        conn = _connect(path)
    except sqlite3.Error as err:
        raise XRefineError(f"{label}: cannot read the database: {err}") from None
    try:
        images = _read_images(conn, label)
        pairs = conn.execute(f"SELECT pair_id, rows FROM {table} WHERE rows > 0 ORDER BY pair_id").fetchall()
        undefined = (
            conn.execute(
                f"SELECT count(*) FROM {table} WHERE rows > 0 AND config = ?", (UNDEFINED_CONFIG,)
            ).fetchone()[0]
            if matches == "verified"
            else 0
        )
    finally:
        conn.close()
    keypoints = StoredKeypoints(path, [im.image_id for im in images])
    counts = {}
    for im in images:
        kps = keypoints[im.image_id]
        check_image_keypoints(im, kps, label)
        counts[im.image_id] = len(kps)
    check_not_empty(label, len(images), counts.values())
    pair_ids = np.array([p for p, _ in pairs], np.int64)
    unknown = np.setdiff1d(np.concatenate(pair_images(pair_ids)), list(counts))
    if len(unknown):
        raise XRefineError(f"{label}: matches refer to image id {int(unknown[0])}, which the database lacks")
    warn_unconfigured(label, undefined)
    return StreamedDatabase(
        path=Path(path),
        label=Path(label),
        match_table=table,
        images=images,
        keypoints=keypoints,
        keypoint_counts=counts,
        pair_ids=pair_ids,
        pair_sizes=np.array([n for _, n in pairs], np.int64),
    )


def _read_images(conn: sqlite3.Connection, label: Path) -> list[ImageInfo]:
    images = []
    rows = conn.execute(
        "SELECT i.image_id, i.name, i.camera_id, c.width, c.height FROM images i "
        "LEFT JOIN cameras c ON c.camera_id = i.camera_id ORDER BY i.image_id"
    )
    for image_id, name, camera_id, width, height in rows:
        if width is None:
            raise missing_camera(label, name, camera_id)
        images.append(ImageInfo(image_id, name, camera_id, int(width), int(height)))
    return images


def _keypoints(row: tuple | None) -> np.ndarray:
    if row is None or not row[0]:
        return keypoint_array(np.zeros((0, row[1] if row else 2), np.float32))
    num, cols, data = row
    return keypoint_array(np.frombuffer(data, np.float32).reshape(num, cols))


def _connect(path: Path, shared: bool = False) -> sqlite3.Connection:
    """A read-only connection; ``shared``: usable from other threads (the caller serialises its use)."""
    return sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True, check_same_thread=not shared)
