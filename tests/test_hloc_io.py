"""hloc file conventions: pair names and lookups, +0.5 import, round trip, clear errors (no network needed)."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pycolmap
import pytest

from hloc_files import write_hloc_files
from xrefine_sfm import XRefineError
from xrefine_sfm.colmap.hloc_files import find_pair, names_to_pair, read_hloc
from xrefine_sfm.refinement.hloc import build_database, write_refined_features

A, B = "dslr_images_undistorted/DSC_2389.JPG", "dslr_images_undistorted/DSC_2390.JPG"


@pytest.fixture(scope="module")
def files(synthetic_scene_small, tmp_path_factory):
    return write_hloc_files(synthetic_scene_small, tmp_path_factory.mktemp("hloc"))


def db_contents(path, scratch):
    copy = scratch / f"copy_{len(list(scratch.glob('copy_*')))}.db"
    shutil.copyfile(path, copy)
    with pycolmap.Database.open(copy) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        keypoints = {names[i]: db.read_keypoints(i) for i in names}
        pair_ids, matches = db.read_all_matches()
        cameras = {names[im.image_id]: db.read_camera(im.camera_id) for im in db.read_all_images()}
    pairs = {}
    for pid, m in zip(pair_ids, matches):
        i, j = pycolmap.pair_id_to_image_pair(pid)
        pairs[(names[i], names[j])] = np.asarray(m)
    return keypoints, pairs, cameras


def test_pair_names_are_hlocs():
    assert names_to_pair(A, B) == "dslr_images_undistorted-DSC_2389.JPG/dslr_images_undistorted-DSC_2390.JPG"
    assert (
        names_to_pair(A, B, "_")
        == "dslr_images_undistorted-DSC_2389.JPG_dslr_images_undistorted-DSC_2390.JPG"
    )


def test_find_pair_order_and_legacy(tmp_path):
    path = tmp_path / "m.h5"
    with h5py.File(path, "w") as f:
        f.create_group("x-a/x-b").create_dataset("matches0", data=[0])
        f.create_group("x-d_x-c").create_dataset("matches0", data=[0])
    with h5py.File(path, "r") as f:
        assert find_pair(f, "x/a", "x/b") == ("x-a/x-b", False)
        assert find_pair(f, "x/b", "x/a") == ("x-a/x-b", True)
        assert find_pair(f, "x/d", "x/c") == ("x-d_x-c", False)
        assert find_pair(f, "x/c", "x/d") == ("x-d_x-c", True)
        assert find_pair(f, "x/a", "x/c") is None


def test_import_adds_half_pixel_and_keeps_matches(files, tmp_path):
    build_database(files.features, files.matches, files.pairs, files.image_dir, tmp_path / "h.db")
    keypoints, pairs, cameras = db_contents(tmp_path / "h.db", tmp_path)
    with h5py.File(files.features) as f, h5py.File(files.matches) as m:
        for name in files.names:
            kp = f[name]["keypoints"][()]
            xy = keypoints[name][:, :2]  # then hloc SIFT's scale and orientation
            np.testing.assert_array_equal(xy, kp + np.float32(0.5))  # hloc's float32 kp + 0.5
            # back to hloc's convention: the same numbers (these keypoints are >= 0.5 in COLMAP's convention)
            np.testing.assert_array_equal(xy - np.float32(0.5), kp)
            assert (cameras[name].width, cameras[name].height) == tuple(f[name]["image_size"][()])
        for (a, b), db_matches in pairs.items():
            key = a.replace("/", "-") + "/" + b.replace("/", "-")
            if key not in m:
                key, db_matches = b.replace("/", "-") + "/" + a.replace("/", "-"), db_matches[:, ::-1]
            matches0 = m[key]["matches0"][()]
            expected = np.flatnonzero(matches0 >= 0)
            got = db_matches[np.argsort(db_matches[:, 0])]
            np.testing.assert_array_equal(got[:, 0], expected)
            np.testing.assert_array_equal(got[:, 1], matches0[expected])
    assert len(pairs) == 10


@pytest.mark.parametrize("layout", [dict(reverse_every=2), dict(legacy=True)])
def test_reversed_and_legacy_pairs_read_the_same(files, synthetic_scene_small, tmp_path, layout):
    other = write_hloc_files(synthetic_scene_small, tmp_path / "other", **layout)
    reference = {(a, b): m for a, b, m in read_hloc(files.features, files.matches, files.pairs).pairs}
    for a, b, m in read_hloc(other.features, other.matches, other.pairs).pairs:
        order = np.argsort(m[:, 0])
        np.testing.assert_array_equal(m[order], reference[(a, b)][np.argsort(reference[(a, b)][:, 0])])


def test_unchanged_keypoints_give_an_identical_file(files, tmp_path):
    with h5py.File(files.features) as f:
        colmap = {name: f[name]["keypoints"][()] + np.float32(0.5) for name in files.names}
    assert write_refined_features(files.features, tmp_path / "out.h5", colmap, colmap) == (0, 0)
    assert (tmp_path / "out.h5").read_bytes() == files.features.read_bytes()


def test_float16_keypoints_are_widened_keeping_their_layout(tmp_path):
    """as_half files: a refined keypoints dataset becomes float32 with the same attributes and compression."""
    features = tmp_path / "features.h5"
    keypoints = np.array([[300.25, 10.5], [1030.0, 700.0], [5.0, 6.0]], np.float16)
    with h5py.File(features, "w") as f:
        kp = f.create_group("sub/a.jpg").create_dataset(
            "keypoints", data=keypoints, chunks=(2, 2), compression="gzip", compression_opts=4, shuffle=True
        )
        kp.attrs["uncertainty"] = 0.5
        f.create_group("b.jpg").create_dataset("keypoints", data=keypoints)
    before = {name: keypoints.astype(np.float32) + np.float32(0.5) for name in ("sub/a.jpg", "b.jpg")}
    after = {
        **before,
        "sub/a.jpg": before["sub/a.jpg"] + np.array([[0.1, 0.05], [0.3, 0.7], [0, 0]], np.float32),
    }
    assert write_refined_features(features, tmp_path / "out.h5", before, after) == (2, 1)
    with h5py.File(tmp_path / "out.h5") as f:
        kp = f["sub/a.jpg/keypoints"]
        assert kp.dtype == np.float32 and kp.chunks == (2, 2) and kp.shuffle
        assert (kp.compression, kp.compression_opts) == ("gzip", 4) and dict(kp.attrs) == {"uncertainty": 0.5}
        np.testing.assert_array_equal(kp[()], after["sub/a.jpg"] - np.float32(0.5))
        assert f["b.jpg/keypoints"].dtype == np.float16  # nothing refined there: byte for byte the input


def test_min_match_score_filters(files):
    all_matches = sum(len(m) for *_, m in read_hloc(files.features, files.matches, files.pairs).pairs)
    strong = sum(
        len(m) for *_, m in read_hloc(files.features, files.matches, files.pairs, min_match_score=0.99).pairs
    )
    assert 0 < strong < all_matches


def copy_files(files, tmp_path):
    for p in (files.features, files.matches, files.pairs):
        shutil.copyfile(p, tmp_path / p.name)
    return tmp_path / files.features.name, tmp_path / files.matches.name, tmp_path / files.pairs.name


def test_missing_file_is_named(files, tmp_path):
    with pytest.raises(XRefineError, match=r"nope\.h5: features file not found"):
        read_hloc(tmp_path / "nope.h5", files.matches, files.pairs)
    with pytest.raises(XRefineError, match=r"nope\.txt: pairs file not found"):
        read_hloc(files.features, files.matches, tmp_path / "nope.txt")


def test_missing_image_group(files, tmp_path):
    features, matches, pairs = copy_files(files, tmp_path)
    with h5py.File(features, "r+") as f:
        del f[A]
    with pytest.raises(XRefineError, match=rf"features\.h5: no keypoints for image '{A}'"):
        read_hloc(features, matches, pairs)


def test_missing_pair_group(files, tmp_path):
    features, matches, pairs = copy_files(files, tmp_path)
    with h5py.File(matches, "r+") as f:
        del f[names_to_pair(A, B)]
    with pytest.raises(XRefineError, match=rf"matches\.h5: no group for the pair {A} {B}"):
        read_hloc(features, matches, pairs)


def test_keypoints_not_n_by_2(files, tmp_path):
    features, matches, pairs = copy_files(files, tmp_path)
    with h5py.File(features, "r+") as f:
        kp = f[A]["keypoints"][()]
        del f[A]["keypoints"]
        f[A].create_dataset("keypoints", data=np.c_[kp, kp[:, :1]])
    with pytest.raises(XRefineError, match=rf"features\.h5: {A}/keypoints is float32 of shape \(\d+, 3\)"):
        read_hloc(features, matches, pairs)
