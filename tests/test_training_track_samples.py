"""Training samples from photos (``xrefine-sfm train-samples``): labels against a render's exact truth, the cache
the trainer reads, resuming, and the errors users see."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from xrefine_sfm.cli import main as cli_main
from xrefine_sfm.synthetic import SceneGroundTruth
from xrefine_sfm.synthetic.generate import IMAGE_DIR
from xrefine_sfm.training import photo_sets
from xrefine_sfm.training.cache import build_cache, load_split, photo_set_shard, recorded_config
from xrefine_sfm.training.samples import KINDS, SampleSet


@pytest.fixture(scope="module")
def scene_cache(synthetic_scene_small: Path, tmp_path_factory) -> tuple[Path, Path, dict]:
    """The rendered scene's photos through train-samples, as a real set: (cache, shard, report)."""
    work = tmp_path_factory.mktemp("track_samples")
    (work / "photos" / "room").mkdir(parents=True)
    (work / "photos" / "room" / "images").symlink_to(synthetic_scene_small / IMAGE_DIR)
    gt = SceneGroundTruth.load(synthetic_scene_small)
    focal = gt.camera(gt.image_names[0]).fx
    report = photo_sets.main(work / "photos", work / "cache", focal=[f"room={focal}"], quiet=True)
    return work / "cache", photo_set_shard(work / "cache", "second", "room", "train"), report


def test_labels_are_far_closer_to_the_truth_than_the_detections(synthetic_scene_small: Path, scene_cache):
    _, shard, report = scene_cache
    assert report["sets"]["room"]["reconstruction"]["registered"] == 5
    samples = SampleSet.load(shard)
    pairs = json.loads(shard.with_suffix(".json").read_text())["pairs"]
    gt = SceneGroundTruth.load(synthetic_scene_small)
    folder = Path(IMAGE_DIR).name
    reference = samples.base1 + samples.offset1
    truth = np.full_like(reference, np.nan)
    for row, (name1, name2) in enumerate(pairs):  # ray casting of the rendered mesh with the true poses
        index = np.flatnonzero(samples.pair == row)
        truth[index] = gt.correspondences(f"{folder}/{name1}", reference[index], f"{folder}/{name2}")[0]
    detected = samples.kind == KINDS.index("real-detected")
    assert detected.sum() > 2000 and (samples.kind == KINDS.index("real-sift")).sum() > 2000
    label = np.linalg.norm(samples.base2 + samples.gt2_exact - truth, axis=1)[detected]
    detection = np.linalg.norm(samples.base2 + samples.offset2 - truth, axis=1)[detected]
    assert np.isfinite(label).mean() > 0.98
    label, detection = label[np.isfinite(label)], detection[np.isfinite(label)]
    assert np.median(label) < 0.5 * np.median(detection)
    assert np.percentile(label, 90) < 0.7 * np.percentile(detection, 90)
    assert np.median(label) < 0.12


