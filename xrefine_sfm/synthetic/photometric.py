"""Per-image camera effects, seeded: auto-exposure with a random bias, white balance, vignetting, mild
optical blur and signal-dependent sensor noise. All are symmetric about each pixel, so none shifts
image content: they make matching realistic without touching the geometry.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from .cameras import PinholeCamera


@dataclass(frozen=True)
class Photometric:
    exposure: float  # target mean brightness of the developed image
    white_balance: tuple[float, float, float]  # RGB gains
    vignetting: float  # relative fall-off at the image corners
    blur_sigma: float  # Gaussian optical blur, pixels
    read_noise: float  # noise standard deviation at black, in [0, 1] intensity
    shot_noise: float  # noise variance per unit intensity

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Photometric:
        return cls(
            exposure=float(rng.uniform(0.36, 0.5)),
            white_balance=tuple(float(g) for g in rng.uniform(0.92, 1.08, 3)),
            vignetting=float(rng.uniform(0.1, 0.3)),
            blur_sigma=float(rng.uniform(0.3, 0.55)),
            read_noise=float(rng.uniform(0.003, 0.008)),
            shot_noise=float(rng.uniform(2e-4, 8e-4)),
        )

    def todict(self) -> dict:
        return asdict(self)


def develop(
    radiance: np.ndarray, params: Photometric, camera: PinholeCamera, rng: np.random.Generator
) -> np.ndarray:
    """Turn a linear radiance image (H, W, 3) into the 8-bit RGB image the camera would record."""
    image = radiance * (params.exposure / max(float(radiance.mean()), 1e-6))
    image = image * np.asarray(params.white_balance, np.float32)
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float32) + 0.5
    r2 = ((xs - camera.cx) ** 2 + (ys - camera.cy) ** 2) / (0.25 * (camera.width**2 + camera.height**2))
    image *= (1.0 - params.vignetting * r2)[:, :, None]
    image = cv2.GaussianBlur(image, (0, 0), params.blur_sigma, borderType=cv2.BORDER_REFLECT)
    sigma = np.sqrt(params.read_noise**2 + params.shot_noise * np.clip(image, 0.0, 1.0))
    image = image + sigma * rng.standard_normal(image.shape, dtype=np.float32)
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
