"""Shared fixtures. Reference material (official checkpoints, golden vectors) is found through
XREFINE_REFERENCE_DIR; with XREFINE_REQUIRE_REFERENCE=1 (set by .ci/run) its absence fails instead of skipping."""

from __future__ import annotations

import os
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, always)
import pytest

OFFICIAL_CHECKPOINTS = {
    "small_general": "xrefine_small_general.pth",
    "small_aos": "xrefine_small_general_adjust_only_second_keypoint.pth",
    "large_general": "xrefine_large_general.pth",
    "large_aos": "xrefine_large_general_adjust_only_second_keypoint.pth",
}


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    value = os.environ.get("XREFINE_REFERENCE_DIR")
    path = Path(value) if value else None
    if path is None or not (path / "weights").is_dir() or not (path / "golden").is_dir():
        message = f"XREFINE_REFERENCE_DIR={value!r} does not hold weights/ and golden/"
        if os.environ.get("XREFINE_REQUIRE_REFERENCE") == "1":
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def official_weights(reference_dir: Path) -> dict[str, Path]:
    """Model key (as used in the golden files) -> official checkpoint path."""
    return {key: reference_dir / "weights" / name for key, name in OFFICIAL_CHECKPOINTS.items()}
