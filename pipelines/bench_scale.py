"""Scale benchmark of the client (not a test): on generated COLMAP databases of 10^3 to 10^5 images,
`refine --dry-run` of this tree against a baseline commit, and the write of refined keypoints in place, the
whole-file copy (`--write copy`) against the keypoints rows (`--write rows`), in one run.

For each size:
- the database (with 128-byte descriptors per keypoint unless ``--no-descriptors``: they dominate a real
  database's size, and what the copy costs);
- per side one process (`python -m xrefine_sfm refine --dry-run --write copy`: the baseline's dry run
  reads a scratch copy, and so does this tree's, so that the two differ only in the client), ``--repeats``
  times, alternating: wall time (the fastest run), the report's read and tracks phases (tracks = building
  them, their working scales and the references, what the refinement plans from) and peak RSS (the child's
  ``VmHWM`` as it exits). Both sides must give the same tracks (counts and track-length histogram);
- per write mode one process that opens the database as `refine` does (``DatabaseUpdate``) and writes every
  image's keypoints, x and y moved (a refinement changes nearly every image): wall time, bytes it wrote
  (``/proc/self/io`` ``wchar``) and the peak of extra disk in the database's folder (polled every 20 ms:
  working copy, backup, journal or WAL);
- the extrapolation to 10^5 images x 8k keypoints: peak RSS linear in the track keypoints (fit through the
  two largest sizes), time linear in the matches, and the write's disk from its measured bytes per byte of
  keypoints (rows) or per byte of database (copy).

    python pipelines/bench_scale.py [--sizes 1000,10000] [--baseline e9750a2] [--repeats 2] \
        [--work /tmp/bench_scale] [--json bench_scale.json] [--no-descriptors]

``--baseline``: a commit whose package is exported with ``git archive`` and imported first through
PYTHONPATH (e9750a2: before int32 tracks, the union-find and the batched merge; 318955f: the in-memory
reader). The databases are generated (points seen by 2-10 images, geometrically distributed, along a
sequence of images; each pair of views within three places along a point's views matched; 1 % of the
matches wrong, which makes conflicting tracks); the images are empty files (a dry run only checks that they
exist).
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
from pathlib import Path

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


def generate_database(path: Path, num_images: int, seed: int = 0, descriptors: bool = True) -> dict:
    """A COLMAP database of ``num_images`` images (one camera, 6-column keypoints, ``descriptors``: random
    128-byte ones) with verified matches along generated tracks; written with ``sqlite3`` in COLMAP's format."""
    rng = np.random.default_rng(seed)
    num_points = int(num_images * OBSERVATIONS_PER_IMAGE / 3.6)
    lengths = np.minimum(1 + rng.geometric(LENGTH_P, num_points), MAX_LENGTH)
    point = np.repeat(np.arange(num_points), lengths)
    first = np.repeat(np.cumsum(lengths) - lengths, lengths)
    place = np.arange(len(point)) - first  # of the view along its point's views
    steps = np.cumsum(np.where(place == 0, 0, rng.integers(1, 4, len(point))))  # 1-3 images apart
    start = np.repeat(rng.integers(0, num_images, num_points), lengths)
    image = (start + steps - steps[first]) % num_images  # distinct: a point spans < 28 images
    # Keypoint index: each observation's rank among its image's observations, in random order.
    order = np.lexsort((rng.random(len(image)), image))
    per_image = np.bincount(image, minlength=num_images)
    keypoint = np.empty(len(image), np.int64)
    keypoint[order] = np.arange(len(image)) - np.repeat(np.cumsum(per_image) - per_image, per_image)
    counts = per_image + rng.binomial(per_image, UNTRACKED_SHARE)
    edges0, edges1 = [], []
    for reach in range(1, MATCH_REACH + 1):
        pick = np.flatnonzero(place[reach:] >= reach)  # obs k + reach of the same point
        edges0.append(pick)
        edges1.append(pick + reach)
    a, b = np.concatenate(edges0), np.concatenate(edges1)
    del edges0, edges1, place, steps, start, first, point
    ia, ib, ka, kb = image[a], image[b], keypoint[a], keypoint[b]
    del a, b
    wrong = np.flatnonzero(rng.random(len(kb)) < WRONG_MATCHES)
    kb[wrong] = rng.integers(0, counts[ib[wrong]])
    swap = ia > ib
    ia[swap], ib[swap], ka[swap], kb[swap] = ib[swap], ia[swap], kb[swap], ka[swap]
    pair_id = (ia + 1) * PAIR_ID_FACTOR + (ib + 1)
    del ia, ib
    by_pair = np.argsort(pair_id, kind="stable")
    pair_id, matches = pair_id[by_pair], np.stack([ka[by_pair], kb[by_pair]], 1).astype(np.uint32)
    del ka, kb, by_pair
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.SIMPLE_RADIAL, 500.0, WIDTH, HEIGHT
    )
    create_database(path, [camera], [(i + 1, image_name(i), 1) for i in range(num_images)], {})
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        conn.execute("PRAGMA synchronous = OFF")
        conn.execute("BEGIN")
        conn.executemany(
            "INSERT INTO keypoints (image_id, rows, cols, data) VALUES (?, ?, 6, ?)",
            ((i + 1, int(n), _keypoint_blob(rng, int(n))) for i, n in enumerate(counts.tolist())),
        )
        if descriptors:
            conn.executemany(
                "INSERT INTO descriptors (image_id, type, rows, cols, data) VALUES (?, ?, ?, ?, ?)",
                (
                    (i + 1, SIFT, int(n), DESCRIPTOR_BYTES, rng.bytes(int(n) * DESCRIPTOR_BYTES))
                    for i, n in enumerate(counts.tolist())
                ),
            )
        pairs, starts = np.unique(pair_id, return_index=True)
        ends = np.r_[starts[1:], len(pair_id)]
        conn.executemany(
            "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config) VALUES (?, ?, 2, ?, ?)",
            (
                (p, e - s, matches[s:e].tobytes(), CALIBRATED)
                for p, s, e in zip(pairs.tolist(), starts.tolist(), ends.tolist())
            ),
        )
        conn.execute("COMMIT")
    finally:
        conn.close()
    return {
        "images": num_images,
        "keypoints": int(counts.sum()),
        "track_observations": int(len(image)),
        "verified_matches": int(len(matches)),
        "image_pairs": int(len(pairs)),
        "database_bytes": path.stat().st_size,
        "keypoints_bytes": int(counts.sum()) * 6 * 4,
    }


