"""Refinement on a Dask cluster (issue 35): the same keypoints as one process, the same bytes whatever the
number of workers or a worker killed mid-run, image-local shards, and one clear line when the cluster
cannot be used. Real local clusters (worker processes), the real network, real databases and images."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import distributed  # the dask extra, in dev: make venv installs it
import numpy as np
import pycolmap
import pytest
from conftest import build_planar_scene
from test_refine_errors import refine_error

from xrefine_sfm.cli import main
from xrefine_sfm.refinement import shards
from xrefine_sfm.refinement.engine import refine_database
from xrefine_sfm.refinement.report import RefinementReport
from xrefine_sfm.refinement.shards import plan_shards
from xrefine_sfm.refinement.tracks import Tracks

SHARD_SIZE = 400  # track keypoints: 7 shards of the scene below


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """8 rendered views of a plane, 2,746 track keypoints."""
    return build_planar_scene(tmp_path_factory.mktemp("dask_scene"), "grid", 8, 640, 480, seed=3)


def keypoints(path: Path) -> dict[int, np.ndarray]:
    with pycolmap.Database.open(path) as db:
        return {im.image_id: db.read_keypoints(im.image_id) for im in db.read_all_images()}


@pytest.fixture(scope="module")
def one_process(scene, tmp_path_factory):
    """The scene refined by this process, one thread: the reference every cluster run is held to."""
    out = tmp_path_factory.mktemp("one") / "refined.db"
    report = refine_database(scene.database, scene.image_dir, out, threads=1, quiet=True)
    return report, keypoints(out)


def max_difference(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> float:
    assert a.keys() == b.keys()
    return max(float(np.abs(a[i].astype(np.float64) - b[i]).max()) for i in a)


def identical(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(a[i].tobytes() == b[i].tobytes() for i in a)


COUNTS = ("keypoints_refined", "keypoints_gated", "swapped_checked", "keypoints_dissimilar", "num_tracks")


@pytest.fixture(scope="module")
def two_workers(scene, tmp_path_factory):
    """The scene refined through the CLI on a local cluster of 2 workers: (stdout, report, keypoints)."""
    folder = tmp_path_factory.mktemp("two")
    args = ["refine", "--database", str(scene.database), "--image-path", str(scene.image_dir)]
    args += ["--output", str(folder / "refined.db"), "--threads", "1", "--quiet", "--dask-workers", "2"]
    args += ["--shard-size", str(SHARD_SIZE), "--report", str(folder / "report.json")]
    capture = io.StringIO()
    with contextlib.redirect_stdout(capture):
        assert main(args) == 0
    report = json.loads((folder / "report.json").read_text())
    return capture.getvalue(), report, keypoints(folder / "refined.db")


@pytest.mark.slow  # starts a local cluster (worker processes: about 10 s each)
def test_one_and_two_workers_write_the_same_bytes_as_one_process_within_1e4_px(
    scene, one_process, two_workers, tmp_path
):
    reference, expected = one_process
    printed, written, second = two_workers
    one = tmp_path / "one_worker.db"
    report = refine_database(
        scene.database, scene.image_dir, one, threads=1, quiet=True, dask_workers=1, shard_size=SHARD_SIZE
    )
    assert "refined on a local cluster of 2 workers: 7 shards" in printed
    assert written["cluster"]["shards"] == report.cluster["shards"] == 7
    assert sum(written["cluster"]["shards_per_worker"].values()) == 7
    assert len(report.cluster["shards_per_worker"]) == 1
    assert report.cluster["where"] == "a local cluster of 1 worker"
    for name in COUNTS:
        assert getattr(report, name) == written[name] == getattr(reference, name), name
    first = keypoints(one)
    assert identical(first, second)
    assert max_difference(first, expected) <= 1e-4
    assert max_difference(first, keypoints(scene.database)) > 0.5  # it did refine


@pytest.mark.slow  # starts a local cluster (worker processes: about 10 s each)
def test_a_worker_killed_mid_shard_has_its_shard_retried_and_the_result_unchanged(
    scene, one_process, tmp_path
):
    """A local cluster of 2 workers; the first worker seen refining a shard is killed (SIGKILL) then. The
    scheduler gives that shard to the other worker (or to the restarted one); the bytes are those of the
    cluster runs without a kill."""
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        pids = client.run(os.getpid)
        killed: list[str] = []

        def kill_first_busy_worker() -> None:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                for address, keys in client.processing().items():
                    shards = [k for k in keys if str(k).startswith("xrefine-shard-")]
                    if shards:
                        os.kill(pids[address], signal.SIGKILL)
                        killed.append(str(shards[0]))
                        return
                time.sleep(0.005)

        killer = threading.Thread(target=kill_first_busy_worker)
        killer.start()
        out = tmp_path / "killed.db"
        report = refine_database(
            scene.database,
            scene.image_dir,
            out,
            threads=1,
            quiet=True,
            dask_scheduler=cluster.scheduler_address,
            shard_size=SHARD_SIZE,
        )
        killer.join()
        assert killed, "no shard was seen running"
        processing = [t for t in cluster.scheduler.story(killed[0]) if t[2] == "processing"]
        assert len(processing) >= 2  # sent to a worker, lost with it, sent again
    assert report.cluster["shards"] == 7
    assert max_difference(keypoints(out), one_process[1]) <= 1e-4
    again = tmp_path / "again.db"
    refine_database(
        scene.database, scene.image_dir, again, threads=1, quiet=True, dask_workers=1, shard_size=SHARD_SIZE
    )
    assert identical(keypoints(out), keypoints(again))


def sequence_tracks(num_images: int, seed: int) -> tuple[Tracks, np.ndarray]:
    """Tracks along a sequence of images (as a video or a walk around a building): each of 60 points per
    image is seen by 2-6 consecutive images from there on. Image ids are shuffled, so id order says nothing
    of which images see the same points. Returns the tracks and each image id's place in the sequence."""
    rng = np.random.default_rng(seed)
    image_of_place = rng.permutation(num_images) + 1
    starts = np.repeat(np.arange(num_images - 5), 60)
    lengths = rng.integers(2, 7, len(starts))
    label = np.repeat(np.arange(len(starts)), lengths)
    place = (
        np.repeat(starts, lengths) + np.arange(len(label)) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    )
    image = image_of_place[place]
    keypoint = np.zeros(len(label), np.int64)
    for i in np.unique(image):
        keypoint[image == i] = np.arange((image == i).sum())
    tracks = Tracks.from_labels(image, keypoint, label, np.ones(len(label), np.int64))
    tracks.select_references("degree")
    place_of_image = np.empty(num_images + 1, np.int64)
    place_of_image[image_of_place] = np.arange(num_images)
    return tracks, place_of_image


