"""``xrefine-sfm train --real-max-rotation DEG``: only the real-photo samples whose views are turned at most DEG.

The samples are made the way ``xrefine-sfm train-samples`` makes them (``tracks.pair_view`` + ``build_samples``)
from two pinhole cameras we place ourselves: the second is the first turned about its optical axis, looking at
a plane, so its image is the first image turned by that angle about the principal point.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.training.cache import CacheConfig, check_config, photo_set_shard
from xrefine_sfm.training.homography import load_photo, view_pair_from_homographies
from xrefine_sfm.training.pairs import SampleCounts, build_samples
from xrefine_sfm.training.samples import (
    KINDS,
    REAL_KINDS,
    SampleSet,
    in_plane_rotation_deg,
    without_turned_real,
)
from xrefine_sfm.training.tracks import View, pair_view

WIDTH, HEIGHT, FOCAL = 400, 300, 350.0
COUNTS = SampleCounts(random=0, sift=128, detected=256)  # as train-samples draws them


def turned_about_the_axis(angle_deg: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def real_samples(angle_deg: float, seed: int) -> SampleSet:
    """Samples of a camera pair whose second camera is the first turned ``angle_deg`` about its optical axis
    (and 5 % nearer the plane, so that the pair has a pose), through the real-photo sample path."""
    camera = pycolmap.Camera(
        model="PINHOLE", width=WIDTH, height=HEIGHT, params=[FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2]
    )
    K = camera.calibration_matrix()
    # x_cam2 = R x_cam1 + t; the plane z = 4 of camera 1 is at z = 3.8 in camera 2
    R, t = turned_about_the_axis(angle_deg), np.array([0.0, 0.0, -0.2])
    homography = K @ (R + np.outer(t, [0.0, 0.0, 1.0 / 4.0])) @ np.linalg.inv(K)  # COLMAP pixels, 1 -> 2
    shift = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])  # cv2 pixel centres are at integers
    gray1 = cv2.resize(load_photo("astronaut"), (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
    gray2 = cv2.warpPerspective(gray1, np.linalg.inv(shift) @ homography @ shift, (WIDTH, HEIGHT))
    rng = np.random.default_rng(seed)
    keypoints1 = rng.uniform([40, 40], [WIDTH - 40, HEIGHT - 40], (400, 2))
    mapped = np.column_stack([keypoints1, np.ones(len(keypoints1))]) @ homography.T
    keypoints2 = mapped[:, :2] / mapped[:, 2:]
    inside = ((keypoints2 > 20) & (keypoints2 < [WIDTH - 20, HEIGHT - 20])).all(axis=1)
    view1 = View("1.png", camera, np.eye(3), np.zeros(3), gray1)
    view2 = View("2.png", camera, R, t, gray2)
    depths = np.full(inside.sum(), 4.0)
    view = pair_view(view1, view2, keypoints1[inside], keypoints2[inside], depths, depths - 0.2)
    return build_samples(view, "second", rng, COUNTS)


def synthetic_samples(angle_deg: float) -> SampleSet:
    """Photo-warp samples (kind photo-*) of two views turned ``angle_deg`` against each other."""
    a = np.radians(angle_deg)
    rotate = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    to_centre = np.array([[1.0, 0, -200], [0, 1, -150], [0, 0, 1]])
    H2 = np.linalg.inv(to_centre) @ rotate @ to_centre
    photo = cv2.resize(load_photo("astronaut"), (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
    view = view_pair_from_homographies(photo, np.eye(3), H2, (WIDTH, HEIGHT))
    return build_samples(view, "second", np.random.default_rng(3), SampleCounts(random=128))


def real_cache(folder: Path, sets: dict[str, tuple[str, SampleSet]]) -> Path:
    """A cache as ``xrefine-sfm train-samples`` leaves it: its config and one shard per photo set."""
    photo_sets = {name: {"split": split, "sfm": {}} for name, (split, _) in sets.items()}
    check_config(
        folder, "second", CacheConfig(train_scenes=0, val_scenes=0, photo_pairs=0, photo_sets=photo_sets)
    )
    for name, (split, samples) in sets.items():
        path = photo_set_shard(folder, "second", name, split)
        path.parent.mkdir(parents=True, exist_ok=True)
        samples.save(path)
    return folder


def is_real(samples: SampleSet) -> np.ndarray:
    return np.isin(samples.kind, [KINDS.index(k) for k in REAL_KINDS])


@pytest.mark.parametrize("angle", [10.0, 40.0])
def test_the_samples_rotation_is_the_cameras_turn(angle):
    samples = real_samples(angle, seed=0)
    assert len(samples) > 300 and is_real(samples).all()
    rotation = in_plane_rotation_deg(samples.jacobian.astype(np.float64))
    assert np.abs(rotation - angle).max() < 0.5


def test_only_real_samples_of_turned_views_are_dropped():
    upright, turned, warped = real_samples(10.0, seed=1), real_samples(40.0, seed=2), synthetic_samples(40.0)
    assert not is_real(warped).any() and len(warped) > 100
    joined = SampleSet.concatenate([upright, turned, warped])
    kept = without_turned_real(joined, 20.0)
    assert len(kept) == len(upright) + len(warped)
    np.testing.assert_array_equal(kept.base2, np.concatenate([upright.base2, warped.base2]))
    assert len(without_turned_real(joined, 45.0)) == len(joined)
    assert len(without_turned_real(joined, 5.0)) == len(warped)


def test_train_draws_the_extra_share_from_upright_real_samples_only(tmp_path):
    """A real-photo cache with views turned 10 and 40 deg: at most 20 deg, only the 10-deg samples train."""
    upright, turned = real_samples(10.0, seed=1), real_samples(40.0, seed=2)
    cache = real_cache(tmp_path / "real", {"upright": ("train", upright), "turned": ("train", turned),
                                           "held_out": ("val", upright)})  # fmt: skip

    def train(run: str, *extra: str) -> int:
        return cli_main(["train", "--run-dir", str(tmp_path / run), "--cache-dir", str(tmp_path / "synthetic"),
                         "--train-scenes", "0", "--val-scenes", "0", "--photo-pairs", "1",
                         "--extra-cache", str(cache), "--val-cache", str(cache), "--steps", "1",
                         "--batch-size", "16", "--checkpoint-every", "1", "--quiet", *extra])  # fmt: skip

    assert train("all") == 0 and train("upright", "--real-max-rotation", "20") == 0
    used = {
        run: json.loads((tmp_path / run / "best.json").read_text())["provenance"]["data"]
        for run in ("all", "upright")
    }
    assert used["all"]["extra_samples_used"] == len(upright) + len(turned)
    assert used["upright"]["extra_samples_used"] == len(upright)
    assert used["upright"]["real_max_rotation"] == 20.0 and used["all"]["real_max_rotation"] is None


@pytest.mark.parametrize(
    "value, message",
    [
        ("-1", "--real-max-rotation -1.0: give degrees in [0, 180]"),
        ("200", "--real-max-rotation 200.0: give degrees in [0, 180]"),
    ],
)
def test_bad_rotation_limits_fail_in_one_line(tmp_path, capsys, value, message):
    code = cli_main(["train", "--run-dir", str(tmp_path / "run"), "--cache-dir", str(tmp_path / "cache"),
                     "--real-max-rotation", value])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "cache").exists() and not (tmp_path / "run").exists()


def test_a_limit_that_keeps_no_real_sample_is_refused(tmp_path, capsys):
    cache = real_cache(tmp_path / "real", {"turned": ("train", real_samples(40.0, seed=2))})
    code = cli_main(["train", "--run-dir", str(tmp_path / "run"), "--cache-dir", str(tmp_path / "synthetic"),
                     "--train-scenes", "0", "--val-scenes", "0", "--photo-pairs", "1", "--extra-cache",
                     str(cache), "--real-max-rotation", "15", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert (
        "--real-max-rotation 15: none of the" in err[0]
        and "real samples has views turned that little" in err[0]
    )
    assert not (tmp_path / "run").exists()


def test_a_limit_without_real_samples_is_refused(tmp_path, capsys):
    cache = real_cache(tmp_path / "warps", {"warped": ("train", synthetic_samples(40.0))})
    code = cli_main(["train", "--run-dir", str(tmp_path / "run"), "--cache-dir", str(tmp_path / "synthetic"),
                     "--train-scenes", "0", "--val-scenes", "0", "--photo-pairs", "1", "--extra-cache",
                     str(cache), "--real-max-rotation", "15", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "--real-max-rotation: the --extra-cache samples hold none from real photos" in err[0]
