"""Building the training cache: render scenes, cut patch pairs with exact targets, write shards.

Layout under the cache folder (outside the repository):
  scenes/<preset>_<seed>_<width>/           rendered scenes (ETH3D layout), shared by both heads
  samples/<head>/config.json               what the shards were built with
  samples/<head>/<split>/<name>.npz        one shard per scene, per batch of photo warps and of layered warps
A cache of real photos (``photo_sets``, made by ``xrefine-sfm train-samples``) holds one shard per photo set,
``real_<set>.npz``, in the split the set was given to, and its reconstructions under ``reconstructions/``.
Each shard is written atomically and skipped when present, so an interrupted build resumes where it stopped.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import XRefineError, logger
from ..synthetic import SceneGroundTruth
from .homography import random_photo_pair
from .keypoints import NOISE_SIGMA
from .layers import random_layered_pair
from .pairs import MemberRule, SampleCounts, build_samples
from .samples import SampleSet, load_shards
from .scenes import SceneSpec, overlapping_pairs, render_scenes, scene_view_pair, split_specs
from .tracks import TrackRule

PAIRS_PER_WARP_SHARD = 50
HEAD_INDEX = {"second": 0, "two-view": 1}
# Settings added after caches had been built without them: (section, key) -> the value those builds used
# (section None: a top-level setting).
LATER_SETTINGS = {
    ("members", "noise"): NOISE_SIGMA,
    ("members", "detector"): "sift",
    (None, "layered_pairs"): 0,
    (None, "photo_sets"): {},
    (None, "tracks"): None,
}


@dataclass(frozen=True)
class CacheConfig:
    """Everything the cached samples depend on (recorded next to them)."""

    train_scenes: int = 20
    val_scenes: int = 4
    train_images: int = 8
    val_images: int = 6
    photo_pairs: int = 300  # training only: validation is on held-out rendered scenes
    layered_pairs: int = 0  # photo warps with occluders in front (layers.py), training only
    counts: SampleCounts = field(default_factory=SampleCounts)
    # members of detected samples (second-only and two-view v1-v3 used MemberRule("nearest", 2.5))
    members: MemberRule = field(default_factory=MemberRule)
    seed: int = 0
    # Real photo sets (``photo_sets.py``): set name -> {"split": "train" or "val", "sfm": its SfmOptions}; their
    # shards are written by ``xrefine-sfm train-samples``, labelled by the tracks that pass ``tracks``.
    photo_sets: dict = field(default_factory=dict)
    tracks: TrackRule | None = None
    # What a shard holds: 2 added the bilinearly resampled reference patch (``patch1_exact``).
    shard_format: int = 2

    def todict(self) -> dict:
        """As config.json holds it (JSON types), so that a recorded config compares equal."""
        return json.loads(json.dumps(asdict(self)))


def photo_set_shard(cache_dir: Path, head: str, name: str, split: str) -> Path:
    return shard_dir(cache_dir, head, split) / f"real_{name}.npz"


def shard_dir(cache_dir: Path, head: str, split: str) -> Path:
    return cache_dir / "samples" / head / split


def with_later_settings(recorded: dict) -> dict:
    """A recorded config.json with the settings added since filled in as the older builds had them."""
    for (section, key), value in LATER_SETTINGS.items():
        if section is None:
            recorded.setdefault(key, value)
        elif section in recorded:
            recorded[section].setdefault(key, value)
    return recorded


def check_config(cache_dir: Path, head: str, config: CacheConfig) -> None:
    """Refuse to mix shards built with different settings."""
    path = cache_dir / "samples" / head / "config.json"
    if path.exists():
        recorded = with_later_settings(json.loads(path.read_text()))
        if recorded.get("shard_format", 1) != config.shard_format:
            raise XRefineError(
                f"{path}: the cache's shards are of an older format ({recorded.get('shard_format', 1)}, "
                f"this version writes {config.shard_format}); delete {path.parent} to rebuild them "
                "(the rendered scenes are reused)"
            )
        if recorded != config.todict():
            raise XRefineError(
                f"{path}: the cache was built with other settings ({recorded}); "
                "use another --cache-dir or the same settings"
            )
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(config.todict(), indent=1) + "\n")


def scene_shard(scene_dir: Path, head: str, rng: np.random.Generator, config: CacheConfig) -> SampleSet:
    """Samples of every overlapping ordered pair of one scene."""
    gt = SceneGroundTruth.load(scene_dir)
    grays: dict[str, np.ndarray] = {}
    detections: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    sets = [
        build_samples(
            scene_view_pair(gt, src, dst, grays, detections, config.members.detector),
            head,
            rng,
            config.counts,
            config.members,
        )
        for src, dst, _ in overlapping_pairs(gt)
    ]
    return SampleSet.concatenate(sets)


# The warped pairs: shard name prefix -> how a pair is drawn, and the generator offset of its batches.
WARPS = {"photos": (random_photo_pair, 10**6), "layers": (random_layered_pair, 2 * 10**6)}


def warp_shard(
    kind: str, head: str, rng: np.random.Generator, num_pairs: int, config: CacheConfig
) -> SampleSet:
    draw = WARPS[kind][0]
    return SampleSet.concatenate(
        [
            build_samples(
                draw(rng, detector=config.members.detector),
                head,
                rng,
                config.counts,
                config.members,
            )
            for _ in range(num_pairs)
        ]
    )


def _scene_task(cache_dir: Path, head: str, config: CacheConfig, spec: SceneSpec, path: Path) -> int:
    (scene_dir,) = render_scenes(cache_dir / "scenes", [spec])
    rng = np.random.default_rng([config.seed, HEAD_INDEX[head], spec.seed])
    samples = scene_shard(scene_dir, head, rng, config)
    samples.save(path)
    return len(samples)


def _warp_task(kind: str, head: str, config: CacheConfig, k: int, path: Path) -> int:
    rng = np.random.default_rng([config.seed, HEAD_INDEX[head], WARPS[kind][1] + k])
    total = config.photo_pairs if kind == "photos" else config.layered_pairs
    samples = warp_shard(kind, head, rng, min(PAIRS_PER_WARP_SHARD, total - k * PAIRS_PER_WARP_SHARD), config)
    samples.save(path)
    return len(samples)


def _colmap_log_level() -> int:
    import cv2  # noqa: F401  (before pycolmap, always)
    import pycolmap

    return int(pycolmap.logging.minloglevel)


def _child_logging(min_log_level: int) -> None:
    """Workers log COLMAP as quietly as the parent (the CLI hides its per-image INFO lines)."""
    import cv2  # noqa: F401  (before pycolmap, always)
    import pycolmap

    pycolmap.logging.minloglevel = min_log_level


def build_cache(
    cache_dir: Path, head: str, config: CacheConfig = CacheConfig(), quiet: bool = True, workers: int = 1
) -> dict[str, list[Path]]:
    """Make (or complete) the cache for ``head``; returns the shard files per split.

    Every shard draws from its own generator (seeded by the cache seed, the head and the scene seed or photo
    batch), so ``workers`` processes build exactly the shards one process would, in any order.
    """
    cache_dir = Path(cache_dir)
    check_config(cache_dir, head, config)
    shards: dict[str, list[Path]] = {"train": [], "val": []}
    tasks = []  # (function, arguments) of every missing shard
    specs = {
        "train": split_specs("train", config.train_scenes, config.train_images),
        "val": split_specs("val", config.val_scenes, config.val_images),
    }
    for split, split_scenes in specs.items():
        out = shard_dir(cache_dir, head, split)
        out.mkdir(parents=True, exist_ok=True)
        for spec in split_scenes:
            path = out / f"{spec.name}.npz"
            shards[split].append(path)
            if not path.exists():
                tasks.append((_scene_task, (cache_dir, head, config, spec, path)))
    out = shard_dir(cache_dir, head, "train")
    for kind, total in (("photos", config.photo_pairs), ("layers", config.layered_pairs)):
        for k in range(-(-total // PAIRS_PER_WARP_SHARD)):
            path = out / f"{kind}_{k:03d}.npz"
            shards["train"].append(path)
            if not path.exists():
                tasks.append((_warp_task, (kind, head, config, k, path)))
    for name, entry in config.photo_sets.items():
        path = photo_set_shard(cache_dir, head, name, entry["split"])
        if not path.is_file():
            raise XRefineError(
                f"{path}: missing; xrefine-sfm train-samples makes it from the photos of {name}"
            )
        shards[entry["split"]].append(path)
    bar = tqdm(total=len(tasks), desc=f"{head} cache shards", disable=quiet or not tasks)
    if workers > 1 and len(tasks) > 1:
        # spawn, not fork: the children import cv2 before pycolmap themselves, and inherit no torch threads
        with ProcessPoolExecutor(
            min(workers, len(tasks)),
            mp_context=get_context("spawn"),
            initializer=_child_logging,
            initargs=(_colmap_log_level(),),
        ) as pool:
            futures = {pool.submit(fn, *task_args): task_args[-1] for fn, task_args in tasks}
            for future in as_completed(futures):
                logger.info(f"{futures[future].name}: {future.result()} samples")
                bar.update(1)
    else:
        for fn, task_args in tasks:
            logger.info(f"{task_args[-1].name}: {fn(*task_args)} samples")
            bar.update(1)
    bar.close()
    return shards


def recorded_config(cache_dir: Path, head: str) -> CacheConfig:
    """The settings a cache was built with (its config.json), so that its training samples can join another
    cache's (``--extra-cache``) under their own settings; ``build_cache`` with it completes missing shards."""
    path = Path(cache_dir) / "samples" / head / "config.json"
    if not path.is_file():
        raise XRefineError(
            f"{path}: missing; build that cache first (xrefine-sfm train --head {head} "
            f"--cache-dir {cache_dir} --build-only with its settings)"
        )
    recorded = with_later_settings(json.loads(path.read_text()))
    recorded.pop("shard_format", None)  # an older format is refused by check_config, not converted
    return CacheConfig(
        **{
            **recorded,
            "counts": SampleCounts(**recorded["counts"]),
            "members": MemberRule(**recorded["members"]),
            "tracks": TrackRule(**recorded["tracks"]) if recorded["tracks"] else None,
        }
    )


def load_split(shards: dict[str, list[Path]], split: str) -> SampleSet:
    samples = load_shards(shards[split])
    if len(samples) == 0:
        raise XRefineError(
            f"{shards[split][0].parent if shards[split] else split}: no {split} samples in the cache"
        )
    return samples
