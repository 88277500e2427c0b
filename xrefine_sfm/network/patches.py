"""11x11 patches around keypoints, cut exactly as the XRefine network was trained to see them.

Convention (COLMAP's, which is also XRefine's): pixel (i, j) covers [i, i+1) x [j, j+1), so its centre is at
(i + 0.5, j + 0.5). The patch is centred on pixel ``trunc(kp)`` clamped into the image, the image is zero
padded, and pixels are copied (no interpolation). The network's delta is measured from that pixel's centre,
so a refined keypoint is ``floor(kp) + 0.5 + delta``.

All functions are vectorised over keypoints: one fancy-indexing gather per image, no Python loop per keypoint.
"""

from __future__ import annotations

import numpy as np
import torch

from .model import PATCH_SIZE

RADIUS = PATCH_SIZE // 2


def patch_centres(keypoints: np.ndarray, width: int, height: int) -> np.ndarray:
    """Integer centre pixel (x, y) of each keypoint's patch: trunc toward zero, clamped to the image."""
    centres = np.trunc(np.asarray(keypoints, dtype=np.float64)).astype(np.int64)
    np.clip(centres[:, 0], 0, width - 1, out=centres[:, 0])
    np.clip(centres[:, 1], 0, height - 1, out=centres[:, 1])
    return centres


def patch_base(keypoints: np.ndarray) -> np.ndarray:
    """Where the network's delta is added: the centre of the keypoint's pixel, floor(kp) + 0.5."""
    return np.floor(np.asarray(keypoints, dtype=np.float64)) + 0.5


def extract_patches(
    image: np.ndarray | torch.Tensor, keypoints: np.ndarray | torch.Tensor
) -> np.ndarray | torch.Tensor:
    """Cut ``[N, C, 11, 11]`` patches from ``image`` ([H, W], [H, W, C] numpy or [C, H, W] torch).

    Numpy images are channel-last (as cv2 and imageio read them, RGB order expected); torch images are
    channel-first (as the network takes them). The output keeps the input's type and dtype, so uint8 images
    give uint8 patches (a compact store) and float images float patches.
    """
    is_torch = isinstance(image, torch.Tensor)
    if is_torch:
        chw = image if image.ndim == 3 else image.unsqueeze(0)
    else:
        arr = np.asarray(image)
        chw = arr[None] if arr.ndim == 2 else np.moveaxis(arr, -1, 0)
    channels, height, width = chw.shape
    kps = keypoints.detach().cpu().numpy() if isinstance(keypoints, torch.Tensor) else keypoints
    centres = patch_centres(np.asarray(kps).reshape(-1, 2), width, height)
    offsets = np.arange(-RADIUS, RADIUS + 1)
    rows = centres[:, 1, None] + offsets  # [N, 11], may reach outside the image
    cols = centres[:, 0, None] + offsets
    # Pixels outside the image read as 0 (the zero padding of training) without copying a padded image.
    inside = ((rows >= 0) & (rows < height))[:, :, None] & ((cols >= 0) & (cols < width))[:, None, :]
    r = np.clip(rows, 0, height - 1)[:, :, None]
    c = np.clip(cols, 0, width - 1)[:, None, :]
    if is_torch:
        patches = chw[:, torch.from_numpy(r), torch.from_numpy(c)]  # [C, N, 11, 11]
        patches = patches * torch.from_numpy(inside).to(patches.dtype)
        return patches.permute(1, 0, 2, 3).contiguous()
    patches = chw[:, r, c] * inside.astype(chw.dtype)
    return np.ascontiguousarray(np.moveaxis(patches, 0, 1))


