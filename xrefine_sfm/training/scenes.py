"""Synthetic scenes for training, validation and benchmarking: which seeds, rendered once into a cache.

The three splits use disjoint seed ranges, so validation and benchmark scenes are never seen in training.
A scene folder counts as rendered only once its ``ground_truth/scene.json`` exists (the generator writes it
last), so an interrupted render is simply redone.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .. import XRefineError, logger
from ..synthetic import SceneGroundTruth, generate_scene
from .keypoints import descriptor_matches, detect
from .pairs import ViewPair, to_gray_u8

# Seeds of each split start here; scene k of a split gets seed base + k, the preset alternates.
SPLIT_SEED_BASE = {"train": 1000, "val": 2000, "bench": 3000}
PRESET_CYCLE = ("indoor", "outdoor")
WIDTH_CYCLE = (640, 800, 960)  # moderate sizes keep rendering fast and vary the texture scale
# Laser scans are not needed for training; the coarsest step the generator accepts makes them free.
SCAN_STEP_DEG = 5.0
MIN_OVERLAP = 0.2  # fraction of source pixels with a visible correspondence for a pair to count


@dataclass(frozen=True)
class SceneSpec:
    preset: str
    seed: int
    num_images: int
    width: int

    @property
    def name(self) -> str:
        return f"{self.preset}_{self.seed}_{self.width}"


def split_specs(split: str, num_scenes: int, num_images: int, width: int | None = None) -> list[SceneSpec]:
    """The scenes of a split; ``width`` None cycles through moderate widths."""
    base = SPLIT_SEED_BASE[split]
    return [
        SceneSpec(
            PRESET_CYCLE[k % 2], base + k, num_images, width or WIDTH_CYCLE[(k // 2) % len(WIDTH_CYCLE)]
        )
        for k in range(num_scenes)
    ]


def render_scenes(scene_root: Path, specs: list[SceneSpec], quiet: bool = True) -> list[Path]:
    """Render every scene not yet in ``scene_root``; returns the scene folders in ``specs`` order."""
    folders = []
    for spec in tqdm(specs, desc="render scenes", disable=quiet):
        folder = scene_root / spec.name
        if not (folder / "ground_truth" / "scene.json").exists():
            logger.info(f"rendering scene {spec.name} ({spec.num_images} images)")
            generate_scene(
                folder,
                preset=spec.preset,
                num_images=spec.num_images,
                width=spec.width,
                seed=spec.seed,
                quiet=True,
                scan_step_deg=SCAN_STEP_DEG,
                overwrite=True,
            )
        folders.append(folder)
    return folders


def overlapping_pairs(
    gt: SceneGroundTruth, min_overlap: float = MIN_OVERLAP, grid: int = 24
) -> list[tuple[str, str, float]]:
    """Ordered (src, dst, overlap) pairs whose overlap (visible fraction of a pixel grid of src) is large enough."""
    pairs = []
    for src in gt.image_names:
        cam = gt.camera(src)
        xs = (np.arange(grid) + 0.5) * cam.width / grid
        ys = (np.arange(grid) + 0.5) * cam.height / grid
        xy = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
        for dst in gt.image_names:
            if dst != src:
                overlap = float(gt.correspondences(src, xy, dst)[1].mean())
                if overlap >= min_overlap:
                    pairs.append((src, dst, overlap))
    return pairs


def relative_pose(gt: SceneGroundTruth, src: str, dst: str) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with x_dst = R x_src + t in camera coordinates."""
    R1, t1 = gt.cam_from_world(src)
    R2, t2 = gt.cam_from_world(dst)
    R = R2 @ R1.T
    return R, t2 - R @ t1


def essential_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """E = [t]x R, so that x_dst^T E x_src = 0 for normalised camera coordinates."""
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ R


def read_gray(gt: SceneGroundTruth, name: str) -> np.ndarray:
    image = cv2.imread(str(gt.scene_dir / "images" / name), cv2.IMREAD_COLOR)
    if image is None:
        raise XRefineError(f"{gt.scene_dir / 'images' / name}: cannot read the image")
    return to_gray_u8(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def scene_view_pair(
    gt: SceneGroundTruth,
    src: str,
    dst: str,
    grays: dict[str, np.ndarray],
    detections: dict[str, tuple[np.ndarray, np.ndarray]],
    detector: str = "sift",
) -> ViewPair:
    """One ordered pair of a rendered scene with ``detector``'s keypoints and matches; ``grays``/``detections``
    (keypoints, descriptors) are per-image caches filled on demand."""
    for name in (src, dst):
        if name not in grays:
            grays[name] = read_gray(gt, name)
            detections[name] = detect(grays[name], detector)
    cam1, cam2 = gt.camera(src), gt.camera(dst)
    return ViewPair(
        gray1=grays[src],
        gray2=grays[dst],
        forward=lambda xy: gt.correspondences(src, xy, dst),
        backward=lambda xy: gt.correspondences(dst, xy, src),
        detections1=detections[src][0],
        detections2=detections[dst][0],
        detection_matches=descriptor_matches(detections[src][1], detections[dst][1], detector),
        source="scene",
        essential=essential_matrix(*relative_pose(gt, src, dst)),
        intrinsics1=np.array([cam1.fx, cam1.fy, cam1.cx, cam1.cy]),
        intrinsics2=np.array([cam2.fx, cam2.fy, cam2.cx, cam2.cy]),
    )
