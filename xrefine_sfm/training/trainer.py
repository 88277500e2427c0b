"""The training loop: Adam with warm-up and cosine decay, periodic validation, checkpoints, resume.

A run lives in one folder (outside the repository): ``last.ckpt`` (full state, for ``--resume``),
``best.pt``/``best.json`` (the best validated weights in the package's format, no optimizer state),
``snapshots/step_N.pt`` (the weights at every validation, ~0.4 MB each), ``curve.csv`` and ``curve.png``. Batches are drawn with a seeded numpy generator whose state is part of the
checkpoint, so an interrupted run resumed from its last checkpoint continues exactly as if never stopped.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .. import XRefineError, logger
from ..network.inference import resolve_device
from ..network.model import XRefineNet
from ..network.weights import load_weights, save_weights
from .batches import training_batch
from .checkpoint import CHECKPOINT_NAME, TrainState, generator_from_state, load_checkpoint, save_checkpoint
from .curves import plot, write_csv
from .init import initialise
from .losses import CHARBONNIER_EPS, endpoint_loss, sampson_loss
from .samples import DETECTED_KINDS, KINDS, REAL_KINDS, SampleSet
from .validation import summarise

LOSSES = ("epe", "sampson")
# The loss of the samples from real photos: "epipolar" counts only the error across the epipolar line, the
# part of a depth-based label that the track's depth error cannot move.
REAL_LOSSES = ("epe", "epipolar")
REFERENCE_TARGETS = ("centre", "exact")
# Settings a resumed run may change; everything else must match the checkpoint.
RESUMABLE_CHANGES = ("steps", "checkpoint_every", "bf16")
FAR_DETECTION_PX = 2.0  # detected members that start at least this far from their truth count as far


@dataclass(frozen=True)
class TrainConfig:
    head: str = "second"
    variant: str = "small"
    loss: str = "epe"
    # Charbonnier eps of the end-point loss (px): quadratic below, linear above. Small = median-seeking and
    # robust; larger weights the 0.5-2 px errors more (1.0 and 3.0 did not improve the two-view tail).
    loss_eps: float = CHARBONNIER_EPS
    # With the epe loss: the loss of the real-photo samples (REAL_KINDS); the others keep the whole end point.
    real_loss: str = "epe"
    # Second-only head: "centre" = the member goes to the correspondence of the reference's pixel centre,
    # "exact" = to the correspondence of the sub-pixel reference (which the network cannot see).
    reference_target: str = "centre"
    steps: int = 6000
    batch_size: int = 2048
    lr: float = 1e-3
    warmup_steps: int = 200
    final_lr_fraction: float = 0.05
    checkpoint_every: int = 250
    augment: bool = True
    # Second-only head: fraction of samples trained with the reference patch cut by bilinear sampling at the
    # sub-pixel reference (``refine``'s default reference mode) and the exact correspondence as target.
    resampled_references: float = 0.0
    # Detected members that start >= FAR_DETECTION_PX from their truth are drawn this many times as often: they
    # are ~4 % of the detections in the cache, yet XFeat-like matches have many of them (see docs/experiments.md).
    far_detections_weight: int = 1
    # The same for the real-photo samples (REAL_KINDS); None = far_detections_weight. Their far members are the
    # least sure labels (a detection 2 px from its label is as likely a depth error), while the synthetic ones
    # keep the reach to far matches that a real share would otherwise dilute.
    real_far_detections_weight: int | None = None
    # Encoder and attention in bfloat16 autocast (~1.8x faster on CPUs with AMX/AVX-512-BF16); the score map and
    # soft-argmax stay float32, since bfloat16 would quantise the deltas to ~0.04 px. Validation is float32.
    bf16: bool = False
    seed: int = 0
    # Start from these weights (a shipped name or a path) instead of He initialisation: a further training
    # run with a fresh schedule, e.g. to continue a run whose cosine has decayed.
    init_weights: str | None = None

    def validate(self) -> None:
        if self.loss not in LOSSES:
            raise XRefineError(f"--loss {self.loss}: choose from {', '.join(LOSSES)}")
        if self.real_loss not in REAL_LOSSES:
            raise XRefineError(f"--real-loss {self.real_loss}: choose from {', '.join(REAL_LOSSES)}")
        if self.real_loss == "epipolar" and (self.head != "second" or self.loss != "epe"):
            raise XRefineError("--real-loss epipolar: only for the second-only head with the epe loss")
        if self.reference_target not in REFERENCE_TARGETS:
            raise XRefineError(
                f"--reference-target {self.reference_target}: choose from {', '.join(REFERENCE_TARGETS)}"
            )
        if not 0.0 <= self.resampled_references <= 1.0:
            raise XRefineError(f"--resampled-references {self.resampled_references}: must be between 0 and 1")
        if self.resampled_references and (self.head != "second" or self.loss != "epe"):
            raise XRefineError("--resampled-references: only for the second-only head with the epe loss")
        if self.far_detections_weight < 1:
            raise XRefineError(f"--far-detections-weight {self.far_detections_weight}: must be at least 1")
        if self.real_far_detections_weight is not None and self.real_far_detections_weight < 1:
            raise XRefineError(
                f"--real-far-detections-weight {self.real_far_detections_weight}: must be at least 1"
            )
        if not self.loss_eps > 0:
            raise XRefineError(f"--loss-eps {self.loss_eps}: must be positive")
        if self.steps < 1 or self.batch_size < 1 or self.checkpoint_every < 1:
            raise XRefineError("--steps, --batch-size and --checkpoint-every must be positive")


def lr_at(step: int, config: TrainConfig) -> float:
    """Linear warm-up to ``lr``, then cosine decay to ``final_lr_fraction * lr`` at ``steps``."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    progress = min(1.0, (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps))
    floor = config.final_lr_fraction
    return config.lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))