def test_shards_cover_every_track_once_and_decode_each_image_about_once():
    tracks, _ = sequence_tracks(300, seed=0)
    plan = plan_shards(tracks, 2000)
    every = np.concatenate(plan.tracks)
    assert np.array_equal(np.sort(every), np.arange(tracks.num_tracks))
    sizes = np.array([tracks.lengths[s].sum() for s in plan.tracks])
    assert (np.abs(sizes[:-1] - 2000) < 6).all()  # a shard ends with the track over its mark
    # A shard of 2,000 track keypoints holds the tracks centred on about 2000 / 240 = 8.3 images in sequence,
    # whose tracks reach up to 5 images beyond them: about (8.3 + 5) / 8.3 = 1.6 decodes per image. Tracks
    # in id order (lowest image id first) touch images all over the sequence.
    assert plan.decodes_per_image < 1.7
    naive = np.array_split(np.arange(tracks.num_tracks), len(plan))
    image_index = np.unique(tracks.image_id, return_inverse=True)[1]
    naive_decodes = sum(
        len(np.unique(image_index[np.concatenate([np.arange(*tracks.offsets[[t, t + 1]]) for t in s])]))
        for s in naive
    )
    assert naive_decodes / plan.images > 2 * plan.decodes_per_image


def test_the_plan_depends_only_on_the_tracks():
    """Rebuilt tracks give the same shards (nothing of the process, the time or a cluster goes in)."""
    first = plan_shards(sequence_tracks(120, seed=1)[0], 1000)
    second = plan_shards(sequence_tracks(120, seed=1)[0], 1000)
    assert len(first) == len(second) > 3
    assert all(np.array_equal(a, b) for a, b in zip(first.tracks, second.tracks))


