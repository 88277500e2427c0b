"""Running the network over many keypoints: batching, threads, device, precision.

Two entry points, both plain arrays in and out:
- ``refine_pair``: the official two-image API (keypoints of image 1 and 2, same count), used for parity
  with the published model and as the "official recipe" baseline.
- ``refine_tracks``: the n-view path; every member of a track moves towards its track's fixed reference, the
  reference patch encoded once per batch.
"""

from __future__ import annotations

import numpy as np
import torch

from .inference_options import InferenceOptions as InferenceOptions
from .inference_options import resolve_device as resolve_device
from .model import XRefineNet
from .patches import extract_patches, patch_base, patches_to_tensor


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
