"""Synthetic ETH3D-format scenes with exact ground truth, for testing and benchmarking refinement.

`generate_scene` renders a seeded indoor room or outdoor facade (images, COLMAP calibration, laser scans);
`SceneGroundTruth` reloads one and answers exact projection, back-projection and correspondence queries.
"""

from .generate import generate_scene
from .ground_truth import SceneGroundTruth

__all__ = ["generate_scene", "SceneGroundTruth"]
