"""The training loop: it learns, it resumes exactly, it refuses to mix runs, and the CLI drives it."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from xrefine_sfm import XRefineError
from xrefine_sfm.network.model import XRefineNet
from xrefine_sfm.network.weights import load_weights
from xrefine_sfm.training.batches import gather
from xrefine_sfm.training.homography import view_pair_from_homographies
from xrefine_sfm.training.init import initialise
from xrefine_sfm.training.pairs import SampleCounts, build_samples
from xrefine_sfm.training.trainer import TrainConfig, lr_at, objective, train


@pytest.fixture(scope="module")
def tiny_set():
    """Samples of a strongly textured photo moved by a sub-pixel translation: quick to learn."""
    import cv2

    rng = np.random.default_rng(0)
    noise = rng.uniform(0, 255, (200, 260)).astype(np.float32)
    photo = np.clip(cv2.GaussianBlur(noise, (0, 0), 1.5) * 3 - 255, 0, 255).astype(np.uint8)
    shift = np.array([[1.0, 0, 2.3], [0, 1, -1.6], [0, 0, 1]])
    view = view_pair_from_homographies(photo, np.eye(3), shift, size=(192, 160))
    samples = build_samples(view, "second", rng, SampleCounts(random=200, sift=0, detected=0))
    assert len(samples) >= 128
    return samples


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # also makes the runs bit-reproducible
    yield
    torch.set_num_threads(threads)


def test_a_few_steps_reduce_the_loss(tiny_set, tmp_path):
    data = tiny_set.subset(np.arange(64))
    config = TrainConfig(
        steps=60,
        batch_size=64,
        lr=3e-3,
        warmup_steps=5,
        final_lr_fraction=1.0,
        checkpoint_every=1000,
        augment=False,
    )
    torch.manual_seed(config.seed)
    before_model = initialise(XRefineNet("small", "second"))  # the very start of train()
    batch = gather(data, np.arange(64))
    with torch.no_grad():
        before = objective(before_model, batch, config).item()
    state = train(config, data, data, tmp_path, quiet=True)
    trained = XRefineNet("small", "second")
    trained.load_state_dict(torch.load(tmp_path / "last.ckpt", weights_only=True)["model"])
    with torch.no_grad():
        after = objective(trained, batch, config).item()
    assert state.step == 60 and after < 0.5 * before
    rows = list(csv.DictReader((tmp_path / "curve.csv").open()))
    assert [int(r["step"]) for r in rows] == [0, 60] and (tmp_path / "curve.png").stat().st_size > 1000
    best = load_weights(tmp_path / "best.pt")
    assert best.head == "second" and best.metadata["provenance"]["step"] in (0, 60)


def test_resume_continues_exactly(tiny_set, tmp_path):
    config = TrainConfig(steps=6, batch_size=32, lr=1e-3, warmup_steps=2, checkpoint_every=3)
    train(config, tiny_set, tiny_set, tmp_path / "straight", quiet=True)
    train(config, tiny_set, tiny_set, tmp_path / "pieces", quiet=True, stop_after=3)
    halfway = torch.load(tmp_path / "pieces" / "last.ckpt", weights_only=True)
    assert halfway["step"] == 3
    train(config, tiny_set, tiny_set, tmp_path / "pieces", resume=True, quiet=True)
    a = torch.load(tmp_path / "straight" / "last.ckpt", weights_only=True)
    b = torch.load(tmp_path / "pieces" / "last.ckpt", weights_only=True)
    assert a["step"] == b["step"] == 6
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    for pa, pb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert torch.equal(pa["exp_avg_sq"], pb["exp_avg_sq"])
    assert a["rng_state"] == b["rng_state"]
    np.testing.assert_array_equal(
        [r["train_loss"] for r in a["history"]], [r["train_loss"] for r in b["history"]]
    )


def test_runs_are_not_mixed(tiny_set, tmp_path):
    config = TrainConfig(steps=2, batch_size=16, checkpoint_every=2)
    train(config, tiny_set, tiny_set, tmp_path, quiet=True)
    with pytest.raises(XRefineError, match=r"last\.ckpt: the run folder already holds a checkpoint"):
        train(config, tiny_set, tiny_set, tmp_path, quiet=True)
    with pytest.raises(XRefineError, match=r"cannot resume with different lr"):
        train(
            TrainConfig(steps=4, batch_size=16, checkpoint_every=2, lr=5e-4),
            tiny_set,
            tiny_set,
            tmp_path,
            resume=True,
            quiet=True,
        )
    with pytest.raises(XRefineError, match=r"last\.ckpt: no checkpoint to resume from"):
        train(config, tiny_set, tiny_set, tmp_path / "empty", resume=True, quiet=True)
    with pytest.raises(XRefineError, match=r"Sampson loss needs posed scenes"):
        train(TrainConfig(steps=1, loss="sampson"), tiny_set, tiny_set, tmp_path / "sampson", quiet=True)


def test_loss_eps_sets_the_charbonnier_knee(tiny_set):
    """The two-view objective is the mean Charbonnier distance of both keypoints at the configured eps."""
    batch = gather(tiny_set, np.arange(32))
    torch.manual_seed(0)
    model = initialise(XRefineNet("small", "two-view"))
    with torch.no_grad():
        d1, d2 = model(batch["patch1"], batch["patch2"])
        dist1 = torch.linalg.vector_norm(d1 - batch["gt1"], dim=-1)
        dist2 = torch.linalg.vector_norm(d2 - batch["gt2"], dim=-1)
        for eps in (0.25, 1.0):
            charbonnier = [(torch.sqrt(d**2 + eps**2) - eps).mean() for d in (dist1, dist2)]
            expected = 0.5 * (charbonnier[0] + charbonnier[1])
            got = objective(model, batch, TrainConfig(head="two-view", loss_eps=eps)).item()
            assert got == pytest.approx(expected.item(), rel=1e-5)
    with pytest.raises(XRefineError, match=r"--loss-eps 0.0: must be positive"):
        TrainConfig(loss_eps=0.0).validate()


def test_resume_of_a_checkpoint_older_than_a_setting(tiny_set, tmp_path):
    """A checkpoint written before ``loss_eps`` existed resumes with the default and refuses another value."""
    config = TrainConfig(steps=4, batch_size=16, checkpoint_every=2)
    train(config, tiny_set, tiny_set, tmp_path, quiet=True, stop_after=2)
    ckpt = torch.load(tmp_path / "last.ckpt", weights_only=True)
    del ckpt["config"]["loss_eps"]
    torch.save(ckpt, tmp_path / "last.ckpt")
    with pytest.raises(
        XRefineError, match=r"cannot resume with different loss_eps \(checkpoint has loss_eps=0.25\)"
    ):
        train(
            TrainConfig(**{**config.__dict__, "loss_eps": 1.0}),
            tiny_set,
            tiny_set,
            tmp_path,
            resume=True,
            quiet=True,
        )
    assert train(config, tiny_set, tiny_set, tmp_path, resume=True, quiet=True).step == 4


def test_resampled_references_swap_patch_and_target_together(tiny_set):
    from xrefine_sfm.training.batches import training_batch

    index = np.arange(64)
    plain = gather(tiny_set, index)
    everything = training_batch(
        tiny_set, index, np.random.default_rng(0), dihedral=False, jitter=False, resampled=1.0
    )
    assert torch.equal(everything["patch1"], plain["patch1_exact"])
    assert torch.equal(everything["gt2"], plain["gt2_exact"])
    assert not torch.equal(plain["patch1"], plain["patch1_exact"])  # the references are sub-pixel
    half = training_batch(
        tiny_set, index, np.random.default_rng(0), dihedral=False, jitter=False, resampled=0.5
    )
    swapped = (half["patch1"] == plain["patch1_exact"]).flatten(1).all(1)
    assert 10 < swapped.sum() < 54
    assert torch.equal(half["gt2"][swapped], plain["gt2_exact"][swapped])
    assert torch.equal(half["gt2"][~swapped], plain["gt2"][~swapped])
    # Without resampling the batch draws nothing extra: earlier runs resume exactly as before.
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    training_batch(tiny_set, index, rng_a, dihedral=True, jitter=True)
    training_batch(tiny_set, index, rng_b, dihedral=True, jitter=True, resampled=0.0)
    assert rng_a.bit_generator.state == rng_b.bit_generator.state
    with pytest.raises(XRefineError, match="only for the second-only head"):
        TrainConfig(head="two-view", resampled_references=0.5).validate()
    with pytest.raises(XRefineError, match="must be between 0 and 1"):
        TrainConfig(resampled_references=1.5).validate()


def test_validation_reports_the_resampled_reference_row(tiny_set):
    from xrefine_sfm.training.samples import KINDS
    from xrefine_sfm.training.validation import summarise

    detected = tiny_set.subset(np.arange(64))
    detected.kind[:] = KINDS.index("photo-detected")
    torch.manual_seed(0)
    metrics = summarise(initialise(XRefineNet("small", "second")), detected)
    assert {"resampled_after_median", "resampled_after_p90", "sift_after_median"} <= metrics.keys()
    assert metrics["resampled_after_median"] != metrics["sift_after_median"]
    two_view = summarise(initialise(XRefineNet("small", "two-view")), detected)
    assert "resampled_after_median" not in two_view


def test_init_weights_start_a_new_cycle_from_our_weights(tiny_set, tmp_path):
    """Step 0 of a run seeded with the shipped weights is those weights; training then moves on from them."""
    config = TrainConfig(
        steps=3,
        batch_size=16,
        checkpoint_every=1000,
        lr=1e-4,
        warmup_steps=1,
        init_weights="xrefine_small_second",
    )
    first = train(
        TrainConfig(**{**config.__dict__, "steps": 1}), tiny_set, tiny_set, tmp_path / "a", quiet=True
    )
    shipped = load_weights("xrefine_small_second")
    trained = XRefineNet("small", "second")
    trained.load_state_dict(torch.load(tmp_path / "a" / "last.ckpt", weights_only=True)["model"])
    change = max((a - b).abs().max().item() for a, b in zip(trained.parameters(), shipped.parameters()))
    assert first.step == 1 and 0 < change < 1e-3  # one small Adam step away from the shipped weights


def test_init_weights_may_come_from_the_other_head(tiny_set, tmp_path):
    """A two-view run can start from the second-only weights (same parameters); another variant is refused."""
    config = TrainConfig(
        head="two-view",
        steps=1,
        batch_size=16,
        checkpoint_every=1000,
        lr=1e-4,
        warmup_steps=1,
        init_weights="xrefine_small_second",
    )
    train(config, tiny_set, tiny_set, tmp_path / "a", quiet=True)
    step0 = load_weights(tmp_path / "a" / "snapshots" / "step_000000.pt")
    second = load_weights("xrefine_small_second")
    assert step0.head == "two-view"
    assert all(torch.equal(a, b) for a, b in zip(step0.parameters(), second.parameters()))
    large = TrainConfig(**{**config.__dict__, "variant": "large"})
    with pytest.raises(XRefineError, match="is a small network; this run trains a large one"):
        train(large, tiny_set, tiny_set, tmp_path / "b", quiet=True)


@pytest.mark.parity
def test_official_weights_cannot_seed_ours(official_weights, tiny_set, tmp_path):
    config = TrainConfig(steps=1, batch_size=16, init_weights=str(official_weights["small_aos"]))
    with pytest.raises(XRefineError, match=r"official XRefine weights \(AGPL-3.0\) cannot seed our weights"):
        train(config, tiny_set, tiny_set, tmp_path, quiet=True)


def test_learning_rate_schedule():
    config = TrainConfig(steps=1100, lr=1e-3, warmup_steps=100, final_lr_fraction=0.1)
    assert lr_at(0, config) == pytest.approx(1e-5)
    assert lr_at(99, config) == pytest.approx(1e-3)
    assert lr_at(600, config) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))  # half way through the cosine
    assert lr_at(1100, config) == pytest.approx(1e-4)
    constant = TrainConfig(steps=10, lr=1e-4, warmup_steps=0, final_lr_fraction=1.0)
    assert all(lr_at(s, constant) == pytest.approx(1e-4) for s in range(10))


@pytest.mark.slow
def test_cli_trains_two_view_on_a_rendered_cache(tmp_path):
    from xrefine_sfm.cli import main

    def args(steps: int, train_images: int = 2, *extra: str) -> list[str]:
        return [
            "train",
            "--head",
            "two-view",
            "--run-dir",
            str(tmp_path / "run"),
            "--cache-dir",
            str(tmp_path / "cache"),
            "--train-scenes",
            "1",
            "--val-scenes",
            "1",
            "--train-images",
            str(train_images),
            "--val-images",
            "2",
            "--photo-pairs",
            "2",
            "--steps",
            str(steps),
            "--batch-size",
            "64",
            "--checkpoint-every",
            "2",
            "--quiet",
            *extra,
        ]

    assert main(args(4)) == 0
    meta = json.loads((tmp_path / "run" / "best.json").read_text())
    assert meta["head"] == "two-view" and meta["provenance"]["data"]["cache"]["train_scenes"] == 1
    assert "pixel_after_median" in meta["provenance"]["validation"]
    shards = sorted(p.name for p in (tmp_path / "cache" / "samples" / "two-view" / "train").iterdir())
    assert shards == ["indoor_1000_640.npz", "photos_000.npz"]
    assert main(args(8, 2, "--resume")) == 0  # extending a run: resume may change --steps
    assert torch.load(tmp_path / "run" / "last.ckpt", weights_only=True)["step"] == 8
    assert len(list((tmp_path / "run" / "snapshots").glob("step_*.pt"))) == 5  # steps 0, 2, 4, 6, 8
    # Other cache settings in the same folder are refused rather than mixed (exit status 2, one-line error).
    assert main(args(8, 3, "--resume")) == 2
    config_path = tmp_path / "cache" / "samples" / "two-view" / "config.json"
    old = {k: v for k, v in json.loads(config_path.read_text()).items() if k != "shard_format"}
    config_path.write_text(json.dumps(old))  # as written before shards held the resampled reference patch
    with pytest.raises(
        XRefineError,
        match=r"config.json: the cache's shards are of an older format \(1, this "
        r"version writes 2\); delete .*two-view to rebuild",
    ):
        from xrefine_sfm.training.cache import CacheConfig, check_config

        check_config(tmp_path / "cache", "two-view", CacheConfig())


@pytest.mark.renders  # builds a training cache from a rendered scene
def test_extra_caches_join_the_training_samples_under_their_own_settings(tmp_path):
    from xrefine_sfm.cli import main
    from xrefine_sfm.training.cache import CacheConfig, build_cache, load_split
    from xrefine_sfm.training.pairs import MemberRule

    small = dict(train_scenes=1, val_scenes=1, train_images=2, val_images=2, photo_pairs=2)
    main_shards = build_cache(tmp_path / "main", "second", CacheConfig(**small))
    (tmp_path / "wide").mkdir()
    (tmp_path / "wide" / "scenes").symlink_to(tmp_path / "main" / "scenes")  # same renders, other members
    wide = CacheConfig(**small, members=MemberRule(radius=8.0, noise=3.0))
    wide_shards = build_cache(tmp_path / "wide", "second", wide)
    wide_shards["train"][-1].unlink()  # an interrupted build: completed under the recorded settings
    counts = [
        len(load_split(main_shards, "train")),
        len(load_split(build_cache(tmp_path / "wide", "second", wide), "train")),
    ]
    wide_shards["train"][-1].unlink()

    def args(run: str, *extra: str) -> list[str]:
        return [
            "train",
            "--run-dir",
            str(tmp_path / run),
            "--cache-dir",
            str(tmp_path / "main"),
            "--train-scenes",
            "1",
            "--val-scenes",
            "1",
            "--train-images",
            "2",
            "--val-images",
            "2",
            "--photo-pairs",
            "2",
            "--steps",
            "2",
            "--batch-size",
            "32",
            "--checkpoint-every",
            "2",
            "--quiet",
            *extra,
        ]

    assert main(args("run", "--extra-cache", str(tmp_path / "wide"))) == 0
    data = json.loads((tmp_path / "run" / "best.json").read_text())["provenance"]["data"]
    assert data["train_samples"] == sum(counts) and data["val_samples"] == len(load_split(main_shards, "val"))
    (extra,) = data["extra_caches"]
    assert extra["train_samples"] == counts[1] and extra["cache"] == wide.todict()
    assert wide_shards["train"][-1].exists()
    assert main(args("share", "--extra-cache", str(tmp_path / "wide"), "--extra-share", "0.25")) == 0
    data = json.loads((tmp_path / "share" / "best.json").read_text())["provenance"]["data"]
    assert data["extra_samples_used"] == round(counts[0] / 3) and data["extra_share"] == 0.25
    assert data["train_samples"] == counts[0] + round(counts[0] / 3)
    assert main(args("other", "--extra-cache", str(tmp_path / "wide"), "--extra-share", "1")) == 2
    assert main(args("other", "--extra-cache", str(tmp_path / "missing"))) == 2  # never built: refused
    assert main(args("other", "--extra-cache", str(tmp_path / "main"))) == 2  # the main cache twice
    assert not (tmp_path / "other" / "last.ckpt").exists()


def test_extra_share_draws_the_extra_samples_down_to_their_share(tiny_set):
    from xrefine_sfm.training.samples import mix

    base = tiny_set.subset(np.arange(60))
    extras = [tiny_set.subset(np.arange(60, 100)), tiny_set.subset(np.arange(100, len(tiny_set)))]
    mixed = mix(base, extras, 0.2)
    assert len(mixed) == 60 + 15  # 15 / 75 = 0.2
    np.testing.assert_array_equal(mixed.patch2[:60], base.patch2)  # the base set whole, first
    pool = np.concatenate([e.base1 for e in extras])  # random keypoints: a sample's identity
    assert len(np.unique(pool, axis=0)) == len(pool)
    drawn = mixed.base1[60:]
    assert all(np.any(np.all(pool == row, axis=1)) for row in drawn)  # drawn from the extras
    assert len(np.unique(drawn, axis=0)) == 15  # without repeats
    np.testing.assert_array_equal(mix(base, extras, 0.2).base1, mixed.base1)  # seeded
    assert not np.array_equal(mix(base, extras, 0.2, seed=1).base1, mixed.base1)
    assert len(mix(base, extras, 0.9)) == len(tiny_set)  # more than the extras hold: all of them
    assert len(mix(base, extras, None)) == len(tiny_set)
    assert len(mix(base, extras, 0.0)) == 60
    with pytest.raises(XRefineError, match=r"extra share must be in \[0, 1\), got 1.0"):
        mix(base, extras, 1.0)


@pytest.mark.parametrize("key, other", [("noise", {"noise": 2.0}), ("detector", {"detector": "xfeat"})])
def test_caches_built_before_a_member_setting_still_load(tmp_path, key, other):
    """A config.json without members.noise (members.detector) was built with the paper's 1.5 px (with SIFT):
    accepted as that, refused otherwise."""
    from xrefine_sfm.training.cache import CacheConfig, check_config
    from xrefine_sfm.training.pairs import MemberRule

    path = tmp_path / "samples" / "second" / "config.json"
    path.parent.mkdir(parents=True)
    recorded = CacheConfig().todict()
    del recorded["members"][key]
    path.write_text(json.dumps(recorded))
    check_config(tmp_path, "second", CacheConfig())
    with pytest.raises(XRefineError, match="the cache was built with other settings"):
        check_config(tmp_path, "second", CacheConfig(members=MemberRule(**other)))


def test_bf16_objective_matches_float32(tiny_set):
    torch.manual_seed(0)
    model = initialise(XRefineNet("small", "two-view"))
    batch = gather(tiny_set, np.arange(128))
    fp32 = objective(model, batch, TrainConfig(head="two-view"))
    bf16 = objective(model, batch, TrainConfig(head="two-view", bf16=True))
    assert bf16.dtype == torch.float32 and abs(bf16.item() - fp32.item()) < 0.02 * fp32.item()


def test_sampson_training_runs_on_posed_scene_samples(synthetic_scene_small, tmp_path):
    from xrefine_sfm.synthetic import SceneGroundTruth
    from xrefine_sfm.training.scenes import overlapping_pairs, scene_view_pair

    gt = SceneGroundTruth.load(synthetic_scene_small)
    src, dst, _ = overlapping_pairs(gt)[0]
    samples = build_samples(
        scene_view_pair(gt, src, dst, {}, {}),
        "two-view",
        np.random.default_rng(0),
        SampleCounts(random=200, sift=100, detected=100),
    )
    config = TrainConfig(head="two-view", loss="sampson", steps=4, batch_size=64, checkpoint_every=2)
    state = train(config, samples, samples, tmp_path, quiet=True)
    losses = [row["train_loss"] for row in state.history[1:]]
    assert len(losses) == 2 and all(0.0 < v <= 1.0 for v in losses)  # truncated per match at 1


def test_device_is_checked_before_any_work(tmp_path, capsys):
    from xrefine_sfm.cli import main

    def train_on(device: str) -> int:
        return main(
            [
                "train",
                "--run-dir",
                str(tmp_path / "run"),
                "--cache-dir",
                str(tmp_path / "cache"),
                "--device",
                device,
                "--quiet",
            ]
        )

    assert train_on("gpu") == 2
    assert "--device 'gpu': use cpu, cuda, cuda:N or auto" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert train_on("cuda") == 2
        assert "--device cuda was asked for but torch sees no CUDA device" in capsys.readouterr().err
    assert not (tmp_path / "cache").exists() and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_parallel_cache_build_writes_the_shards_one_process_writes(tmp_path):
    from xrefine_sfm.training.cache import CacheConfig, build_cache
    from xrefine_sfm.training.samples import PER_SAMPLE, SampleSet

    config = CacheConfig(train_scenes=1, val_scenes=1, train_images=2, val_images=2, photo_pairs=60)
    serial = build_cache(tmp_path / "serial", "second", config)
    (tmp_path / "parallel").mkdir()
    (tmp_path / "parallel" / "scenes").symlink_to(
        tmp_path / "serial" / "scenes"
    )  # same renders, built shards anew
    parallel = build_cache(tmp_path / "parallel", "second", config, workers=2)
    assert [p.name for p in parallel["train"]] == ["indoor_1000_640.npz", "photos_000.npz", "photos_001.npz"]
    for split in ("train", "val"):
        for a, b in zip(serial[split], parallel[split], strict=True):
            first, second = SampleSet.load(a), SampleSet.load(b)
            assert len(first) > 0
            for name in (*PER_SAMPLE, "essential"):
                np.testing.assert_array_equal(
                    getattr(first, name), getattr(second, name), err_msg=f"{b}: {name}"
                )


def test_far_detections_weight_repeats_only_far_detected_members(tiny_set):
    from dataclasses import replace

    from xrefine_sfm.training.samples import KINDS
    from xrefine_sfm.training.trainer import training_indices

    kind = np.full(len(tiny_set), KINDS.index("scene-random"), dtype=tiny_set.kind.dtype)
    kind[:10] = KINDS.index("scene-detected")
    gt2 = np.zeros_like(tiny_set.gt2)
    gt2[:5] = (2.5, 1.0)  # detected, 2.7 px off: far
    gt2[5:10] = (1.2, 1.2)  # detected, 1.7 px off: near
    gt2[10:15] = (3.0, 0.0)  # far, but random samples are not detections
    samples = replace(tiny_set, kind=kind, gt2=gt2)
    index = training_indices(samples, TrainConfig(far_detections_weight=4))
    counts = np.bincount(index, minlength=len(samples))
    assert len(index) == len(samples) + 5 * 3
    assert (counts[:5] == 4).all() and (counts[5:] == 1).all()
    assert (training_indices(samples, TrainConfig()) == np.arange(len(samples))).all()
    with pytest.raises(XRefineError, match="--far-detections-weight 0"):
        TrainConfig(far_detections_weight=0).validate()
    # real-photo detections get their own weight; without one they take the synthetic weight
    samples.kind[:2] = KINDS.index("real-detected")
    samples.kind[5:7] = KINDS.index("real-detected")
    counts = np.bincount(
        training_indices(samples, TrainConfig(far_detections_weight=5, real_far_detections_weight=2)),
        minlength=len(samples),
    )
    assert (counts[:2] == 2).all() and (counts[2:5] == 5).all() and (counts[5:] == 1).all()
    same = np.bincount(
        training_indices(samples, TrainConfig(far_detections_weight=4)), minlength=len(samples)
    )
    assert (same[:5] == 4).all() and (same[5:] == 1).all()
    with pytest.raises(XRefineError, match="--real-far-detections-weight 0"):
        TrainConfig(real_far_detections_weight=0).validate()