def test_the_plan_is_the_same_whatever_the_chunks_of_nodes(monkeypatch):
    """The planner goes through the nodes in chunks of whole tracks (bounded memory at 10^5 images): chunks
    of a few nodes give the shards and decodes of one chunk."""
    tracks, _ = sequence_tracks(120, seed=2)
    whole = plan_shards(tracks, 1000)
    monkeypatch.setattr(shards, "_NODE_CHUNK", 7)  # smaller than some tracks: chunks end at track ends
    chunked = plan_shards(tracks, 1000)
    assert len(chunked) == len(whole) > 3 and chunked.decodes == whole.decodes
    assert all(np.array_equal(a, b) for a, b in zip(whole.tracks, chunked.tracks))


def test_the_merged_results_take_14_bytes_per_track_keypoint_and_keep_the_written_bytes():
    """The client holds every shard's result until the write: at 10^5 images, 147.5 M track keypoints.
    Positions come back and stay in float32, the type the database stores, so the write rounds nothing
    more (it did float64 -> float32 itself): 14 bytes per track keypoint instead of 22 (3.3 -> 2.1 GB)."""
    tracks, _ = sequence_tracks(120, seed=4)
    plan = plan_shards(tracks, 1000)
    rng = np.random.default_rng(5)
    exact = rng.uniform(0, 8000, (len(tracks), 2))  # float64 full-resolution positions, as passes give
    merged = shards.MergedShards(tracks)
    placed = []
    for index in rng.permutation(len(plan)):  # in any order: each node belongs to one shard
        nodes = shards._shard_nodes(tracks, plan.tracks[index])
        moved = np.flatnonzero(rng.random(len(nodes)) < 0.4)
        placed.append(nodes[moved])
        stats = shards.ShardStats(dict.fromkeys(shards.SUMMED, 0), {}, {}, "cpu", "fp32")
        xy = exact[nodes[moved]].astype(np.float32)  # what refine_shard returns
        confidence = np.zeros(len(nodes), np.float32)
        merged.add(
            nodes, shards.ShardResult(int(index), moved, xy, confidence, np.ones(len(nodes), bool), stats)
        )
    held = (merged.moves, merged.new_xy, merged.confidence, merged.kept)
    assert sum(a.nbytes for a in held) == 14 * len(tracks)
    moved, new_xy, _, _ = merged.finish(
        RefinementReport("", None, "", {}, weights=None, device="cpu", precision="fp32")
    )
    assert np.array_equal(moved, np.sort(np.concatenate(placed)))
    # The bytes the write stores (engine._keypoints_change: astype(float32)) are those of the exact positions.
    assert new_xy.astype(np.float32).tobytes() == exact[moved].astype(np.float32).tobytes()


def test_a_dry_run_with_a_cluster_option_plans_the_shards_and_starts_no_cluster(
    scene, tmp_path, capsys, monkeypatch
):
    """`refine --dry-run --dask-workers 2`: the shards the run would refine (7 of the scene, as the cluster
    runs above cut it), in the report and the summary; no cluster (distributed cannot even be imported) and
    nothing written."""
    monkeypatch.setitem(sys.modules, "distributed", None)
    monkeypatch.delitem(sys.modules, "xrefine_sfm.refinement.dask_runner", raising=False)
    database = tmp_path / "db.db"
    shutil.copy(scene.database, database)
    before = database.read_bytes()
    args = ["refine", "--database", str(database), "--image-path", str(scene.image_dir), "--dry-run"]
    args += ["--dask-workers", "2", "--shard-size", str(SHARD_SIZE), "--report", str(tmp_path / "r.json")]
    assert main(args) == 0
    cluster = json.loads((tmp_path / "r.json").read_text())["cluster"]
    assert cluster["shards"] == 7 and cluster["shard_size"] == SHARD_SIZE
    assert 1 < cluster["decodes_per_image"] <= 7
    assert "a cluster would refine 7 shards of about 400 track keypoints" in capsys.readouterr().out
    assert database.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db.db", "r.json"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_scheduler_is_one_line_exit_2_and_nothing_written(grid_db, capsys, tmp_path):
    address = f"tcp://127.0.0.1:{free_port()}"
    message = refine_error(
        capsys, grid_db.database, grid_db.image_dir, "--dask-scheduler", address, "--dask-timeout", "1"
    )
    assert f"--dask-scheduler {address}: cannot reach it" in message


def test_both_cluster_options_are_refused(grid_db, capsys):
    message = refine_error(
        capsys,
        grid_db.database,
        grid_db.image_dir,
        "--dask-scheduler",
        "tcp://127.0.0.1:1",
        "--dask-workers",
        "2",
    )
    assert "--dask-scheduler and --dask-workers: give one" in message


