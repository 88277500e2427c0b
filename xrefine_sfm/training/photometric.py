"""Photometric changes between the two views of a photo warp: exposure, gamma, noise, blur, JPEG.

Every change acts on each pixel symmetrically about itself (the blur is a centred Gaussian), so none moves
image content and the geometric targets stay exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PhotoChange:
    gain: float  # exposure multiplier
    gamma: float
    blur_sigma: float  # px, 0 = none
    noise_sigma: float  # in [0, 1] intensity
    jpeg_quality: int  # 0 = no JPEG round trip

    @classmethod
    def sample(cls, rng: np.random.Generator) -> PhotoChange:
        return cls(
            gain=float(np.exp(rng.uniform(np.log(0.6), np.log(1.5)))),
            gamma=float(np.exp(rng.uniform(np.log(0.7), np.log(1.4)))),
            blur_sigma=float(rng.uniform(0.3, 1.0)) if rng.random() < 0.6 else 0.0,
            noise_sigma=float(rng.uniform(0.0, 0.02)),
            jpeg_quality=int(rng.integers(40, 96)) if rng.random() < 0.6 else 0,
        )


def apply(image: np.ndarray, change: PhotoChange, rng: np.random.Generator) -> np.ndarray:
    """uint8 image (gray or RGB) -> changed uint8 image of the same shape."""
    x = image.astype(np.float32) / 255.0
    x = np.clip(x * change.gain, 0.0, 1.0) ** change.gamma
    if change.blur_sigma > 0:
        x = cv2.GaussianBlur(x, (0, 0), change.blur_sigma, borderType=cv2.BORDER_REFLECT)
    x = x + change.noise_sigma * rng.standard_normal(x.shape, dtype=np.float32)
    out = (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if change.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, change.jpeg_quality])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).reshape(out.shape)
    return out