def patches_to_tensor(patches: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """uint8 patches -> float in [0, 1] (u8 / 255, as the official demo feeds the network); floats pass through."""
    tensor = torch.from_numpy(np.ascontiguousarray(patches))
    if tensor.dtype == torch.uint8:
        # Divide in float32 first: float64 parity needs the float32-rounded values, as the reference used.
        return (tensor.to(torch.float32) / 255.0).to(dtype)
    return tensor.to(dtype)


def patch_to_image(
    vectors: np.ndarray, step: np.ndarray | float = 1.0, angle: np.ndarray | float = 0.0
) -> np.ndarray:
    """``vectors`` [N, ..., 2] (x, y) in a resampled patch's pixels as image offsets: scaled by ``step`` [N]
    and turned by ``angle`` [N] radians (x toward y, as a detection's orientation). Both the sampling grid
    (``extract_patches_bilinear``) and the network's delta (``passes.place_members``) go through it."""
    v = np.asarray(vectors, np.float64)
    shape = (-1,) + (1,) * (v.ndim - 2)
    cos = (np.cos(angle) * np.asarray(step, np.float64) * np.ones(len(v))).reshape(shape)
    sin = (np.sin(angle) * np.asarray(step, np.float64) * np.ones(len(v))).reshape(shape)
    return np.stack([cos * v[..., 0] - sin * v[..., 1], sin * v[..., 0] + cos * v[..., 1]], axis=-1)


def _grid_offsets(
    num: int, step: np.ndarray | float, angle: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray]:
    """The image offsets (x, y) of each patch's samples from its centre, broadcastable to [N, 11, 11]. An
    upright grid stays separable (x [N, 1, 11], y [N, 11, 1]): sampling every reference is 3x faster so."""
    offsets = np.arange(-RADIUS, RADIUS + 1, dtype=np.float64)
    if not np.any(angle):
        spaced = offsets * np.reshape(step, (-1, 1))
        return spaced[:, None, :], spaced[:, :, None]
    grid = np.stack(np.broadcast_arrays(offsets[None, :], offsets[:, None]), axis=-1)  # [11, 11, (x, y)]
    turned = patch_to_image(np.broadcast_to(grid, (num, *grid.shape)), step, angle)
    return turned[..., 0], turned[..., 1]


def extract_patches_bilinear(
    image: np.ndarray,
    keypoints: np.ndarray,
    step: np.ndarray | float = 1.0,
    angle: np.ndarray | float = 0.0,
) -> np.ndarray:
    """``[N, C, 11, 11]`` float32 patches whose centre is exactly at each sub-pixel keypoint.

    ``step`` [N] (or one number) is each patch's sample spacing in image pixels: 1 is the image's own scale,
    2 shows twice the area (a member detected at twice its reference's scale, seen at the reference's).
    ``angle`` [N] (or one number, radians) turns the grid (``patch_to_image``): a member detected turned by
    ``angle`` against its reference appears as upright as the reference.

    The grid is the integer patch's grid moved by the keypoint's offset from its pixel centre, sampled with
    bilinear interpolation (zero outside the image). uint8 images give values in [0, 1] (u8 / 255, as
    ``patches_to_tensor``), so a keypoint at a pixel centre gives exactly the integer patch. Used for
    references, so the network aligns members to the reference itself rather than to the centre of the
    reference's pixel.
    """
    arr = np.asarray(image)
    hwc = arr[:, :, None] if arr.ndim == 2 else arr
    height, width, channels = hwc.shape
    kps = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    offsets = _grid_offsets(len(kps), step, angle)
    # Array coordinates of the samples: COLMAP x maps to column x - 0.5.
    xs = kps[:, 0, None, None] - 0.5 + offsets[0]  # [N, 11, 11], or [N, 1, 11] on an upright grid
    ys = kps[:, 1, None, None] - 0.5 + offsets[1]  # [N, 11, 11], or [N, 11, 1]
    x0, y0 = np.floor(xs).astype(np.int64), np.floor(ys).astype(np.int64)
    fx, fy = (xs - x0).astype(np.float32), (ys - y0).astype(np.float32)
    out = np.zeros((len(kps), 11, 11, channels), np.float32)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        rows = y0 + dy
        row_ok = (rows >= 0) & (rows < height)
        r = np.clip(rows, 0, height - 1)
        for dx, wx in ((0, 1 - fx), (1, fx)):
            cols = x0 + dx
            ok = row_ok & ((cols >= 0) & (cols < width))
            c = np.clip(cols, 0, width - 1)
            weight = wy * wx * ok
            out += hwc[r, c].astype(np.float32) * weight[..., None]
    if arr.dtype == np.uint8:
        out /= np.float32(255.0)
    return np.ascontiguousarray(np.moveaxis(out, -1, 1))
