"""Training samples from folders of real photos: reconstruct each set, label its tracks, write cache shards.

    xrefine-sfm train-samples --photos /data/photo_sets --output /data/real_cache --focal lund=996
    xrefine-sfm train --head second --run-dir RUN --extra-cache /data/real_cache ...

Every ``<photos>/<set>/images`` folder is one set (or ``<photos>/images`` itself), reconstructed by
``reconstruct`` (SIFT, exhaustive matching, incremental mapping with bundle adjustment) and turned into
samples by ``tracks``. The output is a trainer cache (``cache``: ``samples/<head>/config.json`` and one shard
``real_<set>.npz`` per set, in ``train/`` or, for ``--val-sets``, ``val/``), so ``xrefine-sfm train
--extra-cache`` reads it. Sets run one after the other; a set whose reconstruction or shard exists is
not redone, so an interrupted run continues with the next set, and sets can be added later. Each shard has a
sidecar ``real_<set>.json``: the image names of every pair-table row and the set's report.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from eval_eth3d.outputs import write_atomically

from .. import XRefineError, logger
from .cache import CacheConfig, photo_set_shard, with_later_settings
from .pairs import MemberRule, SampleCounts
from .reconstruct import SfmOptions, image_names, reconstruct
from .samples import KINDS, SampleSet
from .tracks import TrackRule, track_samples

REPORT_NAME = "train_samples"  # <output>/train_samples.json and .md
DEFAULT_SFM, DEFAULT_RULE, DEFAULT_MEMBERS = SfmOptions(), TrackRule(), MemberRule()
DEFAULT_COUNTS = SampleCounts(random=0)  # no depth away from the tracks, so no random references


def find_sets(photos: Path) -> dict[str, Path]:
    """Set name -> its image folder, smallest set first."""
    if (photos / "images").is_dir():
        found = {photos.name: photos / "images"}
    elif photos.is_dir():
        found = {p.name: p / "images" for p in sorted(photos.iterdir()) if (p / "images").is_dir()}
    else:
        raise XRefineError(f"{photos}: not a folder")
    if not found:
        raise XRefineError(f"{photos}: no photo sets (expected {photos}/<set>/images or {photos}/images)")
    return dict(sorted(found.items(), key=lambda item: (len(image_names(item[1])), item[0])))


def chosen_sets(found: dict[str, Path], names: list[str] | None, photos: Path) -> dict[str, Path]:
    if not names:
        return found
    unknown = [name for name in names if name not in found]
    if unknown:
        raise XRefineError(f"{photos}: no photo set {', '.join(unknown)} (found: {', '.join(found)})")
    return {name: found[name] for name in names}


def per_set(values: list[str], what: str, parse, sets: dict[str, Path]) -> tuple[object, dict[str, object]]:
    """``VALUE`` (every set) and ``SET=VALUE`` entries -> (default, per-set values); unknown sets refused."""
    default, named = None, {}
    for entry in values:
        name, _, value = entry.rpartition("=")
        try:
            parsed = parse(value)
        except ValueError:
            raise XRefineError(f"--{what} {entry}: cannot read {value!r}") from None
        if not name:
            default = parsed
        elif name not in sets:
            raise XRefineError(f"--{what} {entry}: no photo set {name} (sets: {', '.join(sets)})")
        else:
            named[name] = parsed
    return default, named


def with_sfm_defaults(entry: dict) -> dict:
    """A recorded set entry with the SfM options added since filled in as their defaults."""
    return {**entry, "sfm": {**asdict(DEFAULT_SFM), **entry["sfm"]}}


def check_cache(path: Path, config: CacheConfig, head: str) -> dict:
    """The photo sets recorded in ``path`` (config.json) whose shards exist, refusing other settings, a
    synthetic cache, or a set whose shard was made with other options (a set whose shard and reconstruction
    were deleted is made again)."""
    if not path.is_file():
        return {}
    recorded = with_later_settings(json.loads(path.read_text()))
    wanted = config.todict()
    others = {k: v for k, v in recorded.items() if k != "photo_sets"}
    if others != {k: v for k, v in wanted.items() if k != "photo_sets"}:
        raise XRefineError(
            f"{path}: the cache was made with other settings ({others}); use another --output or the same "
            "settings"
        )
    cache_dir = path.parents[2]
    done = {
        name: entry
        for name, entry in recorded["photo_sets"].items()
        if photo_set_shard(cache_dir, head, name, entry["split"]).is_file()
    }
    for name, entry in wanted["photo_sets"].items():
        if name in done and with_sfm_defaults(done[name]) != entry:
            raise XRefineError(
                f"{path}: set {name} was made with {done[name]}; use another --output, the same options, "
                f"or delete its shard ({photo_set_shard(cache_dir, head, name, done[name]['split'])}) and "
                "reconstruction"
            )
    return done


def write_json(path: Path, data: dict) -> None:
    write_atomically(path, json.dumps(data, indent=1) + "\n")


def label_offsets(samples: SampleSet) -> np.ndarray:
    """How far each detected member lies from its label (px): detection error and label error together."""
    detected = samples.kind == KINDS.index("real-detected")
    return np.linalg.norm(samples.offset2[detected] - samples.gt2_exact[detected], axis=1)


def set_samples(
    name: str,
    image_dir: Path,
    folder: Path,
    shard: Path,
    config: CacheConfig,
    head: str,
    quiet: bool,
) -> dict:
    """Write the shard of one reconstructed set (unless it exists); the sample part of its report."""
    sidecar = shard.with_suffix(".json")
    if shard.is_file() and sidecar.is_file():
        return json.loads(sidecar.read_text())["samples"]
    start = time.perf_counter()
    model = pycolmap.Reconstruction(folder / "model")
    samples, pairs, summary = track_samples(
        model, image_dir, name, head, config.tracks, config.counts, config.members, config.seed, quiet
    )
    offsets = label_offsets(samples)
    report = {
        **summary,
        "samples": len(samples),
        "by_kind": {
            kind: int((samples.kind == KINDS.index(kind)).sum()) for kind in ("real-sift", "real-detected")
        },
        "image_pairs": len(pairs),
        "detection_to_label_px": {
            "median": float(np.median(offsets)) if len(offsets) else None,
            "p90": float(np.percentile(offsets, 90)) if len(offsets) else None,
        },
        "seconds": time.perf_counter() - start,
    }
    shard.parent.mkdir(parents=True, exist_ok=True)
    samples.save(shard)
    write_json(sidecar, {"set": name, "pairs": pairs, "samples": report})
    return report


def recorded_rows(output: Path, head: str, name: str, entry: dict) -> dict:
    """The report of a set made by an earlier run (its reconstruction's report.json, its shard's sidecar)."""
    return {
        "reconstruction": json.loads((output / "reconstructions" / name / "report.json").read_text()),
        "samples": json.loads(
            photo_set_shard(output, head, name, entry["split"]).with_suffix(".json").read_text()
        )["samples"],
    }


def fmt(value, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def markdown(rows: dict[str, dict]) -> str:
    """The per-set table: reconstruction, per-track spread, samples."""
    lines = [
        "| set | registered | points | track length mean / max | reprojection px median / mean / p90 "
        "| track spread px median / p90 | tracks kept | samples | detection to label px median / p90 "
        "| minutes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in rows.items():
        sfm, smp = row["reconstruction"], row["samples"]
        rep, spread, dist = sfm["reprojection_px"], sfm["track_spread_px"], smp["detection_to_label_px"]
        minutes = (sum(sfm["seconds"].values()) + smp["seconds"]) / 60
        lines.append(
            f"| {name} | {sfm['registered']} / {sfm['images']} | {sfm['points']:,} "
            f"| {fmt(sfm['track_length']['mean'])} / {sfm['track_length']['max']} "
            f"| {fmt(rep['median'], 3)} / {fmt(rep['mean'], 3)} / {fmt(rep['p90'], 3)} "
            f"| {fmt(spread['median'], 3)} / {fmt(spread['p90'], 3)} | {smp['tracks_kept']:,} "
            f"| {smp['samples']:,} | {fmt(dist['median'], 3)} / {fmt(dist['p90'], 3)} | {minutes:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main(
    photos: Path,
    output: Path,
    sets: list[str] | None = None,
    val_sets: list[str] | None = None,
    focal: list[str] | None = None,
    camera_model: list[str] | None = None,
    fixed_focal: list[str] | None = None,
    sfm: SfmOptions = DEFAULT_SFM,
    rule: TrackRule = DEFAULT_RULE,
    counts: SampleCounts = DEFAULT_COUNTS,
    members: MemberRule = DEFAULT_MEMBERS,
    head: str = "second",
    seed: int = 0,
    threads: int = 1,
    quiet: bool = True,
) -> dict:
    """Reconstruct and sample every chosen set; returns their report. ``output``'s train_samples.json and
    .md (printed) list every set of the cache, those of earlier runs too."""
    every = find_sets(photos)  # per-set options may name sets of a later run (--sets)
    found = chosen_sets(every, sets, photos)
    val_sets = val_sets or []
    unknown = [name for name in val_sets if name not in every]
    if unknown:
        raise XRefineError(f"--val-sets: {', '.join(unknown)} not among the sets ({', '.join(every)})")
    default_focal, focals = per_set(focal or [], "focal", float, every)
    default_model, models = per_set(camera_model or [], "camera-model", str, every)
    unknown = [name for name in fixed_focal or [] if name not in every]
    if unknown:
        raise XRefineError(f"--fixed-focal: {', '.join(unknown)} not among the sets ({', '.join(every)})")
    options = {
        name: SfmOptions(
            **{
                **asdict(sfm),
                "camera_model": models.get(name, default_model or sfm.camera_model),
                "focal": focals.get(name, default_focal),
                "fixed_focal": name in (fixed_focal or []),
            }
        )
        for name in found
    }
    entries = {
        name: {"split": "val" if name in val_sets else "train", "sfm": asdict(options[name])}
        for name in found
    }
    config = CacheConfig(
        train_scenes=0,
        val_scenes=0,
        photo_pairs=0,
        layered_pairs=0,
        counts=counts,
        members=members,
        seed=seed,
        photo_sets=entries,
        tracks=rule,
    )
    config_path = output / "samples" / head / "config.json"
    done = check_cache(config_path, config, head)
    rows = {}
    bar = tqdm(found.items(), desc="photo sets", disable=quiet)
    for name, image_dir in bar:
        bar.set_postfix_str(name)
        folder = output / "reconstructions" / name
        recorded = folder / "report.json"
        used = (
            {**asdict(DEFAULT_SFM), **json.loads(recorded.read_text())["options"]}
            if recorded.is_file()
            else None
        )
        if used is not None and used != asdict(options[name]):
            raise XRefineError(
                f"{recorded}: {name} was reconstructed with other options; delete {folder} to redo it"
            )
        reconstruction = reconstruct(image_dir, folder, options[name], threads)
        shard = photo_set_shard(output, head, name, entries[name]["split"])
        rows[name] = {
            "reconstruction": reconstruction,
            "samples": set_samples(name, image_dir, folder, shard, config, head, quiet),
        }
        done[name] = entries[name]
        config_path.parent.mkdir(parents=True, exist_ok=True)
        write_json(config_path, {**config.todict(), "photo_sets": done})
        logger.info(
            f"{name}: {reconstruction['registered']}/{reconstruction['images']} images, "
            f"{reconstruction['points']} points, {rows[name]['samples']['samples']} samples"
        )
    report = {"photos": str(photos), "head": head, "config": config.todict(), "sets": rows}
    cache_rows = {
        name: rows.get(name) or recorded_rows(output, head, name, done[name])
        for name in every
        if name in done
    }
    write_json(output / f"{REPORT_NAME}.json", {**report, "sets": cache_rows})
    table = markdown(cache_rows)
    (output / f"{REPORT_NAME}.md").write_text(table)
    print(table, end="")
    return report
