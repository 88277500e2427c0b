"""Loading and saving XRefine weights: official ``.pth`` checkpoints and our own format.

Our format is a plain torch state dict (``NAME.pt``) with a JSON sidecar (``NAME.json``) that records what the
official files do not: variant, head, patch size and provenance. Both kinds are loaded with
``torch.load(weights_only=True)`` so that no pickled code runs. Official checkpoints record neither variant nor
head: the variant comes from the tensors (large has three attention blocks), the head from the file name
(``*_adjust_only_second_keypoint.pth`` = second-only), with an explicit override for renamed files.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from .. import XRefineError
from .model import HEADS, PATCH_SIZE, VARIANT_CONFIGS, XRefineNet

SHIPPED_DIR = Path(__file__).parent.parent / "weights"
OFFICIAL_SECOND_ONLY_SUFFIX = "_adjust_only_second_keypoint"
FORMAT_VERSION = 1


def shipped_weights() -> dict[str, Path]:
    """Names of the weights that ship inside the package -> their state-dict files."""
    return {p.stem: p for p in sorted(SHIPPED_DIR.glob("*.pt")) if p.with_suffix(".json").exists()}


def _numpy_scalar_globals() -> list:
    # Official checkpoints hold `best_error` as a numpy float64 scalar; allow exactly the types it needs.
    core = getattr(np, "_core", None) or np.core
    return [(core.multiarray.scalar, "numpy.core.multiarray.scalar"), np.dtype, type(np.dtype(np.float64))]


def _torch_load(path: Path) -> object:
    try:
        with torch.serialization.safe_globals(_numpy_scalar_globals()):
            return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise XRefineError(f"{path}: weights file not found") from None
    except Exception as err:  # zip/pickle/EOF errors all mean the same thing to a user
        text = str(err).strip()
        if "Weights only load failed" in text:
            raise XRefineError(
                f"{path}: refused to load: it holds objects other than tensors "
                "(only plain state dicts are loaded, never pickled code)"
            ) from None
        first_line = text.splitlines()[0][:200] if text else type(err).__name__
        raise XRefineError(
            f"{path}: not a readable torch checkpoint (truncated or foreign file?): {first_line}"
        ) from None


def infer_variant(state_dict: dict[str, torch.Tensor]) -> str:
    blocks = {k.split(".")[1] for k in state_dict if k.startswith("cross_attn_patch_blocks.")}
    for name, config in VARIANT_CONFIGS.items():
        if len(blocks) == config.num_attention_blocks:
            return name
    raise ValueError(f"{len(blocks)} attention blocks match no known variant")


def build_model(state_dict: dict[str, torch.Tensor], variant: str, head: str, source: Path) -> XRefineNet:
    """Instantiate and fill the network, turning any key/shape mismatch into one clear error."""
    model = XRefineNet(variant=variant, head=head)
    expected = model.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    wrong = [
        f"{k} {tuple(state_dict[k].shape)} (expected {tuple(v.shape)})"
        for k, v in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing keys {missing[:4]}{' ...' if len(missing) > 4 else ''}")
    if unexpected:
        problems.append(f"unexpected keys {unexpected[:4]}{' ...' if len(unexpected) > 4 else ''}")
    if wrong:
        problems.append(f"wrong shapes {wrong[:3]}")
    if problems:
        raise XRefineError(f"{source}: not an XRefine {variant} state dict: {'; '.join(problems)}")
    check_finite(state_dict, source, "holds")
    model.load_state_dict({k: v.float() for k, v in state_dict.items()})
    return model.eval()


def check_finite(state_dict: dict[str, torch.Tensor], path: Path, verb: str) -> None:
    """A NaN or infinite parameter makes every output NaN: refinement would silently move nothing."""
    bad = [k for k, v in state_dict.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise XRefineError(
            f"{path}: {verb} non-finite parameters (NaN or inf) in {len(bad)} of {len(state_dict)} tensors, "
            f"e.g. {bad[0]}: not a usable network"
        )


def load_official(path: Path, head: str | None = None) -> XRefineNet:
    """An official ``.pth`` (dict with a ``model`` state dict, tensors saved on cuda:0)."""
    ckpt = _torch_load(path)
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("model"), dict):
        raise XRefineError(f"{path}: not an XRefine checkpoint (expected a dict with a 'model' state dict)")
    state = ckpt["model"]
    try:
        variant = infer_variant(state)
    except ValueError as err:
        raise XRefineError(f"{path}: {err}") from None
    if head is None:
        head = "second" if path.stem.endswith(OFFICIAL_SECOND_ONLY_SUFFIX) else "two-view"
    model = build_model(state, variant, head, path)
    model.metadata = {
        "variant": variant,
        "head": head,
        "patch_size": PATCH_SIZE,
        "source": str(path),
        "provenance": {"kind": "official", "epoch": ckpt.get("epoch"), "step": ckpt.get("step")},
    }
    return model


def load_ours(path: Path, head: str | None = None) -> XRefineNet:
    """Our format: state dict ``.pt`` + ``.json`` sidecar with variant/head/patch size/provenance."""
    sidecar = path.with_suffix(".json")
    if not sidecar.exists():
        raise XRefineError(
            f"{path}: no metadata sidecar {sidecar.name} next to it (expected our weights format)"
        )
    try:
        meta = json.loads(sidecar.read_text())
    except json.JSONDecodeError as err:
        raise XRefineError(f"{sidecar}: invalid JSON: {err}") from None
    for key in ("variant", "head", "patch_size"):
        if key not in meta:
            raise XRefineError(f"{sidecar}: metadata lacks {key!r}")
    if meta["patch_size"] != PATCH_SIZE:
        raise XRefineError(f"{sidecar}: patch size {meta['patch_size']} is not supported (only {PATCH_SIZE})")
    if meta["variant"] not in VARIANT_CONFIGS or meta["head"] not in HEADS:
        raise XRefineError(f"{sidecar}: unknown variant/head {meta['variant']!r}/{meta['head']!r}")
    state = _torch_load(path)
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise XRefineError(f"{path}: not a state dict of tensors")
    model = build_model(state, meta["variant"], head or meta["head"], path)
    model.metadata = {**meta, "head": model.head, "source": str(path)}
    return model


def weights_path(spec: str | Path) -> Path:
    """The file behind a weights spec: a shipped name's file, else the spec as a path."""
    return shipped_weights().get(str(spec), Path(spec).expanduser())


