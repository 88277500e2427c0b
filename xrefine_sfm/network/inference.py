"""Running the network over many keypoints: batching, threads, device, precision.

Two entry points, both plain arrays in and out:
- ``refine_pair``: the official two-image API (keypoints of image 1 and 2, same count), used for parity
  with the published model and as the "official recipe" baseline.
- ``refine_tracks``: the n-view path; every member of a track moves towards its track's fixed reference, the
  reference patch encoded once per batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .. import XRefineError
from ..refinement.options import at_least, option, positive
from .model import XRefineNet
from .patches import extract_patches, patch_base, patches_to_tensor

# Member keypoints per forward pass. On CPU the activations should stay in the caches: about 9k tokens
# (measured on a 2-core Xeon: small, 9 tokens a patch, is fastest at 1024 patches; large, 25 tokens, at 256-512;
# four times as many is ~1.5x slower per patch). A GPU wants far larger batches.
CPU_TOKENS_PER_BATCH = 9216
DEFAULT_BATCH_SIZE_CUDA = 32768
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
_LOW_PRECISION = {"bf16": torch.bfloat16, "fp16": torch.float16}


def cpu_has_native_bf16() -> bool:
    """Whether oneDNN runs bf16 convolutions in hardware (AMX tiles): there they are ~4.5x faster than fp32;
    elsewhere bf16 is emulated and slower, so ``auto`` keeps fp32."""
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)  # torch >= 2.3
    return bool(probe and probe())


def resolve_device(name: str) -> torch.device:
    """ "cpu", "cuda[:N]" or "auto" (cuda when torch sees one) as a torch device, refusing a missing GPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise XRefineError(f"--device {name!r}: use cpu, cuda, cuda:N or auto") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise XRefineError("--device cuda was asked for but torch sees no CUDA device")
    return device