def test_without_distributed_the_cluster_options_say_what_to_install(grid_db, capsys, monkeypatch):
    """A clone without the dask extra: ``distributed`` cannot be imported (None in sys.modules is how
    Python itself marks a module that must not import)."""
    monkeypatch.setitem(sys.modules, "distributed", None)
    monkeypatch.delitem(sys.modules, "xrefine_sfm.refinement.dask_runner", raising=False)
    message = refine_error(capsys, grid_db.database, grid_db.image_dir, "--dask-workers", "2")
    assert "pip install 'xrefine-sfm[dask]'" in message


@pytest.mark.slow  # starts a local cluster (worker processes: about 10 s each)
def test_a_killed_client_leaves_the_database_as_it_was_and_no_workers(scene, tmp_path, read_db):
    """SIGKILL of `refine --dask-workers 1` while its shards are out: the database in place holds its
    original keypoints, no backup was made, and the local cluster's processes end with their parent."""
    import psutil

    run = scene.copy_to(tmp_path / "run")
    before = run.database.read_bytes()
    command = [sys.executable, "-m", "xrefine_sfm", "refine", "--database", str(run.database)]
    command += ["--image-path", str(run.image_dir), "--threads", "1", "--dask-workers", "1"]
    command += ["--shard-size", str(SHARD_SIZE)]
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    for line in proc.stderr:
        if "shards of about" in line:  # the plan is made, the shards go out
            break
    children = psutil.Process(proc.pid).children(recursive=True)
    assert children  # the cluster's worker process
    proc.kill()
    proc.wait()
    gone, alive = psutil.wait_procs(children, timeout=30)
    for orphan in alive:
        orphan.kill()
    assert not alive, [p.cmdline() for p in alive]
    assert run.database.read_bytes() == before
    assert not Path(f"{run.database}.bak").exists()


@pytest.mark.slow  # starts a local cluster (worker processes: about 10 s each)
def test_an_image_a_worker_cannot_decode_is_one_line_and_nothing_written(scene, tmp_path, capfd):
    """The client only checks that the images exist; a worker that cannot decode one fails its shard, and
    the run ends with that worker's message as the one line on stderr (the local cluster's own logs, which
    told it with a traceback, are silenced), exit 2, the database untouched."""
    images = tmp_path / "images"
    shutil.copytree(scene.image_dir, images)
    broken = sorted(images.iterdir())[0]
    broken.write_bytes(b"not a PNG")
    run = scene.copy_to(tmp_path / "run")
    before = run.database.read_bytes()
    args = ["refine", "--database", str(run.database), "--image-path", str(images), "--quiet"]
    args += ["--threads", "1", "--dask-workers", "1", "--shard-size", str(SHARD_SIZE)]
    capfd.readouterr()
    assert main(args) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert err == [
        f"xrefine-sfm refine: error: {broken}: cannot decode the image (truncated, corrupt or not an image)"
    ], err
    assert run.database.read_bytes() == before
    assert sorted(p.name for p in run.database.parent.iterdir()) == [run.database.name]


@pytest.mark.slow  # starts a local cluster
def test_local_workers_keep_glibcs_own_trim_threshold_and_run_no_profiler(monkeypatch):
    """Dask's nanny gives workers MALLOC_TRIM_THRESHOLD_=65536 (its default config), which pins glibc's mmap
    threshold too and made one worker take 31.5 s where one process took 17.6 (bench_workers.py). The
    local cluster that --dask-workers starts must not pass it on, and must leave the config as it was.
    (A nanny of Dask's defaults also sets it in its own process, which the workers of later clusters
    inherit, as they would a value the user set: this test starts from an environment without it.)"""
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    import dask

    from xrefine_sfm.refinement.cluster_options import ClusterOptions
    from xrefine_sfm.refinement.dask_runner import LOCAL_PROFILE_KEY, LOCAL_TRIM_KEY, DaskRefiner

    with DaskRefiner.connect(ClusterOptions(dask_workers=1)) as refiner:
        seen = refiner.client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
        profiling = refiner.client.run(lambda: dask.config.get(LOCAL_PROFILE_KEY))
    assert list(seen.values()) == [None]
    # Dask's profiler (every thread's stack every 10 ms) took about a fifth of a one-thread worker's CPU.
    assert list(profiling.values()) == [False]
    assert dask.config.get(LOCAL_TRIM_KEY) == 65536  # the caller's config is untouched
    assert dask.config.get(LOCAL_PROFILE_KEY) is True
