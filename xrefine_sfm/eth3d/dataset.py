"""The ETH3D high-res multi-view layout (training scenes), and the checks that a scene folder is complete.

    <root>/<scene>/images/dslr_images_undistorted/DSC_XXXX.JPG
    <root>/<scene>/dslr_calibration_undistorted/{cameras,images,points3D}.txt
    <root>/<scene>/dslr_scan_eval/scan_alignment.mlp  (+ the scanK.ply it names)

Scenes written by ``xrefine-sfm synth`` have the same layout plus ``ground_truth/scene.json``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

from .. import XRefineError

OUTDOOR = ("courtyard", "electro", "facade", "meadow", "playground", "terrace")
INDOOR = ("delivery_area", "kicker", "office", "pipes", "relief", "relief_2", "terrains")
TRAINING_SCENES = tuple(sorted(OUTDOOR + INDOOR))


@dataclass(frozen=True)
class Scene:
    name: str
    root: Path

    @property
    def image_dir(self) -> Path:
        return self.root / "images"

    @property
    def calibration_dir(self) -> Path:
        return self.root / "dslr_calibration_undistorted"

    @property
    def mlp_path(self) -> Path:
        return self.root / "dslr_scan_eval" / "scan_alignment.mlp"

    @property
    def category(self) -> str:
        """indoor / outdoor: ETH3D's split by name, or the preset of a synthetic scene."""
        if self.name in INDOOR:
            return "indoor"
        if self.name in OUTDOOR:
            return "outdoor"
        meta = self.root / "ground_truth" / "scene.json"
        if meta.is_file():
            preset = json.loads(meta.read_text()).get("preset")
            if preset in ("indoor", "outdoor"):
                return preset
        return "other"

    def image_names(self) -> list[str]:
        """Sorted ``dslr_images_undistorted/*.JPG`` names relative to images/, as the protocol lists them."""
        return sorted(p.relative_to(self.image_dir).as_posix() for p in self.image_dir.glob("**/*.JPG"))

    def check(self) -> None:
        """Fail with the first missing file, named, before any work starts."""
        required = [self.calibration_dir / "cameras.txt", self.calibration_dir / "images.txt", self.mlp_path]
        for path in required:
            if not path.is_file():
                raise XRefineError(f"{path}: missing (incomplete ETH3D scene folder {self.root})")
        if not self.image_names():
            raise XRefineError(
                f"{self.image_dir / 'dslr_images_undistorted'}: no .JPG images "
                f"(incomplete ETH3D scene folder {self.root})"
            )
        text = self.mlp_path.read_text(errors="replace")
        for name in re.findall(r'filename="([^"]+)"', text):
            if not (self.mlp_path.parent / name).is_file():
                raise XRefineError(f"{self.mlp_path.parent / name}: missing (named in {self.mlp_path})")


def find_scenes(dataset_root: Path, names: list[str] | None = None) -> list[Scene]:
    """The requested scenes, or every scene folder under the root (ETH3D's or synthetic ones)."""
    dataset_root = Path(dataset_root)
    if not dataset_root.is_dir():
        raise XRefineError(f"{dataset_root}: dataset root not found")
    if names:
        scenes = [Scene(n, dataset_root / n) for n in names]
        for scene in scenes:
            if not scene.root.is_dir():
                raise XRefineError(f"{scene.root}: scene folder not found")
    else:
        scenes = [
            Scene(p.name, p)
            for p in sorted(dataset_root.iterdir())
            if (p / "dslr_calibration_undistorted").is_dir()
        ]
        if not scenes:
            raise XRefineError(f"{dataset_root}: no scene folders with dslr_calibration_undistorted/")
    for scene in scenes:
        scene.check()
    return scenes
