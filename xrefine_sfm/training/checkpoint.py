"""Resumable training state: model, optimizer, step, random generators, history, in one file per run.

Written to a temporary name and renamed, so an interruption while saving keeps the previous checkpoint.
Loaded with ``weights_only=True``: the file holds tensors and plain Python values only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import XRefineError

CHECKPOINT_NAME = "last.ckpt"


@dataclass
class TrainState:
    step: int = 0
    seconds: float = 0.0  # training wall time so far, over all pieces of the run
    best_score: float = float("inf")
    best_step: int = -1
    history: list[dict] = field(default_factory=list)  # one row per validation
    rng_state: dict = field(default_factory=dict)  # numpy bit generator state (batch sampling, augmentation)


def save_checkpoint(
    path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer, state: TrainState, config: dict
) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(
        {
            "model": {k: v.cpu() for k, v in model.state_dict().items()},
            "optimizer": _to_cpu(optimizer.state_dict()),
            "step": state.step,
            "seconds": state.seconds,
            "best_score": state.best_score,
            "best_step": state.best_step,
            "history": state.history,
            "rng_state": state.rng_state,
            "torch_rng": torch.get_rng_state(),
            "config": config,
        },
        tmp,
    )
    tmp.replace(path)


def _to_cpu(value):
    """The optimizer's state with every tensor on the CPU: a checkpoint written on a GPU resumes anywhere."""
    if isinstance(value, torch.Tensor):
        return value.cpu()
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_to_cpu(v) for v in value]
    return value


def load_checkpoint(
    path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer
) -> tuple[TrainState, dict]:
    """Restore model, optimizer and torch RNG in place; returns the training state and the run's config."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise XRefineError(f"{path}: no checkpoint to resume from") from None
    except Exception as err:
        raise XRefineError(f"{path}: unreadable checkpoint: {str(err).splitlines()[0][:200]}") from None
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    torch.set_rng_state(ckpt["torch_rng"])
    state = TrainState(
        step=ckpt["step"],
        seconds=ckpt["seconds"],
        best_score=ckpt["best_score"],
        best_step=ckpt["best_step"],
        history=ckpt["history"],
        rng_state=ckpt["rng_state"],
    )
    return state, ckpt["config"]


def generator_from_state(state: dict, seed: int) -> np.random.Generator:
    """The numpy generator of a run: fresh from ``seed``, or continued from a saved state."""
    rng = np.random.default_rng(seed)
    if state:
        rng.bit_generator.state = state
    return rng
