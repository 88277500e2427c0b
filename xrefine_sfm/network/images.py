"""Reading images the way the network was trained to see them: RGB uint8, at a bounded working resolution.

The network converts RGB to gray itself (0.299/0.587/0.114 in float), so images are decoded in colour and
converted from OpenCV's BGR order. EXIF orientation is ignored, as COLMAP does: keypoints refer to the
stored pixel grid. Large images are shrunk with area averaging to a long edge of at most ``max_edge``
pixels; keypoints then scale by the same per-axis factor (COLMAP convention: x_work = x * w_work / w).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .. import XRefineError

READ_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


def check_image_folder(path: Path) -> None:
    """One clear error for an image folder that is missing or is a file, before any work."""
    if not path.exists():
        raise XRefineError(f"{path}: image folder not found")
    if not path.is_dir():
        raise XRefineError(f"{path}: is a file, not the folder of the images")


def working_size(width: int, height: int, max_edge: int) -> tuple[int, int]:
    """(width, height) with the long edge at most ``max_edge`` (0: full resolution)."""
    if max_edge <= 0 or max(width, height) <= max_edge:
        return width, height
    scale = max_edge / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def load_image(path: Path, size: tuple[int, int], work_size: tuple[int, int]) -> np.ndarray:
    """[h_work, w_work, 3] RGB uint8; ``size`` (w, h) is what the image's camera says it must be."""
    try:
        data = np.fromfile(path, np.uint8)
    except OSError as err:
        raise XRefineError(f"{path}: cannot read the image ({err.strerror or err})") from None
    image = cv2.imdecode(data, READ_FLAGS) if len(data) else None
    if image is None:
        raise XRefineError(f"{path}: cannot decode the image (truncated, corrupt or not an image)")
    height, width = image.shape[:2]
    if (width, height) != tuple(size):
        raise XRefineError(
            f"{path}: the image is {width}x{height} but its camera in the database says {size[0]}x{size[1]}"
        )
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if tuple(work_size) != (width, height):
        image = cv2.resize(image, tuple(work_size), interpolation=cv2.INTER_AREA)
    return image


def missing_images(image_path: Path, names: list[str]) -> list[str]:
    """The names that are not files under ``image_path``."""
    return [name for name in names if not (image_path / name).is_file()]
