"""Weight averaging: the element-wise mean of networks fine-tuned from one start ("model soup").

Why: a short fine-tune on new data (the layered photo warps of ``layers.py``) gains where that data is
new and can lose what the start was good at (v9's fine-tune lost v8's reach on matches 3-4 px off).
Fine-tunes of one network stay in one basin of the loss, so the average of the state dicts is a working
network between them; second-only v9 is v8 and its fine-tune averaged 0.5 / 0.5. Averaging networks
trained from different starts gives garbage: the provenance names every parent so a reader can check.
Official checkpoints are refused, as by ``--init-weights``: their licence (AGPL-3.0) would pass to the average.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from pathlib import Path

import torch

from eval_eth3d.outputs import check_outputs

from .. import XRefineError
from ..network.model import XRefineNet
from ..network.weights import load_weights, save_weights, weights_path

FRACTION_TOLERANCE = 1e-6


def _checked_fractions(count: int, fractions: Sequence[float] | None) -> list[float]:
    if count < 2:
        raise XRefineError(f"averaging needs at least two weights files, got {count}")
    if fractions is None:
        return [1.0 / count] * count
    if len(fractions) != count:
        raise XRefineError(f"{len(fractions)} fractions for {count} weights files (give one per file)")
    if (
        not all(math.isfinite(f) and f > 0 for f in fractions)
        or abs(sum(fractions) - 1.0) > FRACTION_TOLERANCE
    ):
        raise XRefineError(f"fractions {list(fractions)} must be positive and sum to 1")
    return [float(f) for f in fractions]


@torch.no_grad()
def average_weights(specs: Sequence[str | Path], fractions: Sequence[float] | None = None) -> XRefineNet:
    """The network whose every tensor is ``sum(fraction_i * tensor_i)`` over ``specs`` (equal shares by default).

    All inputs must be ours (``.pt`` or shipped names), of one variant and head; the result is a copy of
    the first with the averaged tensors.
    """
    shares = _checked_fractions(len(specs), fractions)
    models = [load_weights(spec) for spec in specs]
    for spec, model in zip(specs, models):
        if model.metadata.get("provenance", {}).get("kind") == "official":
            raise XRefineError(
                f"{weights_path(spec)}: official XRefine weights (AGPL-3.0) cannot be averaged into ours"
            )
    first = models[0]
    for spec, model in zip(specs[1:], models[1:]):
        if (model.variant, model.head) != (first.variant, first.head):
            raise XRefineError(
                f"{weights_path(spec)}: a {model.variant} {model.head} network cannot be averaged with "
                f"{weights_path(specs[0])} ({first.variant} {first.head})"
            )
    states = [model.state_dict() for model in models]
    first.load_state_dict({key: sum(s * state[key] for s, state in zip(shares, states)) for key in states[0]})
    return first


def main(
    inputs: Sequence[str | Path],
    output: Path,
    fractions: Sequence[float] | None = None,
    overwrite: bool = False,
) -> Path:
    """Average ``inputs`` into ``output`` (.pt + .json sidecar naming every parent, its sha256 and share)."""
    output = Path(output)
    if output.is_dir():
        raise XRefineError(
            f"{output}: --output is a folder; name the weights file, e.g. {output / 'soup.pt'}"
        )
    output = output.with_suffix(".pt")
    sources = [weights_path(spec).resolve() for spec in inputs]
    check_outputs(
        [("--output", output), ("--output", output.with_suffix(".json"))],
        [("WEIGHTS", path) for source in sources for path in (source, source.with_suffix(".json"))],
        overwrite=overwrite,
        created=("--output",),
        error=XRefineError,
    )
    shares = _checked_fractions(len(inputs), fractions)
    model = average_weights(inputs, shares)
    parents = [
        {"weights": str(spec), "sha256": hashlib.sha256(source.read_bytes()).hexdigest(), "fraction": share}
        for spec, source, share in zip(inputs, sources, shares)
    ]
    provenance = {"kind": "element-wise average of the state dicts of its parents", "parents": parents}
    return save_weights(model, output, provenance)