def load_weights(spec: str | Path, head: str | None = None) -> XRefineNet:
    """Weights by shipped name, path to our ``.pt`` format, or path to an official ``.pth``.

    ``head`` ("second" / "two-view") overrides what the file says or its name implies.
    """
    if head is not None and head not in HEADS:
        raise XRefineError(f"unknown head {head!r}; choose from {', '.join(HEADS)}")
    path = weights_path(spec)
    if not path.exists():
        names = ", ".join(shipped_weights()) or "none ship with this version"
        raise XRefineError(
            f"{path}: weights not found (pass a path to an official .pth or to our .pt "
            f"format, or a shipped name: {names})"
        )
    if path.is_dir():
        raise XRefineError(f"{path}: is a folder, not a weights file (.pt of ours or an official .pth)")
    if path.stat().st_size == 0:
        raise XRefineError(f"{path}: the weights file is empty (0 bytes; an interrupted copy?)")
    if path.suffix == ".pth":
        return load_official(path, head)
    return load_ours(path, head)


def save_weights(model: XRefineNet, path: str | Path, provenance: dict | None = None) -> Path:
    """Write ``path`` (.pt state dict) and its JSON sidecar; the sidecar records the file's sha256."""
    path = Path(path).with_suffix(".pt")
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().float().contiguous() for k, v in model.state_dict().items()}
    check_finite(state, path, "refused to write")
    torch.save(state, path)
    meta = {
        "format_version": FORMAT_VERSION,
        "variant": model.variant,
        "head": model.head,
        "patch_size": PATCH_SIZE,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "provenance": provenance or {},
    }
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n")
    return path
