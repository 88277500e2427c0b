"""Refinement on a Dask cluster (``refine --dask-scheduler`` / ``--dask-workers``): the client plans shards,
the workers refine them, the client merges their results for the engine to write.

- The client connects before the database is copied (an unreachable scheduler writes nothing), sends the
  network to each worker once (``NetworkPlugin``: the weights travel with it, so workers need no copy of
  them) and submits shards a few at a time (``shards.shard_work`` reads only their keypoints), so the
  client never holds all of them at once.
- A worker refines a shard as this process refines a database (the engine hands over its
  ``_refine_passes``, run on the shard's own run; this module does not import the engine, which imports it),
  reading the images from ``--image-path``, which every worker must see at that path.
- A worker that dies: Dask gives its shards to the others (up to ``distributed.scheduler.allowed-failures``
  deaths per shard). Each node's result comes from its one shard, so the merged result is the same bytes
  whatever ran where, in whatever order. A client that dies: nothing was written (the engine writes at the
  end, atomically).
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .. import XRefineError, logger

try:
    import dask
    import distributed
except ModuleNotFoundError as err:  # the optional extra
    raise XRefineError(
        f"--dask-scheduler and --dask-workers need Dask's distributed ({err.name} is not installed): "
        "pip install 'xrefine-sfm[dask]'"
    ) from None

from ..network.model import XRefineNet
from .cluster_options import ClusterOptions
from .refine_options import RefineOptions
from .report import RefinementReport
from .run_context import RunContext
from .shards import MergedShards, ShardResult, ShardStats, ShardWork, planned, shard_stats, shard_work

# engine._refine_passes: a shard's run and a label -> its Refinement (moved, new_xy, confidence, kept)
RefinePasses = Callable[[RunContext, str], Any]
IN_FLIGHT_PER_THREAD = 2  # shards queued per worker thread: each has the next one waiting, no more


class NetworkPlugin(distributed.WorkerPlugin):
    """The network, unpickled once on each worker (and on workers that join later); every shard task of
    the run finds it by ``name``."""

    def __init__(self, model: XRefineNet, name: str):
        self.model, self.name = model, name


def refine_shard(
    work: ShardWork, image_path: Path, options: RefineOptions, plugin: str, refine_passes: RefinePasses
) -> ShardResult:
    """On a worker: refine one shard with the worker's network, as one process would refine it alone."""
    worker = distributed.get_worker()
    if options.inference.threads is None:  # the worker's threads are its cores: torch's and decoding's
        options = replace(options, inference=replace(options.inference, threads=worker.state.nthreads))
    device = options.inference.resolve_device()
    report = RefinementReport(
        database="",
        output=None,
        image_path=str(image_path),
        options={},
        weights=None,
        device=str(device),
        precision=options.inference.resolved_precision(device),
    )
    model = worker.plugins[plugin].model
    run = RunContext(work.tracks, work.contents, work.images, image_path, work.scales, model, options, report)
    refinement = refine_passes(run, f"shard {work.index}")
    confidence = np.full(len(work.tracks), np.nan, np.float32)
    confidence[~work.tracks.is_reference] = refinement.confidence
    stats = replace(shard_stats(report), worker=worker.address)
    new_xy = refinement.new_xy.astype(np.float32)  # as the database stores them: half the bytes back
    return ShardResult(work.index, refinement.moved, new_xy, confidence, refinement.kept, stats)


# Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, which also stops glibc from raising its
# mmap threshold: every large numpy/torch temporary of a shard is then mapped and unmapped anew. Unset for
# the local clusters started here, one worker refines 132,713 track keypoints in 18.7 s instead of 31.5 s
# (pipelines/bench_workers.py, docs/cluster.md); workers started elsewhere: see docs/cluster.md.
LOCAL_TRIM_KEY = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"
# Dask's statistical profiler samples every thread's stack every 10 ms on the worker's event loop: a worker
# of one thread spent about a fifth of its CPU on it and on the stalls it caused (21.6 -> 16.5 CPU s for
# the same 12 shards; docs/cluster.md). The local clusters started here run without it.
LOCAL_PROFILE_KEY = "distributed.worker.profile.enabled"


def start_local_cluster(workers: int) -> distributed.LocalCluster:
    """A cluster of ``workers`` single-threaded worker processes on this machine, as ``--dask-workers``
    starts it (without Dask's trim threshold and profiler; the benchmarks start theirs here too)."""
    # Read by each worker's nanny as it starts, here (the nanny hands its config to the worker).
    with dask.config.set({LOCAL_TRIM_KEY: None, LOCAL_PROFILE_KEY: False}):
        return distributed.LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # any free port: 8787 may be taken
            silence_logs=logging.CRITICAL,  # a shard's error reaches the client as one line
        )