def image_name(index: int) -> str:
    return f"{index:06d}.jpg"


def _keypoint_blob(rng: np.random.Generator, count: int) -> bytes:
    """x, y uniform in the image, an isotropic affine shape of scale 1-4 px (COLMAP's SIFT layout)."""
    kps = np.zeros((count, 6), np.float32)
    kps[:, 0] = rng.uniform(0, WIDTH, count)
    kps[:, 1] = rng.uniform(0, HEIGHT, count)
    kps[:, 2] = kps[:, 5] = rng.uniform(1, 4, count)
    return kps.tobytes()


def make_images(folder: Path, num_images: int) -> None:
    """Empty files named as the database's images, hard links of one (a dry run opens none)."""
    folder.mkdir(parents=True, exist_ok=True)
    source = folder / image_name(0)
    source.touch()
    for i in range(1, num_images):
        target = folder / image_name(i)
        if not target.exists():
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


def measure(tree: Path, database: Path, images: Path, work: Path) -> dict:
    """One ``refine --dry-run`` in its own process importing the package from ``tree`` (run in ``work``, so
    that the current folder does not come first on the import path): wall seconds, the
    report's phases and counts, the child's peak RSS."""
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
    if (tree / "xrefine_sfm" / "colmap" / "keypoints_rows.py").exists():
        argv += ["--write", "copy"]  # as the baseline: read a scratch copy
    argv += ["--database", str(database), "--image-path", str(images), "--report", str(report)]
    started = time.perf_counter()
    child = subprocess.Popen(argv, env=env, cwd=work, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    output = child.stdout.read().decode(errors="replace")
    code = child.wait()
    seconds = time.perf_counter() - started
    if code != 0:
        raise RuntimeError(f"{tree}: refine --dry-run failed:\n{output[-2000:]}")
    peak_kb = int(output.rsplit("peak RSS kB ", 1)[1].split()[0])
    data = json.loads(report.read_text())
    return {
        "seconds": seconds,
        "phases": {k: data["seconds"][k] for k in ("read", "tracks")},
        "peak_rss_mb": peak_kb / 1024,
        "tracks": data["num_tracks"],
        "keypoints_in_tracks": data["keypoints_in_tracks"],
        "track_length_histogram": data["track_length_histogram"],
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
    baseline: str,
    work: Path,
    json_path: Path | None,
    repeats: int = 2,
    descriptors: bool = True,
) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    sides = {"baseline": export_tree(baseline, work / f"tree_{baseline}"), "this tree": REPO}
    rows = []
    for size in sizes:
        folder, images = work / f"db_{size}", work / f"images_{size}"
        folder.mkdir(exist_ok=True)
        database = folder / "scale.db"
        database.unlink(missing_ok=True)
        started = time.perf_counter()
        row = generate_database(database, size, descriptors=descriptors)
        row["generate_seconds"] = time.perf_counter() - started
        make_images(images, size)
        runs = {side: [] for side in sides}
        for _ in range(repeats):  # alternating, so that a busy spell of the shared machine hits both
            for side, tree in sides.items():
                runs[side].append(measure(tree, database, images, work))
        for side, measured in runs.items():
            row[side] = min(measured, key=lambda m: m["seconds"])  # the fastest run counts
            row[side]["peak_rss_mb"] = max(m["peak_rss_mb"] for m in measured)
            row[side]["all_seconds"] = [m["seconds"] for m in measured]
        old, new = row["baseline"], row["this tree"]
        if (old["tracks"], old["track_length_histogram"]) != (new["tracks"], new["track_length_histogram"]):
            raise RuntimeError(f"{size} images: the two sides built different tracks")
        row["time_ratio"] = new["seconds"] / old["seconds"]
        row["rss_ratio"] = new["peak_rss_mb"] / old["peak_rss_mb"]
        row["write"] = {mode: measure_write(database, mode) for mode in ("copy", "rows")}
        rows.append(row)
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
    """Per size: the dry run's wall seconds, seconds of reading + tracks and peak RSS (baseline, this tree,
    ratios), then each write mode's seconds, bytes written and peak extra disk."""
    print(
        f"{'images':>7} {'observations':>12} {'matches':>10} {'db MB':>6} | {'old s':>6} {'read+tr':>7} "
        f"{'MB':>6} | {'new s':>6} {'read+tr':>7} {'MB':>6} | {'time x':>6} {'RSS x':>6}"
    )
    for r in rows:
        old, new = r["baseline"], r["this tree"]
        print(
            f"{r['images']:>7} {r['track_observations']:>12} {r['verified_matches']:>10} "
            f"{r['database_bytes'] / 1e6:>6.0f} | {old['seconds']:>6.1f} {sum(old['phases'].values()):>7.1f} "
            f"{old['peak_rss_mb']:>6.0f} | {new['seconds']:>6.1f} {sum(new['phases'].values()):>7.1f} "
            f"{new['peak_rss_mb']:>6.0f} | {r['time_ratio']:>6.2f} {r['rss_ratio']:>6.2f}"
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
    parser.add_argument("--baseline", default="e9750a2", help="commit whose client is compared")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "bench_scale")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--repeats", type=int, default=2, help="runs per side and size; the fastest counts")
    parser.add_argument(
        "--no-descriptors", dest="descriptors", action="store_false", help="generate no descriptors"
    )
    args = parser.parse_args()
    main(
        [int(s) for s in args.sizes.split(",")],
        args.baseline,
        args.work,
        args.json,
        args.repeats,
        args.descriptors,
    )
