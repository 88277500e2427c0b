"""Scale benchmark of the client (not a test): on generated COLMAP databases of 10^3 to 10^5 images,
`refine --dry-run` of this tree against a baseline commit, and the write of refined keypoints in place, the
whole-file copy (`--write copy`) against the keypoints rows (`--write rows`), in one run.

For each size:
- the database (with 128-byte descriptors per keypoint unless ``--no-descriptors``: they dominate a real
  database's size, and what the copy costs), generated block by block in bounded memory (about 1 GB at any
  size; ``--keep`` keeps it for the next run);
- per side one process (`python -m xrefine_sfm refine --dry-run`; with a baseline both read a scratch copy,
  ``--write copy``, so that the two differ only in the client; this tree's dry run also plans a cluster
  run's shards, ``--dask-workers 1 --shard-size K``, which starts no cluster), ``--repeats`` times,
  alternating: wall time (the fastest run), the child's CPU seconds, the report's read, tracks and planning
  phases (tracks = building them, their working scales and the references, what the refinement plans
  from) and peak RSS (the child's ``VmHWM`` as it exits). Both sides must give the same tracks (counts and
  track-length histogram);
- per write mode (``--writes``) one process that opens the database as `refine` does (``DatabaseUpdate``)
  and writes every image's keypoints, x and y moved (a refinement changes nearly every image): wall time,
  bytes it wrote (``/proc/self/io`` ``wchar``) and the peak of extra disk in the database's folder (polled
  every 20 ms: working copy, backup, journal or WAL);
- the extrapolation to 10^5 images x 8k keypoints: peak RSS linear in the track keypoints (fit through the
  two largest sizes), time linear in the matches, and the write's disk from its measured bytes per byte of
  keypoints (rows) or per byte of database (copy).

    python pipelines/bench_scale.py [--sizes 1000,10000] [--baseline e9750a2|none] [--repeats 2] \
        [--work /tmp/bench_scale] [--json bench_scale.json] [--no-descriptors] [--writes copy,rows] \
        [--shard-size 100000] [--keep]

``--baseline``: a commit whose package is exported with ``git archive`` and imported first through
PYTHONPATH (e9750a2: before int32 tracks, the union-find and the batched merge; 318955f: the in-memory
reader); ``none`` measures this tree alone (10^5 images: e9750a2 would need about 15 GB). The databases are
generated (points seen by 2-10 images, geometrically distributed, along a ring of images; each pair of
views within three places along a point's views matched; 1 % of the matches wrong, which makes conflicting
tracks); the images are empty files (a dry run only checks that they exist).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sqlite3
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pycolmap

from xrefine_sfm.colmap.database import create_database
from xrefine_sfm.colmap.database_stream import PAIR_ID_FACTOR

WIDTH, HEIGHT = 640, 480
OBSERVATIONS_PER_IMAGE = 1400  # as the databases: 1.4 x 10^7 track observations at 10^4 images
UNTRACKED_SHARE = 0.3  # keypoints in no track, on top of the observations
MATCH_REACH = 3  # views of a point matched when at most this many places apart along its views
WRONG_MATCHES = 0.01  # share of matches whose second keypoint is another of that image
LENGTH_P = 0.35  # track length 2 + Geometric(p) - 1, capped at 10
MAX_LENGTH = 10
DESCRIPTOR_BYTES = 128  # SIFT, uint8
SIFT = 0  # pycolmap.FeatureExtractorType.SIFT (the descriptors' type column)
TARGET_IMAGES, TARGET_KEYPOINTS = 100_000, 8_000  # the city scale: 10^5 images x 8k keypoints
TARGET_OBSERVATIONS, TARGET_MATCHES = 1.5e8, 2.2e8  # its tracks (10^5 images of this generator)
CALIBRATED = 2  # pycolmap.TwoViewGeometryConfiguration.CALIBRATED
REPO = Path(__file__).resolve().parents[1]


GENERATE_BLOCK = 2000  # images per block of the generator: it holds the points of 3 blocks at a time
MAX_SPAN = 1 + 3 * (MAX_LENGTH - 1)  # images from a point's first view to its last, at most


class _Views(NamedTuple):
    """The views of the points that start in one block of images."""

    image: np.ndarray
    place: np.ndarray  # of the view along its point's views
    key: np.ndarray  # random: orders each image's keypoints


def generate_database(
    path: Path, num_images: int, seed: int = 0, descriptors: bool = True, block: int = GENERATE_BLOCK
) -> dict:
    """A COLMAP database of ``num_images`` images (one camera, 6-column keypoints, ``descriptors``: random
    128-byte ones) with verified matches along generated tracks; written with ``sqlite3`` in COLMAP's
    format ``block`` images at a time, so that the generator's memory is that of 3 blocks whatever the size.

    The images lie on a ring; block ``j`` holds the points that start in its images, which reach into
    block ``j + 1`` at most. An image's keypoints are its views in a random order, then the untracked ones:
    that needs all its views, those of blocks ``j - 1`` and ``j``, which are made again from their own
    seeds rather than kept. So block ``j`` writes its images' keypoints and its points' matches with the
    views of blocks ``j - 1`` to ``j + 1`` at hand. A pair gets matches from the points of the two blocks
    before its first image's and is written once both are done; the pairs of block 0 wait for the last
    block, where the ring closes."""
    count = max(1, num_images // block)
    if num_images // count < MAX_SPAN:
        raise ValueError(f"blocks of {num_images // count} images: a point spans up to {MAX_SPAN}")
    bounds = np.linspace(0, num_images, count + 1).astype(np.int64)
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.SIMPLE_RADIAL, 500.0, WIDTH, HEIGHT
    )
    create_database(path, [camera], [], {})  # the schema, the camera and its rig
    counts = np.full(num_images, -1, np.int64)  # keypoints per image, once all its views are made
    pending: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}  # pair ids, matches by first block
    made: dict[int, _Views] = {}
    totals = {"track_observations": 0, "verified_matches": 0, "image_pairs": 0}
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        conn.execute("PRAGMA synchronous = OFF")
        conn.execute("BEGIN")
        _write_images(conn, num_images)
        for j in range(count):
            near = sorted({(j - 1) % count, j, (j + 1) % count})
            made = {b: made[b] if b in made else _block_views(seed, b, bounds, num_images) for b in near}
            views = list(made.values())
            for b in {j, (j + 1) % count}:
                if counts[bounds[b]] < 0:
                    _block_counts(views, bounds, b, seed, counts)
            keypoint = _keypoint_indices(views, near.index(j))
            _write_keypoints(conn, bounds, j, counts, seed, descriptors)
            totals["track_observations"] += len(made[j].image)
            for first_block, rows in _block_matches(made[j], keypoint, bounds, counts, seed, j):
                pending.setdefault(first_block, []).append(rows)
            if j != 0 or count == 1:  # block 0's pairs wait for the last block's points
                _write_pairs(conn, pending.pop(j, []), totals)
        _write_pairs(conn, pending.pop(0, []), totals)
        conn.execute("COMMIT")
    finally:
        conn.close()
    return {
        "images": num_images,
        "keypoints": int(counts.sum()),
        **totals,
        "database_bytes": path.stat().st_size,
        "keypoints_bytes": int(counts.sum()) * 6 * 4,
    }


def _write_images(conn: sqlite3.Connection, num_images: int) -> None:
    """One frame of camera 1's rig per image, as ``create_database`` writes them (pycolmap's writes take
    minutes at 10^5 images, even in one transaction)."""
    ids = range(1, num_images + 1)
    conn.executemany("INSERT INTO frames (frame_id, rig_id) VALUES (?, 1)", ((i,) for i in ids))
    conn.executemany(
        "INSERT INTO frame_data (frame_id, data_id, sensor_id, sensor_type) VALUES (?, ?, 1, ?)",
        ((i, i, int(pycolmap.SensorType.CAMERA)) for i in ids),
    )
    conn.executemany(
        "INSERT INTO images (image_id, name, camera_id) VALUES (?, ?, 1)",
        ((i, image_name(i - 1)) for i in ids),
    )


def _block_views(seed: int, block: int, bounds: np.ndarray, num_images: int) -> _Views:
    """The points that start in ``block``'s images: 2-10 views (geometric), 1-3 images apart along the
    ring. The same every time (the block's own random stream), so a block can be made again."""
    rng = np.random.default_rng([seed, 0, block])
    start, stop = int(bounds[block]), int(bounds[block + 1])
    num_points = round((stop - start) * OBSERVATIONS_PER_IMAGE / 3.6)
    lengths = np.minimum(1 + rng.geometric(LENGTH_P, num_points), MAX_LENGTH)
    first = np.repeat(np.cumsum(lengths) - lengths, lengths)
    place = np.arange(len(first)) - first
    steps = np.cumsum(np.where(place == 0, 0, rng.integers(1, 4, len(first))))
    image = (np.repeat(rng.integers(start, stop, num_points), lengths) + steps - steps[first]) % num_images
    return _Views(image, place, rng.random(len(first)))


def _block_counts(views: list[_Views], bounds: np.ndarray, block: int, seed: int, counts: np.ndarray) -> None:
    """Keypoints of ``block``'s images into ``counts``: their views (all among ``views``) and 30 % more."""
    start, stop = bounds[block], bounds[block + 1]
    per_image = sum(
        np.bincount(v.image[(v.image >= start) & (v.image < stop)] - start, minlength=stop - start)
        for v in views
    )
    rng = np.random.default_rng([seed, 1, block])
    counts[start:stop] = per_image + rng.binomial(per_image, UNTRACKED_SHARE)


def _keypoint_indices(views: list[_Views], index: int) -> np.ndarray:
    """The keypoint of each view of ``views[index]``: its rank by key among its image's views (all of them
    among ``views``)."""
    image = np.concatenate([v.image for v in views])
    order = np.lexsort((np.concatenate([v.key for v in views]), image))
    ordered = image[order]
    rank = np.empty(len(image), np.int64)
    rank[order] = np.arange(len(image)) - np.searchsorted(ordered, ordered)
    offset = sum(len(v.image) for v in views[:index])
    return rank[offset : offset + len(views[index].image)]


def _block_matches(
    views: _Views, keypoint: np.ndarray, bounds: np.ndarray, counts: np.ndarray, seed: int, block: int
) -> Iterator[tuple[int, tuple[np.ndarray, np.ndarray]]]:
    """The matches of ``block``'s points (views of a point at most ``MATCH_REACH`` places apart, 1 % of them
    to a wrong keypoint) as (pair ids, [M, 2] uint32), by the block of the pair's first image on the ring."""
    rng = np.random.default_rng([seed, 3, block])
    picks = [np.flatnonzero(views.place[reach:] >= reach) for reach in range(1, MATCH_REACH + 1)]
    a = np.concatenate(picks)
    b = np.concatenate([pick + reach for reach, pick in enumerate(picks, 1)])
    ia, ib, ka, kb = views.image[a], views.image[b], keypoint[a], keypoint[b]
    wrong = np.flatnonzero(rng.random(len(kb)) < WRONG_MATCHES)
    kb[wrong] = rng.integers(0, counts[ib[wrong]])
    first_block = np.searchsorted(bounds, ia, "right") - 1
    swap = ia > ib
    ia[swap], ib[swap], ka[swap], kb[swap] = ib[swap], ia[swap], kb[swap], ka[swap]
    pair_id = (ia + 1) * PAIR_ID_FACTOR + (ib + 1)
    matches = np.stack([ka, kb], 1).astype(np.uint32)
    for target in np.unique(first_block).tolist():
        keep = first_block == target
        yield target, (pair_id[keep], matches[keep])


def _write_keypoints(
    conn: sqlite3.Connection, bounds: np.ndarray, block: int, counts: np.ndarray, seed: int, descriptors: bool
) -> None:
    rng = np.random.default_rng([seed, 2, block])
    for i in range(bounds[block], bounds[block + 1]):
        n = int(counts[i])
        conn.execute(
            "INSERT INTO keypoints (image_id, rows, cols, data) VALUES (?, ?, 6, ?)",
            (i + 1, n, _keypoint_blob(rng, n)),
        )
        if descriptors:
            conn.execute(
                "INSERT INTO descriptors (image_id, type, rows, cols, data) VALUES (?, ?, ?, ?, ?)",
                (i + 1, SIFT, n, DESCRIPTOR_BYTES, rng.bytes(n * DESCRIPTOR_BYTES)),
            )


def _write_pairs(conn: sqlite3.Connection, parts: list[tuple[np.ndarray, np.ndarray]], totals: dict) -> None:
    """One row per pair of ``parts``' matches (in the order they came), counted into ``totals``."""
    if not parts:
        return
    pair_id = np.concatenate([p for p, _ in parts])
    by_pair = np.argsort(pair_id, kind="stable")
    pair_id, matches = pair_id[by_pair], np.concatenate([m for _, m in parts])[by_pair]
    pairs, starts = np.unique(pair_id, return_index=True)
    ends = np.r_[starts[1:], len(pair_id)]
    conn.executemany(
        "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config) VALUES (?, ?, 2, ?, ?)",
        (
            (p, e - s, matches[s:e].tobytes(), CALIBRATED)
            for p, s, e in zip(pairs.tolist(), starts.tolist(), ends.tolist())
        ),
    )
    totals["verified_matches"] += len(pair_id)
    totals["image_pairs"] += len(pairs)


def generated_database(database: Path, num_images: int, descriptors: bool, keep: bool) -> dict:
    """The generated database at ``database`` and its statistics: made anew, or with ``keep`` the one a
    run with ``keep`` left there (its statistics beside it, ``.json``) if it was made with the same
    arguments (the writes measured on it moved its keypoints, which changes no track)."""
    stats_path = database.with_suffix(".json")
    wanted = {"images": num_images, "descriptors": descriptors}
    if keep and database.exists() and stats_path.exists():
        stats = json.loads(stats_path.read_text())
        if {k: stats.get(k) for k in wanted} == wanted:
            return stats
    database.parent.mkdir(parents=True, exist_ok=True)
    database.unlink(missing_ok=True)
    started = time.perf_counter()
    stats = {**generate_database(database, num_images, descriptors=descriptors), **wanted}
    stats["generate_seconds"] = time.perf_counter() - started
    if keep:
        stats_path.write_text(json.dumps(stats, indent=2) + "\n")
    return stats


def image_name(index: int) -> str:
    return f"{index:06d}.jpg"


def _keypoint_blob(rng: np.random.Generator, count: int) -> bytes:
    """x, y uniform in the image, an isotropic affine shape of scale 1-4 px (COLMAP's SIFT layout)."""
    kps = np.zeros((count, 6), np.float32)
    kps[:, 0] = rng.uniform(0, WIDTH, count)
    kps[:, 1] = rng.uniform(0, HEIGHT, count)
    kps[:, 2] = kps[:, 5] = rng.uniform(1, 4, count)
    return kps.tobytes()


LINKS_PER_FILE = 60_000  # hard links of one file: ext4 allows 65,000


def make_images(folder: Path, num_images: int) -> None:
    """Empty files named as the database's images, hard links of one per ``LINKS_PER_FILE`` (a dry run
    opens none)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(num_images):
        target = folder / image_name(i)
        source = folder / image_name(i - i % LINKS_PER_FILE)
        if target == source:
            source.touch()
        elif not target.exists():
            os.link(source, target)


def export_tree(commit: str, target: Path) -> Path:
    """The package of ``commit`` (``git archive``), to import before the installed one."""
    if not (target / "xrefine_sfm").is_dir():
        target.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(
            ["git", "-C", str(REPO), "archive", "--format=tar", commit, "xrefine_sfm"],
            check=True,
            capture_output=True,
        ).stdout
        with tempfile.TemporaryFile() as f:
            f.write(archive)
            f.seek(0)
            with tarfile.open(fileobj=f) as tar:
                tar.extractall(target, filter="data")
    return target


# `python -m xrefine_sfm ARGS` that prints its peak RSS (VmHWM) as it exits. The child's own: ``wait4``'s
# ru_maxrss counts the memory of the parent it was forked from (Linux keeps the larger of the two at exec),
# which made every side of a large size read as the benchmark's own peak after generating the database.
PEAK_RSS_WRAPPER = (
    "import atexit, runpy, sys\n"
    "def peak():\n"
    "    line = next(l for l in open('/proc/self/status') if l.startswith('VmHWM'))\n"
    "    print('peak RSS kB', line.split()[1], file=sys.stderr, flush=True)\n"
    "atexit.register(peak)\n"
    "sys.argv[0] = 'xrefine-sfm'\n"
    "runpy.run_module('xrefine_sfm', run_name='__main__')\n"
)


def measure(tree: Path, database: Path, images: Path, work: Path, copy: bool, shard_size: int | None) -> dict:
    """One ``refine --dry-run`` in its own process importing the package from ``tree`` (run in ``work``, so
    that the current folder does not come first on the import path; ``copy``: reading a scratch copy, as
    the baseline does; ``shard_size``: planning the shards of a cluster run too): wall seconds, the
    child's CPU seconds, the report's phases and counts, the child's peak RSS."""
    report = work / f"report_{tree.name}.json"
    report.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": str(tree), "TMPDIR": str(work)}
    where = subprocess.run(
        [sys.executable, "-c", "import xrefine_sfm; print(xrefine_sfm.__file__)"],
        env=env,
        cwd=work,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    if not Path(where).is_relative_to(tree):
        raise RuntimeError(f"the child imported {where}, not the package of {tree}")
    argv = [sys.executable, "-c", PEAK_RSS_WRAPPER, "refine", "--dry-run", "--quiet"]
    if copy and (tree / "xrefine_sfm" / "colmap" / "keypoints_rows.py").exists():
        argv += ["--write", "copy"]  # as the baseline: read a scratch copy
    if shard_size is not None:  # a dry run with a cluster option plans the shards, starts no cluster
        argv += ["--dask-workers", "1", "--shard-size", str(shard_size)]
    argv += ["--database", str(database), "--image-path", str(images), "--report", str(report)]
    started = time.perf_counter()
    child = subprocess.Popen(argv, env=env, cwd=work, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    output = child.stdout.read().decode(errors="replace")
    _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - started
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{tree}: refine --dry-run failed:\n{output[-2000:]}")
    peak_kb = int(output.rsplit("peak RSS kB ", 1)[1].split()[0])
    data = json.loads(report.read_text())
    phases = {k: data["seconds"][k] for k in ("read", "tracks")}
    if data.get("cluster"):
        phases["plan"] = data["cluster"]["planning_seconds"]
    return {
        "seconds": seconds,
        "cpu_seconds": usage.ru_utime + usage.ru_stime,
        "phases": phases,
        "peak_rss_mb": peak_kb / 1024,
        "tracks": data["num_tracks"],
        "keypoints_in_tracks": data["keypoints_in_tracks"],
        "track_length_histogram": data["track_length_histogram"],
        "shards": data["cluster"]["shards"] if data.get("cluster") else None,
    }


WRITER = """
import json, sys, time
import xrefine_sfm
from xrefine_sfm.colmap.atomic import DatabaseUpdate

database, mode = sys.argv[1], sys.argv[2]
run = {"time": "bench", "version": "bench", "options": "{}", "keypoints_refined": 1}
started = time.perf_counter()
with DatabaseUpdate(database, write=mode) as update:
    ids = [r[0] for r in update._lock.execute("SELECT image_id FROM keypoints ORDER BY image_id")]

    def change(image_id, kps):
        moved = kps.copy()
        moved[:, :2] += 0.25
        return moved

    update.write(ids, change, run)
seconds = time.perf_counter() - started
io = dict(line.split(": ") for line in open("/proc/self/io").read().splitlines())
print(json.dumps({"seconds": seconds, "bytes_written": int(io["wchar"]), "backup": str(update.backup_path)}))
"""


def measure_write(database: Path, mode: str) -> dict:
    """One in-place write of every image's keypoints with ``--write mode``, in its own process: its time,
    the bytes it wrote and the peak extra disk in the database's folder; the backup it made is removed."""
    folder, size = database.parent, database.stat().st_size
    peak = [0]
    done = threading.Event()

    def poll() -> None:
        while not done.is_set():
            seen, total = set(), 0
            for path in folder.iterdir():
                try:
                    info = path.stat()
                except FileNotFoundError:
                    continue
                if path.is_file() and info.st_ino not in seen:
                    seen.add(info.st_ino)
                    total += info.st_blocks * 512
            peak[0] = max(peak[0], total - size)
            time.sleep(0.02)

    before = {p.name for p in folder.iterdir()}
    watcher = threading.Thread(target=poll, daemon=True)
    watcher.start()
    try:
        child = subprocess.run(
            [sys.executable, "-c", WRITER, str(database), mode], capture_output=True, text=True, check=True
        )
    finally:
        done.set()
        watcher.join()
    result = json.loads(child.stdout.strip().splitlines()[-1])
    for path in folder.iterdir():
        if path.name not in before:
            path.unlink()  # the backup (a hard link of the old file, or the keypoints file)
    return {**result, "peak_extra_disk_bytes": peak[0]}


def extrapolate(rows: list[dict]) -> dict:
    """10^5 images x 8k keypoints: peak RSS linear in the track keypoints through the two largest sizes (or
    proportional with one size), time linear in the matches, the write's disk from its bytes per byte of
    keypoints (rows) or of database (copy)."""
    a, b = rows[-2:] if len(rows) > 1 else (None, rows[-1])
    new = [r["this tree"] for r in (a, b) if r is not None]
    x = [r["track_observations"] for r in (a, b) if r is not None]
    rss = [n["peak_rss_mb"] for n in new]
    slope = (rss[-1] - rss[0]) / (x[-1] - x[0]) if len(x) > 1 else rss[-1] / x[-1]
    intercept = rss[-1] - slope * x[-1]
    seconds_per_match = sum(b["this tree"]["phases"].values()) / b["verified_matches"]
    keypoints = TARGET_IMAGES * TARGET_KEYPOINTS * 6 * 4
    database = TARGET_IMAGES * TARGET_KEYPOINTS * (6 * 4 + DESCRIPTOR_BYTES) + TARGET_MATCHES * 8
    write = b.get("write", {})
    out = {
        "peak_rss_mb": intercept + slope * TARGET_OBSERVATIONS,
        "read_tracks_seconds": seconds_per_match * TARGET_MATCHES,
        "keypoints_bytes": keypoints,
        "database_bytes": database,
    }
    if "rows" in write:
        out["rows_extra_disk_bytes"] = (
            write["rows"]["peak_extra_disk_bytes"] / b["keypoints_bytes"] * keypoints
        )
        out["rows_bytes_written"] = write["rows"]["bytes_written"] / b["keypoints_bytes"] * keypoints
    if "copy" in write:
        out["copy_extra_disk_bytes"] = write["copy"]["peak_extra_disk_bytes"] / b["database_bytes"] * database
        out["copy_bytes_written"] = write["copy"]["bytes_written"] / b["database_bytes"] * database
    return out


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return platform.processor()
    name = next(
        (line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")), ""
    )
    amx = "AMX" if "amx_tile" in out else "no AMX"
    return f"{name} ({os.cpu_count()} cores, {amx})"


def main(
    sizes: list[int],
    baseline: str | None,
    work: Path,
    json_path: Path | None,
    repeats: int = 2,
    descriptors: bool = True,
    writes: tuple[str, ...] = ("copy", "rows"),
    shard_size: int | None = 100_000,
    keep: bool = False,
) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    sides = {"this tree": REPO}
    if baseline is not None:
        sides = {"baseline": export_tree(baseline, work / f"tree_{baseline}"), **sides}
    rows = []
    for size in sizes:
        database, images = work / f"db_{size}" / "scale.db", work / f"images_{size}"
        row = generated_database(database, size, descriptors, keep)
        make_images(images, size)
        runs = {side: [] for side in sides}
        for _ in range(repeats):  # alternating, so that a busy spell of the shared machine hits both
            for side, tree in sides.items():
                plan = shard_size if tree == REPO else None
                runs[side].append(measure(tree, database, images, work, baseline is not None, plan))
        for side, measured in runs.items():
            row[side] = min(measured, key=lambda m: m["seconds"])  # the fastest run counts
            row[side]["peak_rss_mb"] = max(m["peak_rss_mb"] for m in measured)
            row[side]["all_seconds"] = [m["seconds"] for m in measured]
        new = row["this tree"]
        if baseline is not None:
            old = row["baseline"]
            if (old["tracks"], old["track_length_histogram"]) != (
                new["tracks"],
                new["track_length_histogram"],
            ):
                raise RuntimeError(f"{size} images: the two sides built different tracks")
            row["time_ratio"] = new["seconds"] / old["seconds"]
            row["rss_ratio"] = new["peak_rss_mb"] / old["peak_rss_mb"]
        row["write"] = {mode: measure_write(database, mode) for mode in writes}
        rows.append(row)
        if not keep:
            database.unlink()
        print_table(rows)
    result = {
        "cpu": cpu_name(),
        "load_average": os.getloadavg()[0],
        "baseline": baseline,
        "repeats": repeats,
        "command": " ".join(sys.argv),
        "sizes": rows,
        "extrapolated_1e5_images_8k_keypoints": extrapolate(rows),
    }
    print_extrapolation(result["extrapolated_1e5_images_8k_keypoints"])
    if json_path is not None:
        json_path.write_text(json.dumps(result, indent=2))
    return result


def print_table(rows: list[dict]) -> None:
    """Per size: the dry run's wall and CPU seconds, seconds of reading + tracks (+ planning) and peak RSS
    (baseline if any, this tree, ratios), then each write mode's seconds, bytes written and peak extra
    disk."""
    print(
        f"{'images':>7} {'observations':>12} {'matches':>10} {'db MB':>6} | {'old s':>6} {'read+tr':>7} "
        f"{'MB':>6} | {'new s':>6} {'CPU s':>6} {'read+tr':>7} {'plan':>5} {'MB':>6} | {'time x':>6} {'RSS x':>6}"
    )
    for r in rows:
        old, new = r.get("baseline"), r["this tree"]
        old_cells = (
            f"{old['seconds']:>6.1f} {sum(old['phases'].values()):>7.1f} {old['peak_rss_mb']:>6.0f}"
            if old
            else f"{'-':>6} {'-':>7} {'-':>6}"
        )
        ratios = f"{r['time_ratio']:>6.2f} {r['rss_ratio']:>6.2f}" if old else f"{'-':>6} {'-':>6}"
        print(
            f"{r['images']:>7} {r['track_observations']:>12} {r['verified_matches']:>10} "
            f"{r['database_bytes'] / 1e6:>6.0f} | {old_cells} | {new['seconds']:>6.1f} {new['cpu_seconds']:>6.1f} "
            f"{new['phases']['read'] + new['phases']['tracks']:>7.1f} {new['phases'].get('plan', 0.0):>5.1f} "
            f"{new['peak_rss_mb']:>6.0f} | {ratios}"
        )
    print(
        f"{'images':>7} {'keypoints MB':>12} | {'write':>5} {'s':>6} {'written MB':>10} {'extra disk MB':>13}"
    )
    for r in rows:
        for mode, w in r.get("write", {}).items():
            print(
                f"{r['images']:>7} {r['keypoints_bytes'] / 1e6:>12.0f} | {mode:>5} {w['seconds']:>6.1f} "
                f"{w['bytes_written'] / 1e6:>10.0f} {w['peak_extra_disk_bytes'] / 1e6:>13.0f}"
            )


def print_extrapolation(e: dict) -> None:
    print(
        f"10^5 images x 8k keypoints (extrapolated): peak RSS {e['peak_rss_mb'] / 1e3:.1f} GB, read + tracks "
        f"{e['read_tracks_seconds'] / 60:.1f} min; keypoints {e['keypoints_bytes'] / 1e9:.1f} GB of a "
        f"{e['database_bytes'] / 1e9:.0f} GB database"
    )
    for mode in ("rows", "copy"):
        if f"{mode}_extra_disk_bytes" in e:
            print(
                f"  write {mode}: extra disk {e[f'{mode}_extra_disk_bytes'] / 1e9:.1f} GB, written "
                f"{e[f'{mode}_bytes_written'] / 1e9:.1f} GB"
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1000,10000", help="numbers of images, comma-separated")
    parser.add_argument(
        "--baseline", default="e9750a2", help="commit whose client is compared ('none': this tree only)"
    )
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "bench_scale")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--repeats", type=int, default=2, help="runs per side and size; the fastest counts")
    parser.add_argument(
        "--no-descriptors", dest="descriptors", action="store_false", help="generate no descriptors"
    )
    parser.add_argument(
        "--writes", default="copy,rows", help="in-place write modes measured, comma-separated ('' for none)"
    )
    parser.add_argument(
        "--shard-size",
        type=int,
        default=100_000,
        help="this tree's dry run also plans a cluster run's shards of this many track keypoints (0: not)",
    )
    parser.add_argument(
        "--keep",
        action="store_true",
        help="keep the generated databases in --work, and use those a run with --keep left there",
    )
    args = parser.parse_args()
    main(
        [int(s) for s in args.sizes.split(",")],
        None if args.baseline == "none" else args.baseline,
        args.work,
        args.json,
        args.repeats,
        args.descriptors,
        tuple(w for w in args.writes.split(",") if w),
        args.shard_size or None,
        args.keep,
    )