class DaskRefiner:
    """A connected Dask client (and the local cluster it started, if any) that refines runs shard by shard."""

    def __init__(self, client: distributed.Client, options: ClusterOptions, where: str):
        self.client, self.options, self.where = client, options, where

    @classmethod
    @contextmanager
    def connect(cls, options: ClusterOptions) -> Iterator[DaskRefiner]:
        """The cluster of ``options``: a local one of ``dask_workers`` processes, started here and closed on
        exit, or the scheduler at ``dask_scheduler`` (one line and exit 2 when it cannot be reached)."""
        if options.dask_workers is not None:
            with start_local_cluster(options.dask_workers) as cluster, distributed.Client(cluster) as client:
                yield cls(
                    client,
                    options,
                    f"a local cluster of {options.dask_workers} worker{'s' if options.dask_workers > 1 else ''}",
                )
            return
        try:
            client = distributed.Client(options.dask_scheduler, timeout=options.dask_timeout)
        except (OSError, TimeoutError, ValueError) as err:
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise XRefineError(
                f"--dask-scheduler {options.dask_scheduler}: cannot reach it ({reason})"
            ) from None
        with client:
            yield cls(client, options, f"the Dask cluster at {options.dask_scheduler}")

    def refine(
        self, run: RunContext, label: str, refine_passes: RefinePasses
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every shard of ``run`` refined on the cluster by ``refine_passes`` (``engine._refine_passes``) and
        merged, under one progress bar over shards: (moved, new_xy, confidence, kept) of ``Refinement``."""
        plan, planning = planned(run.tracks, self.options.shard_size)
        logger.info(
            "%d shards of about %d track keypoints; each image decoded by %.2f shards on average",
            len(plan),
            self.options.shard_size,
            plan.decodes_per_image,
        )
        token = uuid.uuid4().hex[:12]  # this run's keys: other runs may share the cluster
        plugin = f"xrefine-network-{token}"
        worker_options = replace(run.options, quiet=True)  # a worker's bar would only clutter its log
        self.client.register_plugin(NetworkPlugin(run.model, plugin))
        nodes: dict[int, np.ndarray] = {}  # of the shards out
        merged = MergedShards(run.tracks)
        pending = distributed.as_completed()
        submitted = 0

        def submit_more() -> None:
            nonlocal submitted
            threads = sum(self.client.nthreads().values()) or 1
            while submitted < len(plan) and pending.count() < IN_FLIGHT_PER_THREAD * threads:
                work = shard_work(run, plan, submitted)
                nodes[submitted] = work.nodes
                pending.add(
                    self.client.submit(
                        refine_shard,
                        work,
                        run.image_path,
                        worker_options,
                        plugin,
                        refine_passes,
                        key=f"xrefine-shard-{token}-{submitted}",
                        pure=False,
                    )
                )
                submitted += 1

        try:
            with (
                run.report.timed("cluster"),
                tqdm(
                    total=len(plan), desc=f"refining {label}", unit="shard", disable=run.options.quiet
                ) as progress,
            ):
                submit_more()
                for future in pending:
                    result = _result(future)
                    merged.add(nodes.pop(result.index), result)
                    progress.update()
                    submit_more()
        finally:
            pending.clear()  # on an error: the shards still out are released
            if self.client.status == "running":
                self.client.unregister_worker_plugin(plugin)
        refined = merged.finish(run.report)
        self._record(run.report, planning, list(merged.stats.values()))
        return refined

    def _record(self, report: RefinementReport, planning: dict, results: list[ShardStats]) -> None:
        """Where the run ran, in the report; the workers' device and precision replace the client's."""
        devices = sorted({r.device for r in results})
        precisions = sorted({r.precision for r in results})
        if len(devices) > 1 or len(precisions) > 1:
            logger.warning(
                "workers ran on %s in %s: results differ from one kind of worker to another by float rounding",
                ", ".join(devices),
                ", ".join(precisions),
            )
        if results:
            report.device, report.precision = ", ".join(devices), ", ".join(precisions)
        per_worker: dict[str, int] = {}
        for r in results:
            per_worker[r.worker] = per_worker.get(r.worker, 0) + 1
        report.cluster = {
            "where": self.where,
            **planning,
            "worker_seconds": {
                phase: round(sum(r.seconds.get(phase, 0.0) for r in results), 3)
                for phase in ("decode_patches", "inference")
            },
            "shards_per_worker": dict(sorted(per_worker.items())),
        }


def _result(future: distributed.Future) -> ShardResult:
    """The shard's result; a shard whose workers kept dying is one line."""
    try:
        return future.result()
    except distributed.KilledWorker as err:
        raise XRefineError(
            f"a shard's workers died while refining it ({err}); see the workers' logs (memory limit?)"
        ) from None
