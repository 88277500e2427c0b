"""Where the network runs when it is not this process: the options of a Dask cluster (``refine --dask-*``).

Kept apart from ``RefineOptions`` (which nests them) and free of ``distributed``, so that ``refine --help``
and the option checks work without the ``dask`` extra. How the work is cut into shards never depends on the
cluster (``shards.plan_shards``), so neither option changes what is refined.
"""

from __future__ import annotations

from dataclasses import dataclass

from .. import XRefineError
from .options import at_least, option, positive

DEFAULT_SHARD_SIZE = 100_000  # track keypoints per shard: under a minute of one CPU core
DEFAULT_TIMEOUT = 20.0  # seconds to reach the scheduler


@dataclass
class ClusterOptions:
    """A Dask cluster to refine on: an existing one (``dask_scheduler``) or one started here
    (``dask_workers``); neither set: this process refines, as without the ``dask`` extra."""

    dask_scheduler: str | None = option(
        None,
        type=str,
        cli="cluster",
        help="refine on this running Dask cluster (e.g. tcp://HOST:8786; needs xrefine-sfm[dask] here and "
        "on the workers, and --image-path at the same path on every worker). The client builds the tracks, "
        "the workers refine them shard by shard (a worker that dies has its shards retried on the others) "
        "and the client writes the result in one atomic step; the keypoints do not depend on the number of "
        "workers. See docs/cluster.md (SLURM, GPU workers)",
    )
    dask_workers: int | None = option(
        None,
        type=int,
        cli="cluster",
        check=at_least(1, "must be at least 1"),
        help="start a local Dask cluster of this many worker processes (one shard at a time each, --threads "
        "torch threads each; Dask's default is 1) and refine on it as on --dask-scheduler",
    )
    shard_size: int = option(
        DEFAULT_SHARD_SIZE,
        cli="cluster",
        check=at_least(100, "must be at least 100 track keypoints"),
        help="track keypoints per shard (whole tracks, grouped so that each image is decoded by few shards); "
        "the same for any number of workers, so the result does not depend on it beyond float rounding",
    )
    dask_timeout: float = option(
        DEFAULT_TIMEOUT,
        cli="cluster",
        check=positive,
        help="seconds to wait for --dask-scheduler to answer before giving up (exit 2, nothing written)",
    )

    def check(self) -> None:
        if self.dask_scheduler is not None and self.dask_workers is not None:
            raise XRefineError(
                "--dask-scheduler and --dask-workers: give one (an existing cluster, or one started here)"
            )

    @property
    def enabled(self) -> bool:
        return self.dask_scheduler is not None or self.dask_workers is not None