def targets(batch: dict[str, torch.Tensor], config: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth deltas (gt1, gt2) under the configured reference target."""
    if config.head == "second" and config.reference_target == "exact":
        return batch["offset1"], batch["gt2_exact"]
    return batch["gt1"], batch["gt2"]


def deltas(
    model: XRefineNet, patch1: torch.Tensor, patch2: torch.Tensor, bf16: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """The network's (delta1, delta2), optionally with the encoder and attention in bfloat16."""
    if not bf16:
        return model(patch1, patch2)
    with torch.autocast(patch1.device.type, dtype=torch.bfloat16):
        tokens1, tokens2 = model.exchange(model.encode(patch1), model.encode(patch2))
    delta2 = model.score_tokens(tokens2.float()).delta
    delta1 = torch.zeros_like(delta2) if model.head == "second" else model.score_tokens(tokens1.float()).delta
    return delta1, delta2


def objective(model: XRefineNet, batch: dict[str, torch.Tensor], config: TrainConfig) -> torch.Tensor:
    d1, d2 = deltas(model, batch["patch1"], batch["patch2"], config.bf16)
    gt1, gt2 = targets(batch, config)
    if config.loss == "sampson":
        x1 = batch["base1"] + (gt1 if config.head == "second" else d1)
        x2 = batch["base2"] + d2
        return sampson_loss(x1, x2, batch["essential"], batch["intrinsics1"], batch["intrinsics2"])
    if config.head == "second":
        return endpoint_loss(d2, gt2, config.loss_eps, batch.get("epipolar_normal"))
    return 0.5 * (endpoint_loss(d1, gt1, config.loss_eps) + endpoint_loss(d2, gt2, config.loss_eps))


def training_indices(samples: SampleSet, config: TrainConfig) -> np.ndarray:
    """Samples the loss can use (all for end-point losses, those with a pose for the epipolar one), far
    detections repeated ``far_detections_weight`` times, so that uniform draws from the result weight them."""
    index = np.flatnonzero(samples.pair >= 0) if config.loss == "sampson" else np.arange(len(samples))
    if len(index) == 0:
        raise XRefineError("no training samples usable with this loss (the Sampson loss needs posed scenes)")
    real = np.isin(samples.kind, [KINDS.index(k) for k in REAL_KINDS])
    if config.real_loss == "epipolar" and not (real & (samples.pair >= 0)).any():
        raise XRefineError(
            "--real-loss epipolar: no posed samples from real photos to use it on "
            "(give a cache of xrefine-sfm train-samples with --extra-cache)"
        )
    real_weight = config.far_detections_weight
    if config.real_far_detections_weight is not None:
        real_weight = config.real_far_detections_weight
    if config.far_detections_weight > 1 or real_weight > 1:
        detected = np.isin(samples.kind[index], [KINDS.index(k) for k in DETECTED_KINDS])
        far = detected & (np.linalg.norm(samples.gt2[index], axis=1) >= FAR_DETECTION_PX)
        far_real = far & real[index]
        index = np.concatenate(
            [index]
            + [index[far & ~far_real]] * (config.far_detections_weight - 1)
            + [index[far_real]] * (real_weight - 1)
        )
    return index


def draw_batch(
    samples: SampleSet, index: np.ndarray, rng: np.random.Generator, config: TrainConfig
) -> dict[str, torch.Tensor]:
    """The training batch of the samples at ``index``, prepared and augmented as ``config`` asks."""
    return training_batch(
        samples,
        index,
        rng,
        dihedral=config.augment and config.loss != "sampson",  # E lives in image coordinates: no transforms
        jitter=config.augment,
        resampled=config.resampled_references,
        epipolar_kinds=REAL_KINDS if config.real_loss == "epipolar" else (),
    )


def start_from(model: XRefineNet, weights: str) -> None:
    """Copy the weights of ``weights`` into ``model``, refusing another variant, and official weights, whose
    licence (AGPL-3.0) would pass to everything trained from them.

    The other head of the same variant is accepted: both heads have the same parameters and differ only in
    which score maps they read, so a two-view run can start from the second-only network's matching features.
    """
    source = load_weights(weights)
    if source.metadata.get("provenance", {}).get("kind") == "official":
        raise XRefineError(f"{weights}: official XRefine weights (AGPL-3.0) cannot seed our weights")
    if source.variant != model.variant:
        raise XRefineError(f"{weights}: is a {source.variant} network; this run trains a {model.variant} one")
    model.load_state_dict(source.state_dict())


def check_resume(saved: dict, config: TrainConfig, path: Path) -> None:
    current, defaults = asdict(config), asdict(TrainConfig())
    # A setting added after the checkpoint was written counts as its default there.
    changed = [k for k in current if k not in RESUMABLE_CHANGES and saved.get(k, defaults[k]) != current[k]]
    if changed:
        raise XRefineError(
            f"{path}: cannot resume with different {', '.join(changed)} "
            f"(checkpoint has {', '.join(f'{k}={saved.get(k, defaults[k])!r}' for k in changed)})"
        )


def train(
    config: TrainConfig,
    train_set: SampleSet,
    val_set: SampleSet,
    run_dir: Path,
    resume: bool = False,
    quiet: bool = False,
    time_limit_s: float | None = None,
    stop_after: int | None = None,
    provenance: dict | None = None,
    device: str = "cpu",
) -> TrainState:
    """Train until ``config.steps`` (or the time limit / ``stop_after`` steps of this call); returns the state.

    Validation, checkpoint and curve happen every ``checkpoint_every`` steps and when the call ends. Batches
    are drawn and augmented on the CPU and sent to ``device`` ("cpu", "cuda", "auto"); the device is not part
    of the run's configuration, so a run may be resumed on another one (checkpoints hold CPU tensors).
    """
    config.validate()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / CHECKPOINT_NAME
    torch.manual_seed(config.seed)
    model = initialise(XRefineNet(config.variant, config.head)).train()
    if config.init_weights is not None:
        start_from(model, config.init_weights)
    target = resolve_device(device)
    model.to(target)  # after the seeded initialisation, so a run starts from the same weights on any device
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    if resume:
        state, saved = load_checkpoint(ckpt_path, model, optimizer)
        check_resume(saved, config, ckpt_path)
        logger.info(f"resumed {ckpt_path} at step {state.step}")
    elif ckpt_path.exists():
        raise XRefineError(
            f"{ckpt_path}: the run folder already holds a checkpoint "
            "(pass --resume to continue it, or choose another --run-dir)"
        )
    else:
        state = TrainState()
    rng = generator_from_state(state.rng_state, config.seed)
    index = training_indices(train_set, config)

    def checkpoint(train_loss: float) -> None:
        metrics = summarise(model, val_set)
        state.history.append(
            {
                "step": state.step,
                "seconds": round(state.seconds, 1),
                "lr": lr_at(state.step, config),
                "train_loss": train_loss,
                **metrics,
            }
        )
        weights_provenance = {
            **(provenance or {}),
            "config": asdict(config),
            "step": state.step,
            "validation": metrics,
        }
        save_weights(model, run_dir / "snapshots" / f"step_{state.step:06d}.pt", weights_provenance)
        if metrics["score"] < state.best_score:
            state.best_score, state.best_step = metrics["score"], state.step
            save_weights(model, run_dir / "best.pt", weights_provenance)
        state.rng_state = rng.bit_generator.state
        save_checkpoint(ckpt_path, model, optimizer, state, asdict(config))
        write_csv(run_dir / "curve.csv", state.history)
        plot(run_dir / "curve.png", state.history, f"XRefine {config.variant} {config.head} ({config.loss})")
        logger.info(
            f"step {state.step}: loss {train_loss:.4f}, "
            + ", ".join(
                f"{k} {v:.3f}" for k, v in metrics.items() if k.endswith("after_median") or k == "score"
            )
        )

    if not state.history:
        checkpoint(float("nan"))
    started, steps_this_call, losses = time.perf_counter(), 0, []
    last_time = started
    bar = tqdm(
        total=config.steps,
        initial=state.step,
        disable=quiet,
        desc=f"train {config.head}",
        mininterval=1.0 if sys.stderr.isatty() else 30.0,
    )
    while state.step < config.steps:
        for group in optimizer.param_groups:
            group["lr"] = lr_at(state.step, config)
        batch = draw_batch(train_set, index[rng.integers(0, len(index), config.batch_size)], rng, config)
        if target.type != "cpu":
            batch = {k: v.to(target, non_blocking=True) for k, v in batch.items()}
        loss = objective(model, batch, config)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        state.step += 1
        steps_this_call += 1
        now = time.perf_counter()
        state.seconds += now - last_time
        last_time = now
        bar.update(1)
        bar.set_postfix(
            loss=f"{np.mean(losses[-50:]):.4f}", lr=f"{lr_at(state.step, config):.1e}", refresh=False
        )
        out_of_time = time_limit_s is not None and now - started >= time_limit_s
        done = (
            state.step >= config.steps
            or out_of_time
            or (stop_after is not None and steps_this_call >= stop_after)
        )
        if state.step % config.checkpoint_every == 0 or done:
            checkpoint(float(np.mean(losses)))
            losses = []
            last_time = time.perf_counter()  # validation time is not training time
        if done:
            break
    bar.close()
    return state
