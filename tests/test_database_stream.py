"""The streamed reader builds the same tracks as the in-memory one, from real SQLite COLMAP databases."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from xrefine_sfm import XRefineError
from xrefine_sfm.colmap.database import read_database
from xrefine_sfm.colmap.database_stream import PAIR_ID_FACTOR, open_streamed
from xrefine_sfm.refinement.database_tracks import database_tracks
from xrefine_sfm.refinement.tracks import Tracks, edges_from_pairs

FIELDS = ("image_id", "keypoint", "track", "offsets", "degree", "is_reference")


def _copy(database: Path, folder: Path, name: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    return Path(shutil.copyfile(database, folder / name))


def _in_memory(database: Path, folder: Path, outside=None, min_length: int = 2):
    """The tracks as ``refine`` built them before streaming: every pair's edges in memory."""
    contents = read_database(_copy(database, folder, "memory.db"), database)
    image0, keypoint0, image1, keypoint1, weight = edges_from_pairs(contents.pairs)
    keep = np.ones(len(image0), bool)
    if outside is not None:
        keep = ~(outside(image0, keypoint0) | outside(image1, keypoint1))
    tracks = Tracks.from_edges(
        image0[keep], keypoint0[keep], image1[keep], keypoint1[keep], weight[keep], min_length
    )
    return contents, tracks


def _assert_same(old: Tracks, new: Tracks, scale: np.ndarray | None = None) -> None:
    for strategy in ("degree", "scale"):
        old.select_references(strategy, scale)
        new.select_references(strategy, scale)
        for name in FIELDS:
            np.testing.assert_array_equal(getattr(new, name), getattr(old, name), err_msg=name)


@pytest.fixture(scope="module")
def generated(load_pipeline, tmp_path_factory) -> Path:
    """84 images, tracks of 2-10 views, 1 % wrong matches (conflicting tracks), 6-column keypoints; written
    in 3 blocks of 28 images (the generator's pairs across blocks and around its ring of images)."""
    path = tmp_path_factory.mktemp("scale") / "generated.db"
    stats = load_pipeline("bench_scale").generate_database(path, 84, seed=3, block=28)
    assert stats["verified_matches"] > 100_000
    return path


def test_generated_database_same_tracks_and_keypoints(generated, tmp_path):
    contents, old = _in_memory(generated, tmp_path)
    stream = open_streamed(_copy(generated, tmp_path, "stream.db"), generated)
    new = database_tracks(stream, set(), lambda i, k: np.zeros(len(k), bool)).tracks
    assert old.num_tracks > 10_000 and max(old.length_histogram()) > 10  # wrong matches cut long chains
    scale = np.random.default_rng(0).uniform(1, 4, len(old))
    _assert_same(old, new, scale)
    assert [im.image_id for im in stream.images] == [im.image_id for im in contents.images]
    assert len(stream.pair_ids) == len(contents.pairs)
    for im in contents.images:
        np.testing.assert_array_equal(stream.keypoints[im.image_id], contents.keypoints[im.image_id])


def test_skipped_images_and_outside_keypoints_left_out_as_before(generated, tmp_path):
    def outside(image_id, keypoint):  # every 97th keypoint of the even images
        return (image_id % 2 == 0) & (keypoint % 97 == 0)

    skipped = {5, 17}
    contents, _ = _in_memory(generated, tmp_path)
    kept = [(i, j, m) for i, j, m in contents.pairs if i not in skipped and j not in skipped]
    image0, keypoint0, image1, keypoint1, weight = edges_from_pairs(kept)
    out0, out1 = outside(image0, keypoint0), outside(image1, keypoint1)
    keep = ~(out0 | out1)
    old = Tracks.from_edges(image0[keep], keypoint0[keep], image1[keep], keypoint1[keep], weight[keep], 3)
    built = database_tracks(open_streamed(_copy(generated, tmp_path, "s.db"), generated), skipped, outside, 3)
    _assert_same(old, built.tracks)
    assert built.num_pairs == len(kept)
    assert sorted(zip(built.outside_image.tolist(), built.outside_keypoint.tolist())) == sorted(
        zip(np.r_[image0[out0], image1[out1]].tolist(), np.r_[keypoint0[out0], keypoint1[out1]].tolist())
    )


@pytest.mark.parametrize("scene", ["grid_scene", "sift_scene"])
def test_rendered_scene_same_tracks(scene, request, tmp_path):
    """The rendered test scenes: 2-column grid detections and OpenCV SIFT (6 columns)."""
    database = request.getfixturevalue(scene).database
    contents, old = _in_memory(database, tmp_path)
    stream = open_streamed(_copy(database, tmp_path, "stream.db"), database)
    new = database_tracks(stream, set(), lambda i, k: np.zeros(len(k), bool)).tracks
    assert old.num_tracks > 50
    _assert_same(old, new)
    for im in contents.images:
        np.testing.assert_array_equal(stream.keypoints[im.image_id], contents.keypoints[im.image_id])


def _damage(database: Path, folder: Path, sql: str, *args) -> Path:
    path = _copy(database, folder, "damaged.db")
    conn = sqlite3.connect(path)
    conn.execute(sql, args)
    conn.commit()
    conn.close()
    return path


def test_match_of_a_missing_keypoint_named_as_before(generated, tmp_path):
    pair_id = 1 * PAIR_ID_FACTOR + 2
    (rows,) = (
        sqlite3.connect(generated)
        .execute("SELECT rows FROM two_view_geometries WHERE pair_id = ?", (pair_id,))
        .fetchone()
    )
    matches = np.full((rows, 2), 10**6, np.uint32)
    damaged = _damage(
        generated,
        tmp_path,
        "UPDATE two_view_geometries SET data = ? WHERE pair_id = ?",
        matches.tobytes(),
        pair_id,
    )
    with pytest.raises(XRefineError) as old:
        read_database(_copy(damaged, tmp_path / "old", "old.db"), generated)
    stream = open_streamed(damaged, generated)
    with pytest.raises(XRefineError) as new:
        database_tracks(stream, set(), lambda i, k: np.zeros(len(k), bool))
    assert str(new.value) == str(old.value)
    assert "matches of images 1 and 2 refer to keypoint 1000000 of image 1" in str(new.value)


def test_match_of_a_missing_image_and_far_outside_keypoint(generated, tmp_path):
    damaged = _damage(
        generated,
        tmp_path,
        "UPDATE two_view_geometries SET pair_id = ? WHERE pair_id = ?",
        1 * PAIR_ID_FACTOR + 999,
        1 * PAIR_ID_FACTOR + 2,
    )
    with pytest.raises(XRefineError, match="matches refer to image id 999, which the database lacks"):
        open_streamed(damaged, generated)
    kps = np.zeros((4, 6), np.float32)
    kps[2, :2] = 900, 10  # the camera is 640 x 480
    damaged = _damage(
        generated, tmp_path / "b", "UPDATE keypoints SET rows = 4, data = ? WHERE image_id = 3", kps.tobytes()
    )
    with pytest.raises(
        XRefineError, match=r"keypoint 2 of image '000002.jpg' at \(900.00, 10.00\) is far outside"
    ):
        open_streamed(damaged, generated)
