"""What a refinement run did, as a dataclass, a JSON file (``--report``) and a short printed summary.

Compatibility: reports written before issue 25 held the options at its top level (``reference``, ``passes``,
``matches``...); they are now under ``options``, every option of ``RefineOptions`` (inference's flattened
in), so that a new option is recorded without an edit here. ``weights``, ``device`` and ``precision`` stay
at the top: what the run resolved them to.
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from eval_eth3d.outputs import write_atomically

CONFIDENCE_BINS = 10  # equal bins over [0, 1]
PHASES = ("read", "tracks", "decode_patches", "inference", "write")


@dataclass
class RefinementReport:
    """Counts are keypoints unless named otherwise; shifts are in full-resolution pixels.

    ``seconds`` holds the wall time of each phase. Decoding runs in threads alongside inference, so
    ``decode_patches`` is only the time the engine waited for images, not the decoders' total work.
    """

    database: str
    output: str | None
    image_path: str
    options: dict  # the run's options as given (RefineOptions, options.as_record)
    weights: str | None  # the file the network came from (None in a dry run)
    device: str  # where the network ran ("auto" decided)
    precision: str  # of the encoder's convolutions: fp32, bf16 or fp16 ("auto" decided)
    model_update: dict | None = None  # with --output-model: what was written (refine_model.ModelUpdate)
    num_images: int = 0
    images_skipped: list[str] = field(default_factory=list)
    num_pairs: int = 0
    num_tracks: int = 0
    track_length_histogram: dict[int, int] = field(default_factory=dict)
    keypoints_total: int = 0
    keypoints_in_tracks: int = 0
    keypoints_refined: int = 0
    keypoints_unchanged: int = 0  # references, keypoints in no track, keypoints of skipped images
    keypoints_gated: int = 0  # members kept in place by any gate (in every pass)
    references_moved: int = 0  # references snapped to their pixel centre (--reference-mode snap)
    keypoints_outside: int = 0  # matched keypoints outside their image (no patch to cut): left unrefined
    keypoints_rescaled: int = 0  # members refined on patches at their reference's scale (--max-scale-change)
    keypoints_rotated: int = (
        0  # members refined on patches turned to their reference's (--max-rotation-change)
    )
    swapped_checked: int = 0  # members the swapped run checked (last pass)
    keypoints_dissimilar: int = 0  # of those, kept: patch similarity below --min-similarity
    symmetric_shift_px_median: float | None = None  # --symmetric: median move back (working px, last pass)
    fused_edges: int = 0  # --fusion: network alignments the track solve used (last pass)
    fused_edges_downweighted: int = 0  # of those, down-weighted by the Huber loss (residual > 0.5 px)
    fused_residual_px_median: float | None = None  # median edge residual after the solve (working px)
    shift_px_median: float | None = None
    shift_px_p95: float | None = None
    shift_px_max: float | None = None
    confidence_histogram: dict[str, list] = field(
        default_factory=dict
    )  # of the last pass: {"edges", "counts"}
    seconds: dict[str, float] = field(default_factory=lambda: {p: 0.0 for p in PHASES})
    backup: str | None = None  # where the database before this run was kept (in place)
    backup_rows: bool = False  # the backup holds the keypoints rows replaced (--write rows), not the file
    written: bool = False  # False: a dry run, or a run in place that refined nothing (nothing was written)
    previous_runs: int = 0  # refinements recorded in the input database (its xrefine_runs table)
    # --dask-scheduler / --dask-workers: where it ran, its shards and the workers' summed seconds per phase
    # (``seconds`` holds the client's: ``cluster`` is the wait for the shards)
    cluster: dict | None = None

    @property
    def dry_run(self) -> bool:
        return self.options.get("dry_run", False)

    @property
    def tracks_from(self) -> str | None:
        """The model whose 3D points were the tracks (None: the database's matches)."""
        return self.options.get("tracks_from")

    def set_shifts(self, shifts: np.ndarray) -> None:
        if len(shifts):
            self.shift_px_median = float(np.median(shifts))
            self.shift_px_p95 = float(np.percentile(shifts, 95))
            self.shift_px_max = float(shifts.max())

    def set_confidence(self, confidence: np.ndarray) -> None:
        counts, edges = np.histogram(np.clip(confidence, 0, 1), bins=CONFIDENCE_BINS, range=(0.0, 1.0))
        self.confidence_histogram = {"edges": [round(float(e), 3) for e in edges], "counts": counts.tolist()}

    @contextmanager
    def timed(self, phase: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] = self.seconds.get(phase, 0.0) + time.perf_counter() - start

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self, path: Path) -> None:
        write_atomically(Path(path), json.dumps(self.to_dict(), indent=2) + "\n")

    def _kept(self) -> str:
        """Where this run kept what it replaced, and (rows) how to restore it."""
        if not self.backup_rows:
            return f"the database before this run kept as {self.backup}"
        return (
            f"its keypoints before this run kept in {self.backup}; restore them with `xrefine-sfm "
            f"restore-keypoints --database {self.database} --from {self.backup}`"
        )

    def summary(self) -> str:
        """A few lines for the terminal."""
        lengths = ", ".join(f"{k}: {v}" for k, v in sorted(self.track_length_histogram.items())[:8])
        more = " ..." if len(self.track_length_histogram) > 8 else ""
        lines = [
            f"{self.num_tracks} tracks over {self.num_images - len(self.images_skipped)} images "
            f"({self.keypoints_in_tracks} of {self.keypoints_total} keypoints; lengths {lengths}{more})"
            + (f", from the 3D points of {self.tracks_from}" if self.tracks_from else "")
        ]
        if self.images_skipped:
            lines.append(
                f"skipped {len(self.images_skipped)} missing images: {', '.join(self.images_skipped[:5])}"
                f"{' ...' if len(self.images_skipped) > 5 else ''}"
            )
        if self.dry_run:
            lines.append("dry run: nothing refined or written")
            if self.cluster:
                c = self.cluster
                lines.append(
                    f"a cluster would refine {c['shards']} shards of about {c['shard_size']} track keypoints, "
                    f"each image decoded by {c['decodes_per_image']:.2f} of them on average (planned in "
                    f"{c['planning_seconds']:.1f}s)"
                )
        else:
            passes = self.options["passes"]
            passes = f" in {passes} passes" if passes > 1 else ""
            lines.append(
                f"refined {self.keypoints_refined} keypoints{passes}, {self.keypoints_unchanged} unchanged "
                f"(reference mode {self.options['reference_mode']}; {self.keypoints_gated} members kept in "
                f"place by the gates; {self.references_moved} references moved)"
            )
            checks = [f"{self.keypoints_rescaled} refined at their reference's scale"]
            if self.keypoints_rotated:
                checks.append(f"{self.keypoints_rotated} turned to their reference's orientation")
            if self.swapped_checked:
                checks.append(
                    f"{self.keypoints_dissimilar} of {self.swapped_checked} checked by the swapped run "
                    "dissimilar to their reference"
                )
            if self.symmetric_shift_px_median is not None:
                checks.append(f"symmetric move back median {self.symmetric_shift_px_median:.3f} px")
            if self.fused_edges:
                checks.append(
                    f"fused solve: {self.fused_edges_downweighted} of {self.fused_edges} alignments "
                    f"down-weighted, median residual {self.fused_residual_px_median:.3f} px"
                )
            lines.append("gates: " + "; ".join(checks))
            if self.keypoints_outside:
                lines.append(f"{self.keypoints_outside} matched keypoints outside their image left unrefined")
            if self.shift_px_median is not None:
                lines.append(
                    f"shift median {self.shift_px_median:.3f} px, 95% {self.shift_px_p95:.3f} px, "
                    f"max {self.shift_px_max:.3f} px"
                )
            if self.cluster:
                c = self.cluster
                lines.append(
                    f"refined on {c['where']}: {c['shards']} shards, each image decoded by "
                    f"{c['decodes_per_image']:.2f} of them on average"
                )
            if self.written:
                lines.append(
                    f"written to {self.output or self.database}"
                    + (f" ({self._kept()})" if self.backup else "")
                )
            else:
                lines.append(f"nothing refined: {self.database} was not written")
        total = sum(self.seconds.values())
        lines.append(
            "time " + ", ".join(f"{k} {v:.1f}s" for k, v in self.seconds.items()) + f" (total {total:.1f}s)"
        )
        return "\n".join(lines)