def test_the_trainer_reads_the_cache_and_a_rerun_redoes_nothing(scene_cache, capsys):
    cache, shard, report = scene_cache
    config = recorded_config(cache, "second")
    assert list(config.photo_sets) == ["room"] and config.train_scenes == 0
    shards = build_cache(cache, "second", config)
    assert shards == {"train": [shard], "val": []}
    assert len(load_split(shards, "train")) == report["sets"]["room"]["samples"]["samples"]
    before = (
        shard.stat().st_mtime_ns,
        (cache / "reconstructions" / "room" / "model" / "points3D.bin").stat().st_mtime_ns,
    )
    again = photo_sets.main(
        cache.parent / "photos", cache, focal=[f"room={config.photo_sets['room']['sfm']['focal']}"]
    )
    assert again["sets"] == report["sets"]
    after = (
        shard.stat().st_mtime_ns,
        (cache / "reconstructions" / "room" / "model" / "points3D.bin").stat().st_mtime_ns,
    )
    assert after == before
    assert "| room | 5 / 5 |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--min-track-length", "4"], "the cache was made with other settings"),
        (["--fixed-focal", "room", "--focal", "room=500"], "set room was made with"),
    ],
)
def test_other_settings_on_an_existing_cache_are_refused(scene_cache, capsys, extra, message):
    cache, shard, _ = scene_cache
    before = shard.read_bytes()
    photos = str(cache.parent / "photos")
    code = cli_main(["train-samples", "--photos", photos, "--output", str(cache), *extra, "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith(f"xrefine-sfm train-samples: error: {cache / 'samples/second/config.json'}: ")
    assert message in err[0]
    assert shard.read_bytes() == before


def photo_folder(root: Path, name: str, count: int) -> Path:
    images = root / name / "images"
    images.mkdir(parents=True)
    for k in range(count):
        cv2.imwrite(str(images / f"{k}.png"), np.full((32, 48), 40 * k, np.uint8))
    return root


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--sets", "nosuch"], "no photo set nosuch (found: a, b)"),
        (["--focal", "nosuch=900"], "--focal nosuch=900: no photo set nosuch (sets: a, b)"),
        (["--focal", "a=wide"], "--focal a=wide: cannot read 'wide'"),
        (["--camera-model", "a=FISHEYE"], "camera model FISHEYE: expected one of"),
        (["--val-sets", "c"], "--val-sets: c not among the sets (a, b)"),
        (["--min-track-length", "1"], "--min-track-length 1: a track has at least 2 views"),
        (["--fixed-focal", "c"], "--fixed-focal: c not among the sets (a, b)"),
        (["--fixed-focal", "a"], "--fixed-focal: a set whose focal length is held fixed needs its --focal"),
    ],
)
def test_bad_options_fail_in_one_line_and_write_nothing(tmp_path: Path, capsys, extra, message):
    photos = photo_folder(photo_folder(tmp_path / "photos", "a", 2), "b", 3)
    code = cli_main(["train-samples", "--photos", str(photos), "--output", str(tmp_path / "out"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "out").exists()


def test_a_folder_without_photo_sets_is_refused(tmp_path: Path, capsys):
    (tmp_path / "empty").mkdir()
    code = cli_main(["train-samples", "--photos", str(tmp_path / "empty"), "--output", str(tmp_path / "out")])
    assert code == 2
    assert f"{tmp_path / 'empty'}: no photo sets (expected" in capsys.readouterr().err


def test_train_uses_the_photo_cache_for_training_and_its_held_out_set_for_validation(scene_cache, tmp_path):
    cache, shard, report = scene_cache
    held_out = tmp_path / "held_out"
    shutil.copytree(cache / "reconstructions", held_out / "reconstructions")  # reused: only samples are made
    focal = recorded_config(cache, "second").photo_sets["room"]["sfm"]["focal"]
    photo_sets.main(cache.parent / "photos", held_out, val_sets=["room"], focal=[str(focal)])
    val_shard = photo_set_shard(held_out, "second", "room", "val")
    assert val_shard.read_bytes() == shard.read_bytes()  # the same samples, in the validation split
    args = ["train", "--run-dir", str(tmp_path / "run"), "--cache-dir", str(tmp_path / "synthetic"),
            "--train-scenes", "0", "--val-scenes", "0", "--photo-pairs", "1", "--extra-cache", str(cache),
            "--val-cache", str(held_out), "--steps", "2", "--batch-size", "32", "--checkpoint-every", "2",
            "--val-samples", "1000", "--real-loss", "epipolar", "--quiet"]  # fmt: skip
    assert cli_main(args) == 0
    meta = json.loads((tmp_path / "run" / "best.json").read_text())["provenance"]
    assert meta["config"]["real_loss"] == "epipolar"
    extra = meta["data"]["extra_caches"][0]
    assert extra["train_samples"] == report["sets"]["room"]["samples"]["samples"]
    assert meta["data"]["val_cache"] == str(held_out) and meta["data"]["val_samples"] == 1000
    assert "pixel_after_median" in meta["validation"]


def test_two_view_samples_meet_at_corresponding_points(synthetic_scene_small: Path, scene_cache, tmp_path):
    cache, _, _ = scene_cache
    shutil.copytree(cache / "reconstructions", tmp_path / "reconstructions")  # reused: only samples are made
    focal = recorded_config(cache, "second").photo_sets["room"]["sfm"]["focal"]
    photo_sets.main(cache.parent / "photos", tmp_path, focal=[str(focal)], head="two-view")
    shard = photo_set_shard(tmp_path, "two-view", "room", "train")
    samples = SampleSet.load(shard)
    pairs = json.loads(shard.with_suffix(".json").read_text())["pairs"]
    gt = SceneGroundTruth.load(synthetic_scene_small)
    folder = Path(IMAGE_DIR).name
    target1, target2 = samples.base1 + samples.gt1, samples.base2 + samples.gt2
    truth = np.full_like(target1, np.nan)
    for row, (name1, name2) in enumerate(pairs):
        index = np.flatnonzero(samples.pair == row)
        truth[index] = gt.correspondences(f"{folder}/{name1}", target1[index], f"{folder}/{name2}")[0]
    error = np.linalg.norm(target2 - truth, axis=1)
    assert len(samples) > 4000 and np.isfinite(error).mean() > 0.98
    assert np.median(error[np.isfinite(error)]) < 0.12  # the two targets are one surface point
    assert np.abs(samples.gt1).max() > 0.1  # both keypoints move