@dataclass
class InferenceOptions:
    """How to run the network; batch size, device and threads never change the result beyond float rounding,
    a low ``precision`` changes it by about a hundredth of a pixel."""

    batch_size: int | None = option(
        None,
        type=int,
        check=positive,
        help=f"keypoints per network call; unset: {CPU_TOKENS_PER_BATCH // 9} (small model) or "
        f"{CPU_TOKENS_PER_BATCH // 25} (large) on CPU, {DEFAULT_BATCH_SIZE_CUDA} on CUDA",
    )
    device: str = option(
        "cpu",
        choices=("cpu", "cuda", "auto"),
        check_choices=False,  # the library also takes cuda:N (resolve_device checks it)
        help="where the network runs (auto: cuda when available)",
    )
    threads: int | None = option(
        None,
        type=int,
        check=at_least(1, "must be at least 1 (leave it out for torch's choice)"),
        help="torch CPU threads (at least 1); unset: torch's choice",
    )
    # Attention and soft-argmax always run in fp32; only "fp32" reproduces the official model to float rounding.
    precision: str = option(
        "auto",
        choices=PRECISIONS,
        help="precision of the network's convolutions (attention always fp32). auto: bf16 on "
        "CPUs with AMX (about 4x faster convolutions, deltas change by ~0.01 px), else fp32; "
        "fp32 reproduces the official model exactly; fp16 is for CUDA",
    )

    def resolve_device(self) -> torch.device:
        return resolve_device(self.device)

    def resolved_precision(self, device: torch.device) -> str:
        """``precision`` with ``auto`` decided for this device: "fp32", "bf16" or "fp16"."""
        if self.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {self.precision!r}; choose from {', '.join(PRECISIONS)}")
        if self.precision == "auto":
            return "bf16" if device.type == "cpu" and cpu_has_native_bf16() else "fp32"
        if self.precision == "fp16" and device.type != "cuda":
            raise ValueError("precision fp16 needs --device cuda; on CPU use bf16 (AMX) or fp32")
        return self.precision

    def compute_dtype(self, device: torch.device) -> torch.dtype | None:
        """The encoder's low-precision dtype, or None for full precision."""
        return _LOW_PRECISION.get(self.resolved_precision(device))

    def resolved_batch_size(self, device: torch.device, model: XRefineNet) -> int:
        if self.batch_size:
            return self.batch_size
        if device.type == "cuda":
            return DEFAULT_BATCH_SIZE_CUDA
        return max(1, CPU_TOKENS_PER_BATCH // model.config.score_size**2)


def prepare(model: XRefineNet, options: InferenceOptions) -> tuple[XRefineNet, torch.device, torch.dtype]:
    device = options.resolve_device()
    if options.threads:
        torch.set_num_threads(options.threads)
    dtype = next(model.parameters()).dtype
    return model.to(device=device).eval(), device, dtype


@torch.inference_mode()
def refine_tracks(
    model: XRefineNet,
    reference_patches: np.ndarray,
    member_patches: np.ndarray,
    member_track: np.ndarray,
    options: InferenceOptions | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Deltas [M, 2] (float32, pixels from each member's pixel centre) and confidences [M] in [0, 1].

    ``reference_patches`` [T, C, 11, 11], ``member_patches`` [M, C, 11, 11] (uint8 or float in [0, 1]),
    ``member_track`` [M] the track (row of ``reference_patches``) of each member. Members of one track should
    be contiguous so that a batch needs each reference once.
    """
    options = options or InferenceOptions()
    model, device, dtype = prepare(model, options)
    batch_size = options.resolved_batch_size(device, model)
    compute_dtype = options.compute_dtype(device) if dtype == torch.float32 else None  # f64: exact work
    member_track = np.asarray(member_track, dtype=np.int64)
    num = len(member_track)
    deltas = np.empty((num, 2), np.float32)
    confidence = np.empty(num, np.float32)
    for start in range(0, num, batch_size):
        stop = min(start + batch_size, num)
        tracks, local = np.unique(member_track[start:stop], return_inverse=True)
        out = model.refine_members(
            patches_to_tensor(reference_patches[tracks], dtype).to(device),
            patches_to_tensor(member_patches[start:stop], dtype).to(device),
            torch.from_numpy(local.reshape(-1)).to(device),
            compute_dtype,
        )
        deltas[start:stop] = out.delta.float().cpu().numpy()
        confidence[start:stop] = out.confidence.float().cpu().numpy()
    return deltas, confidence


def image_to_tensor(image: np.ndarray, normalized: bool = True) -> torch.Tensor:
    """[H, W] or [H, W, 3] (RGB) uint8 -> [C, H, W] float32 (u8 / 255 unless ``normalized`` is False)."""
    arr = np.asarray(image)
    chw = arr[None] if arr.ndim == 2 else np.moveaxis(arr, -1, 0)
    tensor = torch.from_numpy(np.ascontiguousarray(chw)).float()
    return tensor / 255.0 if normalized else tensor


@torch.inference_mode()
def refine_pair(
    model: XRefineNet,
    image1: torch.Tensor,
    image2: torch.Tensor,
    keypoints1: np.ndarray,
    keypoints2: np.ndarray,
    options: InferenceOptions | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The official two-view computation: refined (keypoints1, keypoints2), same dtype as the input.

    Images are ``[C, H, W]`` tensors in the range the model expects. Each keypoint is snapped to its pixel
    centre and moved by the delta; with the ``second`` head keypoint 1 is returned unchanged (not snapped).
    """
    options = options or InferenceOptions()
    model, device, dtype = prepare(model, options)
    kp1, kp2 = np.asarray(keypoints1), np.asarray(keypoints2)
    p1 = extract_patches(image1.to(dtype), kp1)
    p2 = extract_patches(image2.to(dtype), kp2)
    batch_size = options.resolved_batch_size(device, model)
    d1, d2 = [], []
    for start in range(0, len(kp1), batch_size):
        a, b = model(p1[start : start + batch_size].to(device), p2[start : start + batch_size].to(device))
        d1.append(a.cpu().double().numpy())
        d2.append(b.cpu().double().numpy())
    delta1 = np.concatenate(d1) if d1 else np.zeros((0, 2))
    delta2 = np.concatenate(d2) if d2 else np.zeros((0, 2))
    out_dtype = kp1.dtype if np.issubdtype(kp1.dtype, np.floating) else np.float64
    # Add in the keypoints' precision, as the published model does.
    r2 = patch_base(kp2).astype(out_dtype) + delta2.astype(out_dtype)
    r1 = (
        kp1.astype(out_dtype, copy=True)
        if model.head == "second"
        else (patch_base(kp1).astype(out_dtype) + delta1.astype(out_dtype))
    )
    return r1, r2
